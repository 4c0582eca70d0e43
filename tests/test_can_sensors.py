"""Sensor frames on a python-can `virtual` bus, decoded through the DBC."""

from __future__ import annotations

import math
import struct
import time
import uuid

import can
import pytest

from drivers.can_sensors import (
    CanSensorDecoder,
    CanSensorError,
    CanSensorReader,
    SensorReading,
    WftDecoder,
    WftReading,
    gnss_frame,
    laser_frame,
    load_dbc,
    wft_frames,
)
from drivers.gps.types import FixQuality, GpsReading, GpsSource
from drivers.laser.types import LaserReading
from rigd.canbus.dbc import DEFAULT_DBC_PATH

TWO_PI = 2.0 * math.pi


@pytest.fixture(scope="module")
def db():  # type: ignore[no-untyped-def]
    return load_dbc(DEFAULT_DBC_PATH)


def _raw_wft(seq: int, fx: int, fy: int, fz: int, mx: int, my: int, mz: int,
             angle: int, revs: int, time_us: int = 0) -> list[can.Message]:
    """WFT frames packed by hand (little endian), independent of cantools."""
    return [
        can.Message(arbitration_id=0x300, is_extended_id=False,
                    data=struct.pack("<hhhBx", fx, fy, fz, seq)),
        can.Message(arbitration_id=0x301, is_extended_id=False,
                    data=struct.pack("<hhhBx", mx, my, mz, seq)),
        can.Message(arbitration_id=0x302, is_extended_id=False,
                    data=struct.pack("<HhHBx", angle, revs, time_us, seq)),
    ]


def _raw_gnss(speed_mm_s: int, fix: int, valid: bool, seq: int) -> can.Message:
    """A GNSS_Speed frame packed by hand: speed in mm/s (bytes 0-1), fix quality (byte 2,
    low nibble), valid (byte 2, bit 4), sequence (byte 7)."""
    return can.Message(arbitration_id=0x310, is_extended_id=False,
                       data=struct.pack("<HB4xB", speed_mm_s, fix | (int(valid) << 4), seq))


def _raw_laser(distance_um: int, valid: bool, seq: int) -> can.Message:
    """A Laser_Distance frame packed by hand: distance in um (bytes 0-2), valid (byte 3,
    bit 0), sequence (byte 7)."""
    return can.Message(arbitration_id=0x311, is_extended_id=False,
                       data=distance_um.to_bytes(3, "little") + bytes([int(valid), 0, 0, 0, seq]))


def _collect(reader: CanSensorReader, n: int) -> list[SensorReading]:
    got: list[SensorReading] = []
    deadline = time.monotonic() + 5.0
    while len(got) < n and time.monotonic() < deadline:
        r = reader.get(timeout_s=0.2)
        if r is not None:
            got.append(r)
    return got


def _wait_frames(reader: CanSensorReader, n: int) -> dict[str, int]:
    deadline = time.monotonic() + 5.0
    while reader.counters()["frames"] < n and time.monotonic() < deadline:
        time.sleep(0.01)
    return reader.counters()


def test_wft_on_virtual_bus_decoded_exactly(db) -> None:  # type: ignore[no-untyped-def]
    channel = f"test-can-sensors-{uuid.uuid4().hex}"
    rig = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    frames: list[can.Message] = []
    frames += _raw_wft(7, 1234, -20000, 32767, -1607, 5, 32767, 31416, -3, 65000)
    frames.append(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x01"))
    frames.append(can.Message(arbitration_id=0x300, is_extended_id=False, data=b"\x00" * 5))
    frames += _raw_wft(8, 0, 0, 0, 0, 0, 0, 65535, 0)[2:]  # angle 6.5535 rad: out of range
    frames.append(can.Message(arbitration_id=0x301, is_extended_id=False, is_error_frame=True,
                              data=bytes(8)))
    sample = WftReading(0, -5000.0, 250.0, 4100.0, -1500.2, 12.4, -0.6, 5 * TWO_PI + 1.0, 9)
    frames += wft_frames(db, sample)
    frames += _raw_wft(10, 1, 2, 3, 4, 5, 6, 100, 1)[:2]  # never completed
    frames += _raw_wft(11, 9, 9, 9, 9, 9, 9, 200, 32767)
    frames.append(_raw_gnss(13456, int(FixQuality.RTK_FIXED), True, 3))
    frames.append(_raw_gnss(0, int(FixQuality.INVALID), False, 4))
    frames.append(_raw_laser(312345, True, 5))
    frames.append(_raw_laser(0, False, 6))
    # the twins' encoders (through the DBC) pack the same bytes
    assert bytes(gnss_frame(db, 13.456, int(FixQuality.RTK_FIXED), True, 3).data) == bytes(
        frames[-4].data)
    assert bytes(laser_frame(db, 0.312345, 5).data) == bytes(frames[-2].data)
    assert bytes(laser_frame(db, None, 6).data) == bytes(frames[-1].data)
    try:
        with CanSensorReader(rx, CanSensorDecoder(db)) as reader:
            for f in frames:
                rig.send(f)
            got = _collect(reader, 7)
            counters = _wait_frames(reader, len(frames))
    finally:
        rig.shutdown()
        rx.shutdown()
    wft = [r for r in got if isinstance(r, WftReading)]
    assert len(wft) == 3
    a = wft[0]
    assert (a.fx_n, a.fy_n, a.fz_n) == (1234.0, -20000.0, 32767.0)
    assert a.mx_nm == pytest.approx(-321.4, abs=1e-9)
    assert a.my_nm == pytest.approx(1.0, abs=1e-9) and a.mz_nm == pytest.approx(6553.4)
    assert a.wheel_angle_rad == pytest.approx(-3 * TWO_PI + 3.1416, abs=1e-12)
    assert a.seq == 7 and a.device_time_us == 65000
    b = wft[1]
    assert (b.fx_n, b.fy_n, b.fz_n) == (-5000.0, 250.0, 4100.0)
    assert (b.mx_nm, b.my_nm, b.mz_nm) == pytest.approx((-1500.2, 12.4, -0.6), abs=1e-9)
    assert b.wheel_angle_rad == pytest.approx(5 * TWO_PI + 1.0, abs=0.5e-4)
    assert wft[2].seq == 11
    assert wft[2].wheel_angle_rad == pytest.approx(32767 * TWO_PI + 0.02, abs=1e-9)
    gps = [r for r in got if isinstance(r, GpsReading)]
    assert [(r.speed_m_s, r.fix_quality, r.valid, r.source) for r in gps] == [
        (pytest.approx(13.456), FixQuality.RTK_FIXED, True, GpsSource.CAN),
        (0.0, FixQuality.INVALID, False, GpsSource.CAN),
    ]
    laser = [r for r in got if isinstance(r, LaserReading)]
    assert laser[0].valid and laser[0].distance_m == pytest.approx(0.312345, abs=1e-12)
    assert not laser[1].valid and math.isnan(laser[1].distance_m)
    assert counters["unknown_id"] == 1
    assert counters["wft_bad_dlc"] == 1
    assert counters["wft_out_of_range"] == 1
    assert counters["wft_bad_frame"] == 1
    assert counters["wft_incomplete"] >= 1  # sample 10, and 8 whose angle was rejected
    assert counters["readings"] == 7 and counters["dropped"] == 0


def test_decoder_never_raises_on_random_frames(db) -> None:  # type: ignore[no-untyped-def]
    import random

    rng = random.Random(5)
    dec = CanSensorDecoder(db)
    for n in range(3000):
        fid = rng.choice([0x300, 0x301, 0x302, 0x310, 0x311, 0x123])
        data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 3, 8, 8, 8])))
        r = dec.feed(can.Message(arbitration_id=fid, data=data, is_extended_id=False), n)
        if isinstance(r, WftReading):
            assert all(math.isfinite(v) for v in (r.fx_n, r.mz_nm, r.wheel_angle_rad))
    assert dec.counters()["unknown_id"] > 0


def test_reader_queue_is_bounded(db) -> None:  # type: ignore[no-untyped-def]
    channel = f"test-can-sensors-{uuid.uuid4().hex}"
    rig = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    seen: list[can.Message] = []
    try:
        with CanSensorReader(rx, CanSensorDecoder(db), max_queue=3,
                             on_frame=seen.append) as reader:
            for i in range(10):
                rig.send(laser_frame(db, 0.1 + i * 0.01, i))
            counters = _wait_frames(reader, 10)
            left = reader.drain()
    finally:
        rig.shutdown()
        rx.shutdown()
    assert counters["readings"] == 10 and counters["dropped"] == 7
    assert [round(r.distance_m, 6) for r in left if isinstance(r, LaserReading)] == [
        0.17, 0.18, 0.19
    ]
    assert len(seen) == 10


def test_wft_decoder_alone_and_bad_dbc(tmp_path) -> None:  # type: ignore[no-untyped-def]
    db = load_dbc(DEFAULT_DBC_PATH)
    dec = WftDecoder(db)
    out = [dec.feed(m, 1) for m in _raw_wft(200, 1, 2, 3, 4, 5, 6, 7, 8)]
    assert out[:2] == [None, None] and isinstance(out[2], WftReading)
    bad = tmp_path / "x.dbc"
    bad.write_text("nonsense")
    with pytest.raises(CanSensorError, match="x"):
        load_dbc(bad)

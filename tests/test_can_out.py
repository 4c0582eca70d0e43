"""rigd's CAN output, checked the way the brake controller sees it: on a python-can
`virtual` bus, decoded with the shipped DBC, E2E (CRC + alive counter) verified."""

from __future__ import annotations

import math
import uuid
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from drivers.camera.base import CameraState
from rigd.canbus.bus import CanBusError, CanLog, CanSender, SendState, open_bus
from rigd.canbus.dbc import DEFAULT_DBC_PATH, load_dbc
from rigd.canbus.e2e import (
    SLIP_DATA_ID,
    STATUS_DATA_ID,
    E2eReceiver,
    E2eStatus,
    crc8_sae_j1850,
)
from rigd.canbus.slip_tx import SlipTx, encode_slip
from rigd.canbus.status_tx import StatusReport, StatusTx
from rigd.errors import ConfigError
from rigd.measure.types import Reason, SlipSample


def _crc_bitwise(data: bytes) -> int:
    """An independent CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF), bit by bit."""
    crc = 0xFF
    for byte in data:
        for i in range(7, -1, -1):
            top = ((crc >> 7) ^ (byte >> i)) & 1
            crc = ((crc << 1) & 0xFF) ^ (0x1D if top else 0)
    return crc ^ 0xFF


def _decode(msg_def: cantools.database.Message, data: bytes) -> dict[str, Any]:
    values = msg_def.decode(data, decode_choices=False)
    assert isinstance(values, dict)
    return values


def _sample(frame: int, slip: float, valid: bool = True, reason: Reason = Reason.OK,
            n_tyre: int = 40, n_road: int = 300) -> SlipSample:
    return SlipSample(
        frame=frame, t_ns=frame * 10_000_000, dt_s=0.01, slip=slip, v_tyre_px_s=900.0,
        v_road_px_s=1000.0, contact_y_px=240.0, n_tyre=n_tyre, n_road=n_road, n_outlier=3,
        road_fit_rms_px_s=1.0, tyre_fit_rms_px_s=2.0, tyre_gradient_px_s_per_px=0.0,
        valid=valid, reason=reason,
    )


@pytest.fixture
def channel() -> str:
    return f"test-can-out-{uuid.uuid4().hex}"


def test_crc_check_value() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert _crc_bitwise(b"123456789") == 0x4B
    data = bytes(range(37))
    assert crc8_sae_j1850(data) == _crc_bitwise(data)


def test_dbc_loads_strict_and_reason_table_matches() -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH), strict=True)
    assert isinstance(db, cantools.database.can.Database)
    slip = db.get_message_by_name("RigdSlip")
    choices = slip.get_signal_by_name("SlipReason").choices
    assert choices is not None
    assert {int(k): str(v) for k, v in choices.items()} == {int(r): r.name for r in Reason}
    state = db.get_message_by_name("RigdStatus").get_signal_by_name("StatusCameraState")
    assert state.choices is not None
    assert {int(k): str(v) for k, v in state.choices.items()} == {
        int(s): s.name for s in CameraState
    }
    assert "0x1D" in (slip.get_signal_by_name("SlipCRC").comment or "")
    assert slip.cycle_time == 10 and db.get_message_by_name("RigdStatus").cycle_time == 100


def test_load_dbc_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.dbc"
    bad.write_text("BO_ this is not a dbc\n")
    with pytest.raises(ConfigError, match=r"broken\.dbc"):
        load_dbc(bad)
    with pytest.raises(ConfigError, match=r"missing\.dbc"):
        load_dbc(tmp_path / "missing.dbc")


def test_brake_controller_decodes_slip_stream(channel: str, tmp_path: Path) -> None:
    db = load_dbc()
    rigd_bus = open_bus("virtual", channel)
    controller = can.Bus(interface="virtual", channel=channel)
    asc = tmp_path / "can.asc"
    canlog = CanLog(asc)
    sender = CanSender(rigd_bus, log=canlog)
    tx = SlipTx(db)
    rx = E2eReceiver(SLIP_DATA_ID, timeout_ns=50_000_000)
    msg_def = db.get_message_by_name("RigdSlip")
    sent: list[SlipSample] = []
    try:
        for i in range(40):
            if i % 7 == 3:
                s = _sample(i, math.nan, valid=False, reason=Reason.TOO_FEW_TYRE, n_tyre=2)
            elif i == 11:
                s = _sample(i, 0.9)  # "valid" but outside the DBC range: must not be valid
            elif i == 12:
                s = _sample(i, math.nan)  # valid with NaN: never presented as valid
            else:
                s = _sample(i, -1.1 + 0.0357 * i, n_road=1000)
            sent.append(s)
            assert sender.send(tx.message(s))
        counters: list[int] = []
        for i, s in enumerate(sent):
            got = controller.recv(timeout=1.0)
            assert got is not None
            assert got.arbitration_id == msg_def.frame_id and got.dlc == 8
            data = bytes(got.data)
            # independent CRC over data ID (LE) + bytes 1..7
            assert data[0] == _crc_bitwise(SLIP_DATA_ID.to_bytes(2, "little") + data[1:])
            check = rx.check(data, t_ns=i * 10_000_000)
            assert check.status is (E2eStatus.INITIAL if i == 0 else E2eStatus.OK)
            fields = _decode(msg_def, data)
            counters.append(int(fields["SlipCounter"]))
            assert fields["SlipFrameSeq"] == i % 256
            if i in (11, 12):
                assert fields["SlipValid"] == 0
                assert fields["SlipReason"] == Reason.INCONSISTENT
                assert fields["SlipRatio"] == 0.0
            elif not s.valid:
                assert fields["SlipValid"] == 0
                assert fields["SlipReason"] == Reason.TOO_FEW_TYRE
                assert fields["SlipRatio"] == 0.0
                assert fields["SlipTyrePoints"] == 2
            else:
                assert fields["SlipValid"] == 1 and fields["SlipReason"] == Reason.OK
                assert abs(fields["SlipRatio"] - s.slip) <= 0.5e-4 + 1e-12
                assert fields["SlipTyrePoints"] == 40
                assert fields["SlipRoadPoints"] == 255  # saturated
        assert counters == [i % 15 for i in range(40)]  # wraps 14 -> 0, 15 never sent
        assert rx.counts[E2eStatus.OK] == 39
    finally:
        sender.close()
        controller.shutdown()
        canlog.close()
    assert canlog.counters() == {"written": 40, "dropped": 0, "errors": 0}
    frames = list(can.ASCReader(str(asc)))
    assert len(frames) == 40
    assert all(f.arbitration_id == 0x120 and not f.is_rx for f in frames)
    assert bytes(frames[5].data) == encode_slip(msg_def, sent[5], 5)


def test_receiver_detects_corruption_loss_repeat_timeout() -> None:
    db = load_dbc()
    tx = SlipTx(db)
    frames = [bytes(tx.message(_sample(i, -0.1)).data) for i in range(10)]
    rx = E2eReceiver(SLIP_DATA_ID, timeout_ns=30_000_000, max_delta=3)
    assert rx.check(frames[0], 0).status is E2eStatus.INITIAL
    for byte in range(8):
        for bit in (0x01, 0x80):
            bad = bytearray(frames[1])
            bad[byte] ^= bit
            result = rx.check(bytes(bad), 10_000_000)
            assert result.status is E2eStatus.BAD_CRC and not result.usable
    assert rx.check(frames[1], 10_000_000).status is E2eStatus.OK
    assert rx.check(frames[1], 20_000_000).status is E2eStatus.REPEATED
    lost = rx.check(frames[3], 30_000_000)
    assert lost.status is E2eStatus.OK_SOME_LOST and lost.lost == 1 and lost.usable
    assert rx.check(frames[8], 40_000_000).status is E2eStatus.WRONG_SEQUENCE
    assert rx.poll(60_000_000) is E2eStatus.OK
    assert rx.poll(80_000_000) is E2eStatus.TIMEOUT
    assert rx.check(frames[9], 80_000_000).status is E2eStatus.INITIAL
    # the status data ID differs: a slip frame is not a valid status frame
    assert E2eReceiver(STATUS_DATA_ID, 1).check(frames[0], 0).status is E2eStatus.BAD_CRC


def test_status_decodes(channel: str) -> None:
    db = load_dbc()
    bus = open_bus("virtual", channel)
    controller = can.Bus(interface="virtual", channel=channel)
    tx = StatusTx(db)
    rx = E2eReceiver(STATUS_DATA_ID, timeout_ns=10**9)
    reports = [
        StatusReport(CameraState.STREAMING, 99.96, 70_000, 7.34, 3),
        StatusReport(CameraState.STALLED, 0.0, 70_001, math.nan, 40),
    ]
    try:
        for r in reports:
            bus.send(tx.message(r))
        msg_def = db.get_message_by_name("RigdStatus")
        out = []
        for i in range(2):
            got = controller.recv(timeout=1.0)
            assert got is not None and got.arbitration_id == 0x121
            assert rx.check(bytes(got.data), i).usable
            out.append(_decode(msg_def, bytes(got.data)))
    finally:
        bus.shutdown()
        controller.shutdown()
    assert out[0]["StatusCameraState"] == CameraState.STREAMING
    assert out[0]["StatusFrameRate"] == pytest.approx(100.0)
    assert out[0]["StatusDroppedFrames"] == 70_000 % 65536
    assert out[0]["StatusLatencyP99"] == pytest.approx(7.3)
    assert out[0]["StatusQueueDepth"] == 3
    assert out[1]["StatusCameraState"] == CameraState.STALLED
    assert out[1]["StatusLatencyP99"] == pytest.approx(409.5)  # unknown -> worst
    assert out[1]["StatusQueueDepth"] == 15  # saturated
    assert [o["StatusCounter"] for o in out] == [0, 1]


def test_sender_counts_failures_and_reopens(channel: str) -> None:
    db = load_dbc()
    tx = SlipTx(db)
    bus = open_bus("virtual", channel)
    bus.shutdown()  # a dead interface: every send raises can.CanError
    opened: list[can.BusABC] = []

    def opener() -> can.BusABC:
        b = open_bus("virtual", channel)
        opened.append(b)
        return b

    sender = CanSender(bus, opener=opener, reopen_after=3, reopen_interval_s=0.0)
    results = [sender.send(tx.message(_sample(i, -0.2))) for i in range(3)]
    assert results == [False, False, False]
    assert sender.counters()["failed"] == 3 and sender.counters()["reopens"] == 1
    assert sender.state is SendState.FAILING
    assert sender.send(tx.message(_sample(3, -0.2)))
    assert sender.counters()["state"] == SendState.OK and sender.consecutive_failures == 0
    sender.close()
    assert not sender.send(tx.message(_sample(4, -0.2)))


def test_open_bus_errors_name_interface_and_channel() -> None:
    with pytest.raises(CanBusError, match="nosuchif:chan0"):
        open_bus("nosuchif", "chan0")
    with pytest.raises(CanBusError, match="udp_multicast"):
        open_bus("udp_multicast", "x")


def test_can_log_is_bounded(tmp_path: Path) -> None:
    canlog = CanLog(tmp_path / "x.blf", max_queue=2)
    msg = can.Message(arbitration_id=1, data=b"\x01")
    for _ in range(2000):
        canlog.write(msg, rx=True)
    canlog.close()
    c = canlog.counters()
    assert c["written"] + c["dropped"] == 2000 and c["errors"] == 0
    assert len(list(can.BLFReader(str(tmp_path / "x.blf")))) == c["written"]


def test_packaged_dbc_equals_configs_copy() -> None:
    """The installed DBC (rigd/data) is the one in configs/ that the brake controller loads."""
    from pathlib import Path

    configs = Path(__file__).resolve().parents[1] / "configs" / "rigd.dbc"
    assert DEFAULT_DBC_PATH.read_bytes() == configs.read_bytes()

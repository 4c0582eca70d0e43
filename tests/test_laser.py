"""Road laser: ASCII lines and ILD 3-byte binary, over loop:// and a pty, with garbage."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import serial

from drivers.laser import (
    IldParser,
    LaserAsciiParser,
    LaserReader,
    LaserReading,
    encode_value,
    format_ascii,
)
from drivers.laser.ild import ERROR_NO_TARGET, distance_to_value, value_to_distance_m

MR_M = 0.2  # an ILD1420-200: measuring range 200 mm
SMR_M = 0.06  # start of measuring range 60 mm


def test_ild_formula_end_points() -> None:
    assert value_to_distance_m(643, MR_M, SMR_M) == pytest.approx(SMR_M, abs=1e-5)
    assert value_to_distance_m(64877, MR_M, SMR_M) == pytest.approx(SMR_M + MR_M, abs=1e-5)
    for d in (0.07, 0.1234, 0.25):
        x = distance_to_value(d, MR_M, SMR_M)
        step = MR_M * 102 / 65520 / 100
        assert abs(value_to_distance_m(x, MR_M, SMR_M) - d) <= step / 2 + 1e-12


def test_ild_frames_worked_by_hand() -> None:
    """Bytes worked out by hand from the format (L 00 D5..D0, M 01 D11..D6, H 10 D17..D12),
    independent of the encoder: 33333 = 8 << 12 | 8 << 6 | 53, a distance; 262075 (all of
    D17..D6 set, D5..D0 = 59), an error code."""
    p = IldParser(MR_M, SMR_M)
    got = p.feed(b"\x35\x48\x88" + b"\x3b\x7e\xbf", 5)
    assert len(got) == 2
    assert got[0].valid and got[0].distance_m == pytest.approx(
        SMR_M + (33333 * 102 / 65520 - 1) * MR_M / 100, abs=1e-12)
    assert not got[1].valid and math.isnan(got[1].distance_m)
    assert encode_value(33333) == b"\x35\x48\x88"
    assert encode_value(ERROR_NO_TARGET) == b"\x3b\x7e\xbf"


def _ild_stream() -> tuple[bytes, list[int], int]:
    """Frames with garbage between them; returns (bytes, values, garbage byte count)."""
    values = [643, 1000, 33333, 64877, 65520, ERROR_NO_TARGET, 12345, 0, 40000]
    out = bytearray()
    garbage = 0
    for i, x in enumerate(values):
        if i % 2 == 1:
            junk = b"\xff\xc1" + encode_value(777)[:2] + b"\xd0"  # marker-11 bytes, cut frame
            out += junk
            garbage += len(junk)
        out += encode_value(x)
    out += b"\x80\x40"  # an H then an M byte with no L: garbage at the end
    garbage += 2
    return bytes(out), values, garbage


def _expected(x: int) -> tuple[float, bool]:
    if x > 65520:
        return math.nan, False
    return value_to_distance_m(x, MR_M, SMR_M), True


def test_ild_parser_resyncs_in_any_chunking() -> None:
    data, values, garbage = _ild_stream()
    for chunk in (1, 2, 5, len(data)):
        p = IldParser(MR_M, SMR_M)
        got: list[LaserReading] = []
        for i in range(0, len(data), chunk):
            got.extend(p.feed(data[i : i + chunk], 7))
        assert len(got) == len(values)
        for r, x in zip(got, values, strict=True):
            d, valid = _expected(x)
            assert r.valid is valid and r.t_ns == 7
            assert (math.isnan(r.distance_m) and not valid) or r.distance_m == d
        c = p.counters()
        assert c["garbage_bytes"] == garbage and c["errors_reported"] == 1


def test_ascii_parser_both_forms_and_garbage() -> None:
    data = (
        b"D 0.312500\r\n"
        b"0.2875\n"
        b"\x00\xff\x13\r\n"  # binary noise line
        b"D abc\r\n"
        b"E 3\r\n"
        + b"9" * 100 + b"\r\n"  # too long
        + b"D -1.0\r\n"  # negative: not a distance
        b"D 0.300001\r"
        b"\n\n"
    )
    p = LaserAsciiParser(max_line_bytes=32)
    got: list[LaserReading] = []
    for i in range(0, len(data), 3):
        got.extend(p.feed(data[i : i + 3], 1))
    assert [(r.distance_m, r.valid) for r in got if r.valid] == [
        (0.3125, True), (0.2875, True), (0.300001, True)
    ]
    assert sum(not r.valid for r in got) == 1  # the "E 3" line
    c = p.counters()
    assert c["bad_lines"] == 3 and c["too_long"] == 1 and c["errors_reported"] == 1


@contextmanager
def _loop_port() -> Iterator[tuple[serial.SerialBase, dict[str, Any]]]:
    port = serial.serial_for_url("loop://", timeout=0.02)
    yield port, {"port": port}


@contextmanager
def _pty_port() -> Iterator[tuple[int, dict[str, Any]]]:
    master, slave = os.openpty()
    try:
        yield master, {"url": os.ttyname(slave)}
    finally:
        os.close(master)
        os.close(slave)


def _collect(reader: LaserReader, n: int) -> list[LaserReading]:
    got: list[LaserReading] = []
    deadline = time.monotonic() + 5.0
    while len(got) < n and time.monotonic() < deadline:
        r = reader.get(timeout_s=0.2)
        if r is not None:
            got.append(r)
    return got


@pytest.mark.parametrize("transport", ["loop", "pty"])
def test_ild_over_serial(transport: str) -> None:
    data, values, garbage = _ild_stream()
    ctx = _loop_port() if transport == "loop" else _pty_port()
    with ctx as (writer, kwargs):
        reader = LaserReader(protocol="ild", measuring_range_m=MR_M, start_of_range_m=SMR_M,
                             **kwargs)
        with reader:
            for i in range(0, len(data), 4):
                piece = data[i : i + 4]
                if isinstance(writer, int):
                    os.write(writer, piece)
                else:
                    writer.write(piece)
            got = _collect(reader, len(values))
            deadline = time.monotonic() + 5.0
            while reader.counters()["bytes"] < len(data) and time.monotonic() < deadline:
                time.sleep(0.01)  # the trailing garbage bytes are read after the last frame
            counters = reader.counters()
    assert len(got) == len(values)
    for r, x in zip(got, values, strict=True):
        d, valid = _expected(x)
        assert r.valid is valid
        assert (not valid) or r.distance_m == d
    assert counters["garbage_bytes"] == garbage and counters["dropped"] == 0


@pytest.mark.parametrize("transport", ["loop", "pty"])
def test_ascii_over_serial(transport: str) -> None:
    distances = [0.25 + 0.001 * i for i in range(50)]
    lines = bytearray()
    for i, d in enumerate(distances):
        lines += format_ascii(d, tagged=i % 2 == 0)
        if i % 10 == 5:
            lines += b"\xfe\xfd#?\r\n"
    ctx = _loop_port() if transport == "loop" else _pty_port()
    with ctx as (writer, kwargs), LaserReader(protocol="ascii", **kwargs) as reader:
        if isinstance(writer, int):
            os.write(writer, bytes(lines))
        else:
            writer.write(bytes(lines))
        got = _collect(reader, len(distances))
        counters = reader.counters()
    assert [r.distance_m for r in got] == [float(f"{d:.6f}") for d in distances]
    assert all(r.valid for r in got)
    assert counters["bad_lines"] == 5


def test_bad_protocol_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="laser protocol"):
        LaserReader("loop://", protocol="morse")


def test_pty_reader_reads_whole_messages_and_survives_the_device_going_away() -> None:
    # a pty is read through its file descriptor (one select + read per message); a
    # device that goes away is a counted port error, never an exception out of the thread
    from drivers.laser.ascii import format_ascii

    master, slave = os.openpty()
    got: list[LaserReading] = []
    reader = LaserReader(os.ttyname(slave), sink=got.append)
    reader._reopen_interval_s = 0.05
    reader.start()
    try:
        for i in range(20):
            os.write(master, format_ascii(0.1 + 0.01 * i))
            time.sleep(0.002)
        deadline = time.monotonic() + 5.0
        while len(got) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [round(r.distance_m, 4) for r in got] == [round(0.1 + 0.01 * i, 4)
                                                          for i in range(20)]
        os.close(master)  # the device goes away: reads fail (EIO / readable but empty)
        master = -1
        deadline = time.monotonic() + 5.0
        while reader.counters()["port_errors"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        counters = reader.counters()
        assert counters["port_errors"] >= 1 and counters["readings"] == 20
        assert reader._thread is not None and reader._thread.is_alive()
    finally:
        reader.stop()
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)
    assert reader._thread is not None and not reader._thread.is_alive()

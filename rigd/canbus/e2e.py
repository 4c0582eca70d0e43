"""End-to-end protection of rigd's CAN frames, as documented in configs/rigd.dbc.

Byte 0 of a protected frame is a CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF,
final XOR 0xFF, not reflected) over the message's 16-bit data ID (low byte first) followed
by bytes 1..7; the low nibble of byte 1 is an alive counter 0..14 (15 never sent) that
increments by one per message. This is AUTOSAR E2E profile 11-like; the receiver side
(`E2eReceiver`) classifies each frame like the profile's check state machine: OK, some
frames lost, repeated, wrong sequence, bad CRC, and a timeout when nothing new arrived.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
COUNTER_MODULO = 15  # counter values 0..14; 15 is never sent (AUTOSAR profiles 1 and 11)

#: data IDs of the protected messages (fixed, independent of a reconfigured CAN id)
SLIP_DATA_ID = 0x0120
STATUS_DATA_ID = 0x0121


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ CRC8_POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc8_sae_j1850(data: bytes | bytearray, init: int = CRC8_INIT) -> int:
    """CRC-8 SAE J1850 of `data` (check value 0x4B for b"123456789")."""
    crc = init
    for byte in data:
        crc = _TABLE[crc ^ byte]
    return crc ^ CRC8_XOROUT


def frame_crc(data_id: int, frame: bytes | bytearray) -> int:
    """The CRC byte of an 8-byte protected frame: over data ID (LE) then bytes 1..7."""
    if len(frame) != 8:
        raise ValueError(f"protected frames are 8 bytes, got {len(frame)}")
    return crc8_sae_j1850(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)) + bytes(frame[1:]))


def protect(data_id: int, frame: bytes | bytearray, counter: int) -> bytes:
    """`frame` with the counter put into byte 1's low nibble and the CRC into byte 0."""
    if not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"alive counter must be 0..{COUNTER_MODULO - 1}, got {counter}")
    out = bytearray(frame)
    out[1] = (out[1] & 0xF0) | counter
    out[0] = frame_crc(data_id, out)
    return bytes(out)


def next_counter(counter: int) -> int:
    return (counter + 1) % COUNTER_MODULO


class E2eStatus(enum.IntEnum):
    """Receiver verdict for one frame (or for the absence of frames)."""

    OK = 0  # CRC good, counter advanced by exactly one
    OK_SOME_LOST = 1  # CRC good, counter advanced by 2..max_delta: frames were lost
    INITIAL = 2  # CRC good, first frame (or first after a timeout/error): no history yet
    REPEATED = 3  # CRC good, same counter as the previous frame: a stale repeat
    WRONG_SEQUENCE = 4  # CRC good, counter jumped by more than max_delta
    BAD_CRC = 5  # corrupted (or wrong data ID); the frame's content must not be used
    BAD_COUNTER = 6  # counter value 15, never sent
    TIMEOUT = 7  # nothing valid arrived within the timeout


@dataclass(frozen=True, slots=True)
class E2eCheck:
    status: E2eStatus
    counter: int
    lost: int  # frames missing before this one (0 unless OK_SOME_LOST / WRONG_SEQUENCE)

    @property
    def usable(self) -> bool:
        """True when the frame's content may be used (fresh, intact, in sequence)."""
        return self.status in (E2eStatus.OK, E2eStatus.OK_SOME_LOST, E2eStatus.INITIAL)


class E2eReceiver:
    """The receiver-side check of one protected message (what the brake controller does).

    `check(frame, t_ns)` verifies CRC and counter continuity; `poll(t_ns)` reports TIMEOUT
    when no usable frame arrived for `timeout_ns` (call it from the receiver's own cycle).
    Times are the receiver's monotonic clock.
    """

    def __init__(self, data_id: int, timeout_ns: int, max_delta: int = 3) -> None:
        if not 1 <= max_delta < COUNTER_MODULO:
            raise ValueError(f"max_delta must be 1..{COUNTER_MODULO - 1}")
        self.data_id = data_id
        self.timeout_ns = timeout_ns
        self.max_delta = max_delta
        self._last_counter: int | None = None
        self._last_ok_ns: int | None = None
        self.counts: dict[E2eStatus, int] = dict.fromkeys(E2eStatus, 0)

    def check(self, frame: bytes | bytearray, t_ns: int) -> E2eCheck:
        result = self._check(bytes(frame), t_ns)
        self.counts[result.status] += 1
        return result

    def _check(self, frame: bytes, t_ns: int) -> E2eCheck:
        if len(frame) != 8 or frame_crc(self.data_id, frame) != frame[0]:
            return E2eCheck(E2eStatus.BAD_CRC, -1, 0)
        counter = frame[1] & 0x0F
        if counter >= COUNTER_MODULO:
            return E2eCheck(E2eStatus.BAD_COUNTER, counter, 0)
        last = self._last_counter
        timed_out = self._last_ok_ns is None or t_ns - self._last_ok_ns > self.timeout_ns
        if last is None or timed_out:
            self._accept(counter, t_ns)
            return E2eCheck(E2eStatus.INITIAL, counter, 0)
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            return E2eCheck(E2eStatus.REPEATED, counter, 0)
        self._accept(counter, t_ns)
        if delta == 1:
            return E2eCheck(E2eStatus.OK, counter, 0)
        if delta <= self.max_delta:
            return E2eCheck(E2eStatus.OK_SOME_LOST, counter, delta - 1)
        return E2eCheck(E2eStatus.WRONG_SEQUENCE, counter, delta - 1)

    def _accept(self, counter: int, t_ns: int) -> None:
        self._last_counter = counter
        self._last_ok_ns = t_ns

    def poll(self, t_ns: int) -> E2eStatus:
        """TIMEOUT if no usable frame within `timeout_ns` before `t_ns`, else OK."""
        if self._last_ok_ns is None or t_ns - self._last_ok_ns > self.timeout_ns:
            return E2eStatus.TIMEOUT
        return E2eStatus.OK

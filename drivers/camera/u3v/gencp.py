"""GenCP register access (READMEM/WRITEMEM) over the U3V control endpoints.

One transaction at a time (a lock); an ack is accepted only if its command id and request
id match; PENDING_ACK extends the deadline; a timeout is retried (same request id, so a
late ack of the first try still matches); transfers are split to the device's maximum
command/ack transfer lengths. USB errors other than timeouts propagate unchanged (the
camera maps ENODEV/EIO to `CameraDisconnected`).
"""

from __future__ import annotations

import array
import enum
import errno
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import usb.core

from drivers.camera.errors import CameraProtocolError, CameraTimeout

PREFIX = 0x43563355  # "U3VC"
HEADER = struct.Struct("<IHHHH")
FLAG_ACK_REQUESTED = 0x4000
#: before SBRM is read, stay within what every device accepts
DEFAULT_MAX_TRANSFER = 64


class Cmd(enum.IntEnum):
    READMEM_CMD = 0x0800
    READMEM_ACK = 0x0801
    WRITEMEM_CMD = 0x0802
    WRITEMEM_ACK = 0x0803
    PENDING_ACK = 0x0805


STATUS_NAMES: dict[int, str] = {
    0x0000: "success",
    0x8001: "not implemented",
    0x8002: "invalid parameter",
    0x8003: "invalid address",
    0x8004: "write protect",
    0x8005: "bad alignment",
    0x8006: "access denied",
    0x8007: "busy",
    0x800B: "message timeout",
    0x800E: "invalid header",
    0x800F: "wrong config",
    0x8FFF: "generic error",
    0xA001: "resend not supported",
    0xA002: "stream endpoint halted",
    0xA003: "payload size not aligned",
    0xA004: "stream registers inconsistent",
    0xA100: "data discarded",
    0xA101: "data overrun",
}


def status_name(status: int) -> str:
    return STATUS_NAMES.get(status, f"unknown status 0x{status:04X}")


class GenCPError(CameraProtocolError):
    """The device refused a register access; `status_name` says why ('invalid address')."""

    def __init__(self, status: int, address: int, what: str) -> None:
        self.status = status
        self.status_name = status_name(status)
        self.address = address
        super().__init__(f"GenCP {what} at 0x{address:X} failed: {self.status_name} "
                         f"(0x{status:04X})")


def is_disconnect(err: BaseException) -> bool:
    """True for the errors libusb gives when the device went away."""
    if isinstance(err, usb.core.NoBackendError):
        return True
    return isinstance(err, usb.core.USBError) and not isinstance(
        err, usb.core.USBTimeoutError) and err.errno in (errno.ENODEV, errno.EIO)


@dataclass(slots=True)
class GenCPCounters:
    transactions: int = 0
    retries: int = 0
    pending_acks: int = 0
    stale_acks: int = 0  # acks with the wrong id/request id, discarded


class GenCP:
    """A GenCP client on one device's control endpoints."""

    def __init__(self, dev: Any, ep_out: int, ep_in: int, *, timeout_ms: int = 500,
                 retries: int = 3, first_request_id: int = 1) -> None:
        self._dev = dev
        self._ep_out = ep_out
        self._ep_in = ep_in
        self.timeout_ms = timeout_ms
        self.retries = retries
        self.max_cmd_bytes = DEFAULT_MAX_TRANSFER
        self.max_ack_bytes = DEFAULT_MAX_TRANSFER
        self._ack_buf = array.array("B", bytes(DEFAULT_MAX_TRANSFER))
        self._req_id = first_request_id if 0 < first_request_id <= 0xFFFF else 1
        self._lock = threading.Lock()
        self.counters = GenCPCounters()

    def set_limits(self, max_cmd_bytes: int, max_ack_bytes: int,
                   response_time_ms: int | None = None) -> None:
        """Use the device's limits (SBRM) and response time (ABRM), sanity-bounded."""
        if max_cmd_bytes < 32 or max_ack_bytes < 32:
            raise CameraProtocolError(
                f"device reports unusable GenCP transfer limits (cmd {max_cmd_bytes}, "
                f"ack {max_ack_bytes} bytes)")
        self.max_cmd_bytes = min(max_cmd_bytes, 1 << 20)
        self.max_ack_bytes = min(max_ack_bytes, 1 << 20)
        self._ack_buf = array.array("B", bytes(self.max_ack_bytes))
        if response_time_ms:
            self.timeout_ms = max(self.timeout_ms, min(response_time_ms + 100, 10_000))

    @property
    def next_request_id(self) -> int:
        return self._req_id

    def _take_request_id(self) -> int:
        rid = self._req_id
        self._req_id = rid + 1 if rid < 0xFFFF else 1  # 0 is never used
        return rid

    # -- public -----------------------------------------------------------------------
    def read(self, address: int, n: int) -> bytes:
        step = (self.max_ack_bytes - HEADER.size) & ~3
        out = bytearray()
        while len(out) < n:
            k = min(step, n - len(out))
            body = struct.pack("<QHH", address + len(out), 0, k)
            data = self._transact(Cmd.READMEM_CMD, body, Cmd.READMEM_ACK, address + len(out),
                                  "read")
            if len(data) != k:
                raise CameraProtocolError(
                    f"GenCP read at 0x{address + len(out):X}: asked {k} bytes, got {len(data)}")
            out += data
        return bytes(out)

    def write(self, address: int, data: bytes) -> None:
        step = (self.max_cmd_bytes - HEADER.size - 8) & ~3
        for pos in range(0, max(len(data), 1), step):
            piece = data[pos : pos + step]
            ack = self._transact(Cmd.WRITEMEM_CMD, struct.pack("<Q", address + pos) + piece,
                                 Cmd.WRITEMEM_ACK, address + pos, "write")
            if len(ack) >= 4:
                written = struct.unpack_from("<HH", ack)[1]
                if written != len(piece):
                    raise CameraProtocolError(
                        f"GenCP write at 0x{address + pos:X}: {written} of {len(piece)} bytes "
                        "written")

    def read_u32(self, address: int) -> int:
        return int(struct.unpack("<I", self.read(address, 4))[0])

    def read_u64(self, address: int) -> int:
        return int(struct.unpack("<Q", self.read(address, 8))[0])

    def write_u32(self, address: int, value: int) -> None:
        self.write(address, struct.pack("<I", value))

    def read_string(self, address: int, n: int = 64) -> str:
        return self.read(address, n).split(b"\0", 1)[0].decode("ascii", "replace")

    # -- transaction ------------------------------------------------------------------
    def _transact(self, cmd: Cmd, body: bytes, ack_id: Cmd, address: int, what: str) -> bytes:
        with self._lock:
            rid = self._take_request_id()
            packet = HEADER.pack(PREFIX, FLAG_ACK_REQUESTED, cmd, len(body), rid) + body
            self.counters.transactions += 1
            for attempt in range(self.retries + 1):
                if attempt:
                    self.counters.retries += 1
                self._dev.write(self._ep_out, packet, self.timeout_ms)
                result = self._await_ack(rid, ack_id)
                if result is None:
                    continue  # timed out: send again
                status, data = result
                if status != 0:
                    raise GenCPError(status, address, what)
                return data
        raise CameraTimeout(
            f"GenCP {what} at 0x{address:X}: no ack after {self.retries + 1} tries of "
            f"{self.timeout_ms} ms")

    def _await_ack(self, rid: int, ack_id: Cmd) -> tuple[int, bytes] | None:
        deadline = time.monotonic() + self.timeout_ms / 1000.0
        buf = self._ack_buf
        while True:
            left_ms = int((deadline - time.monotonic()) * 1000)
            if left_ms <= 0:
                return None
            try:
                n = self._dev.read(self._ep_in, buf, left_ms)
            except usb.core.USBTimeoutError:
                return None
            if n < HEADER.size:
                self.counters.stale_acks += 1
                continue
            prefix, status, got_id, length, got_rid = HEADER.unpack_from(buf)
            if prefix != PREFIX or got_rid != rid or n < HEADER.size + length:
                self.counters.stale_acks += 1
                continue
            payload = bytes(buf[HEADER.size : HEADER.size + length])
            if got_id == Cmd.PENDING_ACK and length >= 4:
                self.counters.pending_acks += 1
                wait_ms = struct.unpack_from("<HH", payload)[1]
                deadline = time.monotonic() + (wait_ms + self.timeout_ms) / 1000.0
                continue
            if got_id != ack_id:
                self.counters.stale_acks += 1
                continue
            return status, payload

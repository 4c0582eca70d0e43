"""The U3V stream channel: SIRM set-up, endpoint reset, and frames read into a pool.

Each image arrives as leader, payload transfer(s), trailer. Transfers are read straight
into preallocated buffers (pyusb's `read(ep, array)`); a frame's image is a read-only
numpy view of its buffer, and a buffer is reused only when no view of it is alive (its
reference count), so a consumer holding frames never sees them overwritten: when every
buffer is held, the frame is read into a scratch buffer, dropped and counted (underrun).
"""

from __future__ import annotations

import array
import enum
import errno
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import usb.control
import usb.core

from drivers.camera.base import FrameStatus
from drivers.camera.errors import CameraProtocolError, CameraTimeout
from drivers.camera.u3v.bootstrap import Sirm
from drivers.camera.u3v.gencp import GenCP

LEADER_MAGIC = 0x4C563355  # "U3VL"
TRAILER_MAGIC = 0x54563355  # "U3VT"
LEADER = struct.Struct("<IHHQHHQIIIIIHH")  # 52 bytes
TRAILER = struct.Struct("<IHHQHHQI")  # 32 bytes (+ chunk layout id)
MONO8 = 0x01080001
#: used when a camera reports 0 as its required leader/trailer size (some Point Grey do)
MAX_LEADER_TRAILER = 1024
#: larger payloads are split into several transfers (then copied into the frame buffer)
MAX_SINGLE_TRANSFER = 32 << 20
#: endpoint resets tolerated within one read before the stream is declared broken
MAX_RESTARTS_PER_READ = 3


class PayloadType(enum.IntEnum):
    IMAGE = 0x0001
    CHUNK_ONLY = 0x4000
    IMAGE_CHUNKS = 0x4001


@dataclass(frozen=True, slots=True)
class StreamLayout:
    """Transfer sizes agreed with the device through SIRM."""

    payload_size: int
    leader_size: int
    trailer_size: int
    transfer_size: int
    transfer_count: int
    final1_size: int
    final2_size: int
    alignment: int

    @property
    def buffer_size(self) -> int:
        return (self.transfer_size * self.transfer_count + self.final1_size
                + self.final2_size)

    @property
    def pieces(self) -> list[int]:
        return [self.transfer_size] * self.transfer_count + [
            s for s in (self.final1_size, self.final2_size) if s]


def _align(n: int, alignment: int) -> int:
    return (n + alignment - 1) // alignment * alignment


def plan_layout(payload_size: int, required_leader: int, required_trailer: int,
                alignment: int, max_transfer: int = MAX_SINGLE_TRANSFER) -> StreamLayout:
    """Transfer sizes for a payload: one transfer if it fits, else count x size + finals."""
    if payload_size <= 0:
        raise CameraProtocolError(f"camera reports payload size {payload_size}")
    leader = _align(required_leader or MAX_LEADER_TRAILER, alignment)
    trailer = _align(required_trailer or MAX_LEADER_TRAILER, alignment)
    if payload_size <= max_transfer:
        return StreamLayout(payload_size, leader, trailer, _align(payload_size, alignment), 1,
                            0, 0, alignment)
    size = max_transfer // alignment * alignment
    count, rest = divmod(payload_size, size)
    final1 = rest // alignment * alignment
    final2 = _align(rest - final1, alignment) if rest - final1 else 0
    return StreamLayout(payload_size, leader, trailer, size, count, final1, final2, alignment)


def configure_sirm(port: GenCP, sirm: int, payload_size: int,
                   max_transfer: int = MAX_SINGLE_TRANSFER) -> StreamLayout:
    info = port.read_u32(sirm + Sirm.INFO)
    alignment = 1 << ((info >> 24) & 0xFF)
    if alignment > 4096:
        raise CameraProtocolError(f"camera reports payload alignment {alignment} bytes")
    req_leader = port.read_u32(sirm + Sirm.REQ_LEADER_SIZE)
    req_trailer = port.read_u32(sirm + Sirm.REQ_TRAILER_SIZE)
    layout = plan_layout(payload_size, req_leader, req_trailer, alignment, max_transfer)
    port.write(sirm + Sirm.MAX_LEADER_SIZE, struct.pack(
        "<IIIIII", layout.leader_size, layout.transfer_size, layout.transfer_count,
        layout.final1_size, layout.final2_size, layout.trailer_size))
    return layout


def reset_endpoint(dev: Any, ep: int) -> None:
    """Halt then clear halt: the device flushes the stream channel, the host its toggle."""
    # SET_FEATURE(ENDPOINT_HALT) to the endpoint (standard request, endpoint recipient)
    dev.ctrl_transfer(0x02, 0x03, usb.control.ENDPOINT_HALT, ep)
    dev.clear_halt(ep)


def set_stream_enable(port: GenCP, sirm: int, enable: bool) -> None:
    port.write_u32(sirm + Sirm.CONTROL, 1 if enable else 0)


@dataclass(frozen=True, slots=True)
class RawFrame:
    block_id: int
    timestamp_ticks: int
    image: npt.NDArray[np.uint8]
    status: FrameStatus
    frame_counter: int | None  # the FrameCounter chunk, if present
    chunk_timestamp: int | None
    t_host_ns: int


def parse_chunks(payload: memoryview, end: int, limit: int = 16) -> dict[int, bytes] | None:
    """Chunks by id, parsed backwards from `end`: [data][u32 id][u32 length]. None if bad."""
    out: dict[int, bytes] = {}
    pos = end
    for _ in range(limit):
        if pos < 8:
            return None
        cid, length = struct.unpack_from("<II", payload, pos - 8)
        start = pos - 8 - length
        if start < 0:
            return None
        out[cid] = bytes(payload[start : pos - 8]) if length <= 64 else b""
        if start == 0:
            return out  # reached the first chunk (the image)
        pos = start
    return None


class BufferPool:
    """Frame buffers reused once no numpy view of them is alive, at most `count` of them.

    A few are allocated up front, more only when consumers hold on to frames (so the
    memory follows what the pipeline really keeps); past `count` the frame is dropped.
    """

    PREALLOCATED = 4

    def __init__(self, size: int, count: int) -> None:
        self.size = size
        self.count = count
        self._bufs = [array.array("B", bytes(size)) for _ in range(min(count,
                                                                     self.PREALLOCATED))]
        self._next = 0
        self.scratch = array.array("B", bytes(size))

    @property
    def allocated(self) -> int:
        return len(self._bufs)

    def acquire(self) -> array.array[int] | None:
        n = len(self._bufs)
        for k in range(n):
            i = (self._next + k) % n
            # 2 = the list's reference + getrefcount's argument: nothing else holds it
            if sys.getrefcount(self._bufs[i]) <= 2:
                self._next = (i + 1) % n
                return self._bufs[i]
        if n < self.count:
            self._bufs.append(array.array("B", bytes(self.size)))
            return self._bufs[-1]
        return None


class StreamReader:
    """Reads and validates frames from the stream endpoint; counts every anomaly."""

    def __init__(self, dev: Any, ep: int, layout: StreamLayout, width: int, height: int,
                 count: Callable[..., None], *, buffers: int = 64,
                 chunk_ids: tuple[int | None, int | None] = (None, None)) -> None:
        self._dev = dev
        self._ep = ep
        self.layout = layout
        self.width = width
        self.height = height
        self._count = count
        self._pool = BufferPool(layout.buffer_size, buffers)
        self._leader = array.array("B", bytes(layout.leader_size))
        self._trailer = array.array("B", bytes(layout.trailer_size))
        self._pieces: list[array.array[int]] = (
            [array.array("B", bytes(s)) for s in layout.pieces]
            if len(layout.pieces) > 1 else [])
        self._held_leader: bytes | None = None  # a leader read where a trailer was due
        self._last_block_id: int | None = None
        self._ts_chunk_id, self._fc_chunk_id = chunk_ids

    # -- transfers --------------------------------------------------------------------
    def _read(self, buf: array.array[int], deadline: float) -> int:
        left_ms = int((deadline - time.monotonic()) * 1000)
        if left_ms <= 0:
            raise CameraTimeout("stream read deadline passed")
        try:
            return int(self._dev.read(self._ep, buf, left_ms))
        except usb.core.USBTimeoutError as err:
            raise CameraTimeout("stream read timed out") from err
        except usb.core.USBError as err:
            if err.errno == errno.EPIPE:
                self._count("stream_resets")
                self._held_leader = None
                reset_endpoint(self._dev, self._ep)
                raise _Restart from err
            if err.errno == errno.EOVERFLOW:
                self._count("stray_transfers")
                raise _Restart from err
            raise

    @staticmethod
    def _magic(buf: array.array[int] | bytes, n: int) -> int:
        return int(struct.unpack_from("<I", buf)[0]) if n >= 4 else 0

    def read(self, timeout_s: float) -> RawFrame:
        """The next frame (possibly flagged INCOMPLETE/CORRUPT); CameraTimeout if none."""
        deadline = time.monotonic() + timeout_s
        restarts = 0
        while True:
            try:
                frame = self._read_one(deadline)
            except _Restart as err:
                restarts += 1
                if restarts > MAX_RESTARTS_PER_READ:
                    raise CameraProtocolError(
                        f"stream endpoint 0x{self._ep:02X} keeps failing after {restarts - 1} "
                        "resets") from err
                continue
            if frame is not None:
                return frame

    def _read_one(self, deadline: float) -> RawFrame | None:
        if self._held_leader is not None:
            leader = self._held_leader
            self._held_leader = None
        else:
            n = self._read(self._leader, deadline)
            if n < LEADER.size or self._magic(self._leader, n) != LEADER_MAGIC:
                self._count("stray_transfers")  # mid-frame after a reset, or garbage
                return None
            leader = self._leader.tobytes()[:n]
        (_, _, _, block_id, _, ptype, ts, pixfmt, width, height, _, _, _pad_x,
         _) = LEADER.unpack_from(leader)
        buf = self._pool.acquire()
        underrun = buf is None
        if buf is None:
            buf = self._pool.scratch
        received, trailer = self._read_payload(buf, deadline)
        if trailer is None:
            n = self._read(self._trailer, deadline)
            magic = self._magic(self._trailer, n)
            if magic == LEADER_MAGIC and n >= LEADER.size:
                self._held_leader = self._trailer.tobytes()[:n]  # trailer lost
                trailer = None
            elif magic == TRAILER_MAGIC and n >= TRAILER.size:
                trailer = self._trailer.tobytes()[:n]
            else:
                self._count("stray_transfers")
        t_host = time.monotonic_ns()
        if underrun:
            self._count("underruns")
            self._note_block(block_id)
            return None
        return self._finish(buf, block_id, ptype, ts, pixfmt, width, height, received,
                            trailer, t_host)

    def _read_payload(self, buf: array.array[int], deadline: float) -> tuple[int, bytes | None]:
        """Bytes received, and the trailer if it came early (short payload)."""
        if not self._pieces:
            n = self._read(buf, deadline)
            if self._looks_like_trailer(buf, n):
                return 0, buf.tobytes()[:n]
            return n, None
        view = memoryview(buf)
        pos = 0
        for piece in self._pieces:
            n = self._read(piece, deadline)
            if self._looks_like_trailer(piece, n):
                return pos, piece.tobytes()[:n]
            view[pos : pos + n] = memoryview(piece)[:n]
            pos += n
            if n < len(piece):
                break  # a short transfer ends the payload
        return pos, None

    def _looks_like_trailer(self, buf: array.array[int], n: int) -> bool:
        return (TRAILER.size <= n <= self.layout.trailer_size
                and self._magic(buf, n) == TRAILER_MAGIC)

    def _note_block(self, block_id: int) -> None:
        last = self._last_block_id
        if last is not None and block_id > last + 1:
            self._count("block_id_gaps", block_id - last - 1)
        self._last_block_id = block_id

    def _finish(self, buf: array.array[int], block_id: int, ptype: int, ts: int, pixfmt: int,
                width: int, height: int, received: int, trailer: bytes | None,
                t_host: int) -> RawFrame:
        status = FrameStatus.OK
        image_bytes = self.width * self.height
        self._note_block(block_id)
        if pixfmt != MONO8 or width != self.width or height != self.height:
            self._count("size_mismatch")
            status = FrameStatus.CORRUPT
        if trailer is None:
            self._count("payload_incomplete")
            status = max(status, FrameStatus.INCOMPLETE)
        else:
            _, _, _, t_block, t_status, _, valid = TRAILER.unpack_from(trailer)[:7]
            if t_block != block_id:
                self._count("block_id_mismatch")
                status = FrameStatus.CORRUPT
            if t_status != 0:
                self._count("trailer_errors")
                status = FrameStatus.CORRUPT
            if valid != received:
                self._count("size_mismatch")
                status = FrameStatus.CORRUPT
            elif received < self.layout.payload_size:
                self._count("payload_incomplete")
                status = max(status, FrameStatus.INCOMPLETE)
        if received < image_bytes and status is FrameStatus.OK:
            status = FrameStatus.INCOMPLETE
        frame_counter = chunk_ts = None
        if ptype in (PayloadType.IMAGE_CHUNKS, PayloadType.CHUNK_ONLY) and \
                status is FrameStatus.OK:
            chunks = parse_chunks(memoryview(buf), received)
            if chunks is None:
                self._count("chunk_errors")
            else:
                frame_counter = self._chunk_u64(chunks, self._fc_chunk_id)
                chunk_ts = self._chunk_u64(chunks, self._ts_chunk_id)
        if status is FrameStatus.OK:
            self._count("completed")
        if status is not FrameStatus.OK and received < image_bytes:
            memoryview(buf)[max(received, 0) : image_bytes] = bytes(image_bytes - received)
        image = np.frombuffer(buf, np.uint8, count=image_bytes).reshape(self.height, self.width)
        image.flags.writeable = False
        return RawFrame(block_id, ts, image, status, frame_counter, chunk_ts, t_host)

    @staticmethod
    def _chunk_u64(chunks: dict[int, bytes], cid: int | None) -> int | None:
        if cid is None:
            return None
        data = chunks.get(cid)
        if data is None or len(data) not in (4, 8):
            return None
        return int.from_bytes(data, "little")


class _Restart(Exception):
    """The transfer sequence broke (endpoint reset, overflow): start at a leader."""

"""`Recorder`: MCAP logging on one writer thread behind a bounded queue.

The callers (acquisition, the ordered stage, the CAN publisher) must never wait for the
disk, so `log` only appends a reference to a bounded queue and returns; when the queue
is full the message is dropped and counted. The writer takes the queue's contents in
batches: it is woken by an image (each frame's), by a backlog of `_WAKE_BATCH`
messages, or by its sync timer, not by every small message (at 100 Hz that was ~800
thread wake-ups a second, each a condition notify in the producer). The writer thread
encodes, writes chunks, and every `fsync_interval_s` ends the current chunk
(`mcap.writer.Writer.flush`) and fsyncs, so a crash (kill -9, power loss) loses about
that much. An unfinished file is readable up to its last complete chunk
(`rigd.record.reader`) and `rigd recover` makes it a finished one.

Files rotate by size or age into ``PREFIX-YYYYmmdd-HHMMSS-NNN.mcap`` (UTC wall time of
the file's start, NNN the file's number in this recording). Each file is complete on its
own: header, a ``rigd`` metadata record (version, configuration), a ``/events`` config
message, the messages, and on rotation or `close` the summary and indexes.

A write error (disk full, device gone) stops the recording: `alarm` says why, the error
is counted, and from then on `log` returns False at once. Nothing is raised to callers at
run time; only a topic without a schema (a programming error) raises, in `log` itself.

Bounds: `queue_depth` messages, of which at most `max_queued_images` images (~300 kB
each), so a stalled disk costs bounded memory. The MCAP ``sequence`` of a JSON message
counts every `log` call on its topic, dropped or not, so drops show as gaps in the file;
an image's sequence is the camera's frame counter.

Times: ``log_time_ns`` is the host's monotonic time the data was received or produced,
``publish_time_ns`` the device's own time where it has one (RIG.md, "Time").
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import enum
import errno
import io
import json
import logging
import math
import operator
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from mcap.opcode import Opcode
from mcap.records import ChunkIndex, MessageIndex
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from drivers.camera.base import Frame
from rigd import __version__
from rigd.errors import RigdError
from rigd.record import schemas
from rigd.record.schemas import IMAGE_TOPIC

log = logging.getLogger(__name__)

_MiB = 1024 * 1024
_UINT32 = 0xFFFFFFFF
COMPRESSIONS = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4}


class RecorderError(RigdError):
    """The recording cannot start (directory missing and not creatable, bad option)."""


@dataclass(frozen=True, slots=True)
class RecorderStats:
    """A snapshot of the recorder's counters (all since the recorder started)."""

    written: int  # messages written to a file (handed to the MCAP writer)
    dropped: int  # messages refused: queue full, recording stopped, or unencodable
    bytes_written: int  # bytes written to disk over all files
    files: int  # files opened
    queue_depth: int
    queue_capacity: int
    errors: int  # write errors (the first one stops the recording) and encode errors
    images_decimated: int  # images left out by `image_every_n` (not a drop)
    syncs: int  # flush+fsync cycles
    current_file: str | None
    alarm: str | None
    dropped_by_topic: Mapping[str, int] = field(default_factory=dict)
    written_by_topic: Mapping[str, int] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class _Item:
    topic: str
    obj: Any
    log_time_ns: int
    publish_time_ns: int
    sequence: int


#: queued messages that wake the writer even without an image (an image always does)
_WAKE_BATCH = 64


class BinarySink(Protocol):
    """Where a Recorder's bytes go: an unbuffered binary file, or a stand-in for one."""

    def write(self, data: bytes | bytearray | memoryview, /) -> int | None: ...

    def flush(self) -> None: ...

    def fileno(self) -> int: ...

    def close(self) -> None: ...


class _CountingFile:
    """The file under the MCAP writer: counts bytes (a cheap `tell`) and finishes
    short writes, so the writer never sees a partial write as success."""

    def __init__(self, raw: BinarySink) -> None:
        self._raw = raw
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = self._raw.write(view)
            if n is None:  # non-blocking raw file with nothing written: treat as full
                raise OSError(errno.EAGAIN, "write would block")
            if n == 0:
                raise OSError(errno.ENOSPC, "write made no progress")
            view = view[n:]
            self._pos += n
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        self._raw.flush()

    def fsync(self) -> None:
        try:
            fileno = self._raw.fileno()
        except (AttributeError, OSError, ValueError):
            return  # not backed by a file descriptor (an in-memory stream)
        os.fsync(fileno)

    def close(self) -> None:
        self._raw.close()


def _plain_config(config: Any) -> dict[str, Any]:
    """The configuration (a dict or a dataclass) as JSON data; odd leaves (paths) as str."""
    if config is None:
        return {}
    plain = schemas.to_jsonable(config, fallback=str)
    if not isinstance(plain, dict):
        raise RecorderError(f"recording config must be a mapping or a dataclass, got {plain!r}")
    return plain


def _default_open(path: Path) -> BinarySink:
    # Exclusive create: never clobber a file of an earlier run. Unbuffered: the MCAP
    # writer already hands over whole records and chunks.
    return open(path, "xb", buffering=0)


# -- the hot path: cheaper encodings with the same bytes ------------------------------
# At 100 Hz the writer thread handles ~800 messages a second (image, frame info, slip,
# stage times, CAN frames, sensor readings). Profiled, it spent about half its time in the
# generic JSON walk of `schemas.encode`, a quarter in mcap's per-message record building
# (seven struct.pack calls and seeks per message) and the rest copying each 300 kB image
# four times before it reached the chunk. What follows produces byte-identical output
# (tests compare with `schemas` and with the plain mcap Writer) at a fraction of the cost;
# anything unusual takes the general path.


class _Slow(Exception):
    """A value the fast JSON path does not handle: encode with `schemas.encode`."""


_NoneType = type(None)
_JSON_SCALARS = frozenset([str, int, bool, _NoneType])
_FIELD_NAMES: dict[type, tuple[str, ...]] = {}
_REQUIRED: dict[str, frozenset[str]] = {}
_JSON = json.JSONEncoder(allow_nan=False, separators=(",", ":"))


def _fields_of(cls: type) -> tuple[str, ...]:
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = tuple(f.name for f in dataclasses.fields(cls))
        _FIELD_NAMES[cls] = names
    return names


def _fast_value(value: Any) -> Any:
    """`schemas.to_jsonable(value)` for plain values; `_Slow` for the rest."""
    t = type(value)
    if t in _JSON_SCALARS:
        return value
    if t is float:
        return value if math.isfinite(value) else None
    if isinstance(value, enum.IntEnum):
        return int(value)
    if t is dict or dataclasses.is_dataclass(value):
        return _fast_dict(value)
    if t is list or t is tuple:
        return [_fast_value(v) for v in value]
    raise _Slow


def _fast_dict(obj: Any) -> dict[str, Any]:
    """`schemas._to_dict(obj)` (IntEnum fields get their ``_name`` companion)."""
    if type(obj) is dict:
        items: Mapping[str, Any] = obj
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        items = {name: getattr(obj, name) for name in _fields_of(type(obj))}
    else:
        raise _Slow
    out: dict[str, Any] = {}
    for key, value in items.items():
        if type(key) is not str:
            raise _Slow
        out[key] = _fast_value(value)
        if isinstance(value, enum.IntEnum) and f"{key}_name" not in items:
            out[f"{key}_name"] = value.name
    return out


def encode_json(topic: str, obj: Any) -> bytes:
    """`schemas.encode(topic, obj)`, the same bytes, faster for dicts and dataclasses of
    plain values (the general path for numpy values, bytes, other enums, missing fields)."""
    required = _REQUIRED.get(topic)
    if required is None:
        required = frozenset(schemas.topic(topic).required)
        _REQUIRED[topic] = required
    try:
        out = _fast_dict(obj)
    except _Slow:
        return schemas.encode(topic, obj)
    if not required <= out.keys():
        return schemas.encode(topic, obj)  # raises EncodeError naming the fields
    return _JSON.encode(out).encode()


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _pb_field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field (wire type 2)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


_RAW = schemas.RawImage.DESCRIPTOR.fields_by_name
_DATA_FIELD = _RAW["data"].number
_FRAME_ID_FIELD = _RAW["frame_id"].number
# The hand-built message relies on `data` and `frame_id` being the last two fields by
# number (protobuf serialises in field-number order); checked once below.
_LAYOUT_OK = max(f.number for f in _RAW.values()
                 if f.name not in ("data", "frame_id")) < _DATA_FIELD < _FRAME_ID_FIELD
_FRAME_ID_BYTES = _pb_field(_FRAME_ID_FIELD, schemas.IMAGE_FRAME_ID.encode())


def image_parts(image: Any, t_ns: int) -> tuple[bytes | memoryview, ...]:
    """The `foxglove.RawImage` message of `schemas.encode_image(image, t_ns)` as pieces
    whose concatenation is the same bytes; the pixels are a view of `image`, not a copy
    (they are copied once, into the chunk). ValueError as `schemas.image_encoding`."""
    encoding = schemas.image_encoding(image)
    if not _LAYOUT_OK or image.size == 0:
        return (schemas.encode_image(image, t_ns),)
    height, width = image.shape[:2]
    channels = 1 if image.ndim == 2 else image.shape[2]
    head = schemas.RawImage(width=width, height=height, encoding=encoding,
                            step=width * channels)
    head.timestamp.seconds, head.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)
    pixels = np.ascontiguousarray(image).data.cast("B")
    return (head.SerializeToString() + _varint(_DATA_FIELD << 3 | 2) + _varint(len(pixels)),
            pixels, _FRAME_ID_BYTES)


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, seq, times
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, size, crc


class _FastWriter(Writer):
    """`mcap.writer.Writer` with cheaper messages and chunks; the same bytes.

    `add_message_parts` writes a message record straight into the chunk being built
    (one struct.pack; the data's pieces copied once, no join), and a finished chunk goes
    to the stream from the chunk buffer itself (no copies to build the record), with
    each message index packed in one call. This reaches into mcap 1.6's private state;
    where that is not as expected (another mcap version) or not needed (compression,
    data CRCs, no chunking) it falls back to the library's own code.
    """

    def __init__(self, output: Any, *, chunk_size: int, compression: CompressionType,
                 index_types: IndexType, enable_crcs: bool) -> None:
        super().__init__(output, chunk_size=chunk_size, compression=compression,
                         index_types=index_types, enable_crcs=enable_crcs)
        state = self.__dict__
        builder = state.get("_Writer__chunk_builder")
        self._fast = (
            compression == CompressionType.NONE
            and builder is not None
            and isinstance(getattr(getattr(builder, "record_writer", None), "_buffer", None),
                           io.BytesIO)
            and all(f"_Writer__{name}" in state for name in (
                "statistics", "stream", "chunk_indices", "chunk_size", "index_types",
                "enable_crcs", "enable_data_crcs", "record_builder"))
            and not state["_Writer__enable_data_crcs"]
            and hasattr(builder, "message_indices") and hasattr(builder, "num_messages")
        )
        self._chunk_limit = chunk_size
        self._index_messages = bool(index_types & IndexType.MESSAGE)
        self._crcs = enable_crcs

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        self.add_message_parts(channel_id, log_time, (data,), publish_time, sequence)

    def add_message_parts(self, channel_id: int, log_time: int,
                          parts: Sequence[bytes | memoryview], publish_time: int,
                          sequence: int = 0) -> None:
        if not self._fast:
            data = parts[0] if len(parts) == 1 else b"".join(parts)
            super().add_message(channel_id, log_time, bytes(data), publish_time, sequence)
            return
        st = self._Writer__statistics  # type: ignore[attr-defined]
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        cb = self._Writer__chunk_builder  # type: ignore[attr-defined]
        buf = cb.record_writer._buffer
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id,
                                                                  records=[])
        offset = buf.tell()
        index.records.append((log_time, offset))
        cb.num_messages += 1
        size = sum(len(p) for p in parts)
        buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + size, channel_id, sequence,
                                     log_time, publish_time))
        for part in parts:
            buf.write(part)
        if offset + 31 + size > self._chunk_limit:
            self._Writer__finalize_chunk()

    def _Writer__finalize_chunk(self) -> None:  # overrides Writer.__finalize_chunk
        if not self._fast:
            Writer._Writer__finalize_chunk(self)  # type: ignore[attr-defined]
            return
        cb = self._Writer__chunk_builder  # type: ignore[attr-defined]
        if cb.num_messages == 0:
            return
        self._Writer__statistics.chunk_count += 1  # type: ignore[attr-defined]
        self._Writer__flush()  # type: ignore[attr-defined]  # records before the chunk
        stream = self._Writer__stream  # type: ignore[attr-defined]
        old = cb.record_writer._buffer
        cb.record_writer._buffer = io.BytesIO()
        with old.getbuffer() as data:
            size = len(data)
            crc = zlib.crc32(data) if self._crcs else 0
            start = stream.tell()
            # record: start, end, size, crc, compression "" (u32 length 0), data length
            length = 8 + 8 + 8 + 4 + 4 + 8 + size
            stream.write(_CHUNK_HEAD.pack(Opcode.CHUNK, length, cb.message_start_time,
                                          cb.message_end_time, size, crc)
                         + struct.pack("<IQ", 0, size))
            stream.write(data)
        old.close()
        chunk_index = ChunkIndex(
            message_start_time=cb.message_start_time,
            message_end_time=cb.message_end_time,
            chunk_start_offset=start,
            chunk_length=9 + length,
            message_index_offsets={},
            message_index_length=0,
            compression="",
            compressed_size=size,
            uncompressed_size=size,
        )
        if self._index_messages:
            index_start = stream.tell()
            records: list[bytes] = []
            pos = 0
            for channel_id, index in cb.message_indices.items():
                chunk_index.message_index_offsets[channel_id] = index_start + pos
                n = len(index.records)
                flat = [x for entry in index.records for x in entry]
                record = struct.pack(f"<BQHI{2 * n}Q", Opcode.MESSAGE_INDEX, 6 + 16 * n,
                                     channel_id, 16 * n, *flat)
                records.append(record)
                pos += len(record)
            stream.write(b"".join(records))
            chunk_index.message_index_length = pos
        self._Writer__chunk_indices.append(chunk_index)  # type: ignore[attr-defined]
        cb.message_end_time = 0
        cb.message_indices.clear()
        cb.message_start_time = 0
        cb.num_messages = 0


class Recorder:
    """Records rigd topics into rotating MCAP files (see the module docstring).

    `open_file` is where bytes go (default: a new file opened exclusively); tests use it
    to inject a disk that fails. `config` is the resolved configuration, stored in the
    ``rigd`` metadata record and as a ``/events`` message of kind ``config``.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        prefix: str = "rigd",
        rotate_bytes: int | None = 2048 * _MiB,
        rotate_s: float | None = 600.0,
        image_every_n: int = 1,
        chunk_size: int = 2 * _MiB,
        compression: str = "none",
        fsync_interval_s: float = 1.0,
        queue_depth: int = 1024,
        max_queued_images: int = 64,
        config: Any = None,
        open_file: Callable[[Path], BinarySink] | None = None,
    ) -> None:
        if not hasattr(Writer, "flush"):  # added in mcap 1.6; without it no crash bound
            raise RecorderError("recording needs mcap >= 1.6 (Writer.flush ends a chunk)")
        if compression not in COMPRESSIONS:
            raise RecorderError(
                f"recording compression {compression!r}: use one of {sorted(COMPRESSIONS)} "
                "(zstd costs ~2.3 ms per 640x480 frame, too slow for 100 Hz images)"
            )
        for name, value in (("image_every_n", image_every_n), ("queue_depth", queue_depth),
                            ("chunk_size", chunk_size), ("max_queued_images", max_queued_images)):
            if value < 1:
                raise RecorderError(f"recording {name} must be >= 1, got {value}")
        if fsync_interval_s <= 0:
            raise RecorderError(f"recording fsync_interval_s must be > 0, got {fsync_interval_s}")
        self.directory = Path(directory)
        self.prefix = prefix
        self.rotate_bytes = rotate_bytes
        self.rotate_s = rotate_s
        self.image_every_n = image_every_n
        self.chunk_size = chunk_size
        self.compression = compression
        self.fsync_interval_s = fsync_interval_s
        self.max_queued_images = max_queued_images
        self.config: dict[str, Any] = _plain_config(config)
        self._open_file = open_file or _default_open

        self._queue_depth = queue_depth
        self._wake_at = min(_WAKE_BATCH, max(1, queue_depth // 2))
        # the queue: appended to by log() and taken whole by the writer, both under _lock;
        # _pending counts the queued messages and those the writer took and has not
        # handled yet (the bound: a batch in the writer's hands still holds memory)
        self._items: collections.deque[_Item] = collections.deque()
        self._pending = 0
        self._wake = threading.Event()
        self._closing = False
        self._lock = threading.Lock()  # caller-side counters (many producer threads)
        self._sequence: dict[str, int] = {}
        self._dropped: dict[str, int] = {}
        self._queued_images = 0
        self._frames_offered = 0
        self._images_decimated = 0
        self._stopped = threading.Event()  # set on close() or after a write error
        self._alarm: str | None = None

        # writer-thread state
        self._thread: threading.Thread | None = None
        self._writer: _FastWriter | None = None
        self._file: _CountingFile | None = None
        self._path: Path | None = None
        self._channels: dict[str, int] = {}
        self._file_opened_s = 0.0
        self._file_index = 0
        self._dirty = False
        self._written: dict[str, int] = {}
        self._bytes_closed_files = 0
        self._files = 0
        self._errors = 0
        self._syncs = 0
        self.paths: list[Path] = []  # every file this recorder opened, in order

    # -- life cycle -------------------------------------------------------------------
    def start(self) -> Recorder:
        """Open the first file and start the writer thread; `RecorderError` if it cannot."""
        if self._thread is not None:
            raise RecorderError("recorder already started")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._open_next()
        except OSError as err:
            raise RecorderError(f"{self.directory}: cannot start recording: {err}") from err
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 30.0) -> bool:
        """Drain the queue, finish the file (summary, indexes) and stop the thread.

        Returns False if the writer did not finish within `timeout_s` (a hung disk). Safe
        to call twice. The daemon calls it on SIGTERM.
        """
        thread = self._thread
        if thread is None:
            return True
        with self._lock:  # log() checks under this lock: nothing is queued after this
            self._stopped.set()  # later log() calls are refused and counted
            self._closing = True
        self._wake.set()
        thread.join(max(0.0, timeout_s))
        return not thread.is_alive()

    finish = close

    def __enter__(self) -> Recorder:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- producers (any thread; never block) --------------------------------------------
    def log(
        self, topic: str, obj: Any, log_time_ns: int, publish_time_ns: int | None = None
    ) -> bool:
        """Queue `obj` (dataclass or dict; a Frame or uint8 array on /camera/image).

        Returns False, and counts a drop, when the queue is full or the recording has
        stopped. Raises `UnknownTopicError` for a topic without a schema (a programming
        error, not a runtime condition).
        """
        if topic not in schemas.ALL_TOPICS:
            raise schemas.UnknownTopicError(topic)
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        try:
            times_ok = 0 <= operator.index(log_time_ns) < 2**64 and \
                0 <= operator.index(publish_time_ns) < 2**64
        except TypeError:
            times_ok = False
        if not times_ok:  # MCAP times are uint64 ns: a float or negative time is a bug
            self._count_error()
            self._count_drop(topic)
            log.warning("not recorded on %s: bad time %r / %r", topic, log_time_ns,
                        publish_time_ns)
            return False
        is_image = topic == IMAGE_TOPIC
        with self._lock:
            seq = self._sequence.get(topic, 0)
            self._sequence[topic] = seq + 1
            if is_image and isinstance(obj, Frame):
                seq = obj.seq  # the camera's own counter: gaps show dropped frames
            if self._stopped.is_set() or self._pending >= self._queue_depth or (
                is_image and self._queued_images >= self.max_queued_images
            ):
                self._dropped[topic] = self._dropped.get(topic, 0) + 1
                return False
            if is_image:
                self._queued_images += 1
            self._items.append(_Item(topic, obj, int(log_time_ns), int(publish_time_ns),
                                     seq & _UINT32))
            self._pending += 1
            wake = is_image or len(self._items) >= self._wake_at
        if wake and not self._wake.is_set():
            self._wake.set()
        return True

    def log_image(self, frame: Frame) -> bool:
        """Log `frame`: its `/camera/frame_info` always, its image every `image_every_n`.

        log_time is the host receive time, publish_time and the RawImage timestamp the
        device time. The image array is queued by reference: producers must not reuse
        its buffer. Returns False if anything was dropped (decimation is not a drop).
        """
        with self._lock:
            keep = self._frames_offered % self.image_every_n == 0
            self._frames_offered += 1
            if not keep:
                self._images_decimated += 1
        ok = True
        if keep:
            ok = self.log(IMAGE_TOPIC, frame, frame.t_host_ns, frame.t_ns)
        info = schemas.frame_info(frame, image_logged=keep and ok)
        return self.log("/camera/frame_info", info, frame.t_host_ns, frame.t_ns) and ok

    # -- status -----------------------------------------------------------------------
    @property
    def alarm(self) -> str | None:
        """Why the recording stopped (write error), or None while it is fine."""
        return self._alarm

    @property
    def current_path(self) -> Path | None:
        return self._path

    def stats(self) -> RecorderStats:
        with self._lock:
            dropped = dict(self._dropped)
            decimated = self._images_decimated
        written = dict(self._written)
        current = self._file  # the writer thread may swap it meanwhile
        file_bytes = current.tell() if current is not None else 0
        return RecorderStats(
            written=sum(written.values()),
            dropped=sum(dropped.values()),
            bytes_written=self._bytes_closed_files + file_bytes,
            files=self._files,
            queue_depth=self._pending,
            queue_capacity=self._queue_depth,
            errors=self._errors,
            images_decimated=decimated,
            syncs=self._syncs,
            current_file=str(self._path) if self._path is not None else None,
            alarm=self._alarm,
            dropped_by_topic=dropped,
            written_by_topic=written,
        )

    # -- writer thread ----------------------------------------------------------------
    def _run(self) -> None:
        # At the daemon's priority, not below: a niced thread preempted while it holds the
        # GIL stalls the camera's and the ordered stage's threads (drivers/priority.py).
        next_sync = time.monotonic() + self.fsync_interval_s
        while True:
            self._wake.wait(max(0.0, next_sync - time.monotonic()))
            self._wake.clear()  # before taking the batch: a later log() wakes us again
            with self._lock:
                batch, self._items = self._items, collections.deque()
                closing = self._closing
            n = len(batch)
            images = self._write_batch(batch)
            del batch  # the images' memory goes before the bound frees their places
            with self._lock:
                self._pending -= n
                self._queued_images -= images
            now = time.monotonic()
            if now >= next_sync:
                if self._writer is not None and self._dirty:
                    self._guarded(self._sync)
                next_sync = now + self.fsync_interval_s
            if self._writer is not None and self._rotation_due(now):
                self._guarded(self._rotate)
            if closing:  # log() refuses since close(): that batch was the last
                break
        if self._writer is not None:
            self._guarded(self._finish_file)

    def _write_batch(self, batch: collections.deque[_Item]) -> int:
        """Write (or, once stopped by an error, count as dropped) a batch; the number of
        images in it."""
        now = time.monotonic()
        images = 0
        for item in batch:
            if item.topic == IMAGE_TOPIC:
                images += 1
            if self._writer is None:  # stopped by an error: discard, counted
                self._count_drop(item.topic)
                continue
            self._guarded(self._write, item)
            if self._writer is not None and self._rotation_due(now):
                self._guarded(self._rotate)
        return images

    def _guarded(self, fn: Callable[..., None], *args: Any) -> None:
        """Run a writer step; a disk error stops the recording with an alarm."""
        try:
            fn(*args)
        except OSError as err:
            self._fail(err)
        except Exception as err:  # a bug must raise the alarm, not kill the thread silently
            log.exception("recorder writer step failed")
            self._fail(err)

    def _fail(self, err: Exception) -> None:
        # Stop before the alarm shows: whoever sees the alarm sees log() refuse.
        self._stopped.set()
        self._count_error()
        where = self._path if self._path is not None else self.directory
        self._alarm = f"recording stopped: {where}: {err}"
        log.error("%s", self._alarm)
        if self._file is not None:
            self._bytes_closed_files += self._file.tell()
            with contextlib.suppress(OSError):
                self._file.close()
        self._writer = None
        self._file = None

    def _count_error(self) -> None:
        with self._lock:  # both the callers and the writer thread count errors
            self._errors += 1

    def _count_drop(self, topic: str) -> None:
        with self._lock:
            self._dropped[topic] = self._dropped.get(topic, 0) + 1

    def _write(self, item: _Item) -> None:
        assert self._writer is not None
        parts: Sequence[bytes | memoryview]
        try:
            if item.topic == IMAGE_TOPIC:
                obj = item.obj
                parts = (image_parts(obj.image, obj.t_ns) if isinstance(obj, Frame)
                         else image_parts(obj, item.publish_time_ns))
            else:
                parts = (encode_json(item.topic, item.obj),)
        except (ValueError, TypeError) as err:
            # A producer bug must not stop the recording: count it, keep the reason.
            self._count_error()
            self._count_drop(item.topic)
            log.warning("not recorded on %s: %s", item.topic, err)
            return
        channel_id = self._channels.get(item.topic)
        if channel_id is None:
            channel_id = self._register(item.topic)
        self._writer.add_message_parts(channel_id, item.log_time_ns, parts,
                                       item.publish_time_ns, item.sequence)
        self._written[item.topic] = self._written.get(item.topic, 0) + 1
        self._dirty = True

    def _register(self, topic: str) -> int:
        assert self._writer is not None
        if topic == IMAGE_TOPIC:
            fds = build_file_descriptor_set(schemas.RawImage)
            schema_id = self._writer.register_schema(
                schemas.IMAGE_SCHEMA_NAME, schemas.PROTOBUF_ENCODING, fds.SerializeToString())
            encoding = schemas.PROTOBUF_ENCODING
        else:
            t = schemas.topic(topic)
            schema_id = self._writer.register_schema(
                t.schema_name, schemas.JSONSCHEMA_ENCODING, t.schema_bytes())
            encoding = schemas.JSON_ENCODING
        channel_id: int = self._writer.register_channel(topic, encoding, schema_id)
        self._channels[topic] = channel_id
        return channel_id

    def _sync(self) -> None:
        """End the chunk in progress, hand it to the OS and fsync: the crash horizon."""
        assert self._writer is not None and self._file is not None
        self._writer.flush()
        self._file.fsync()
        self._syncs += 1
        self._dirty = False

    def _rotation_due(self, now_s: float) -> bool:
        assert self._file is not None
        if self.rotate_bytes is not None and self._file.tell() >= self.rotate_bytes:
            return True
        return self.rotate_s is not None and now_s - self._file_opened_s >= self.rotate_s

    def _rotate(self) -> None:
        self._finish_file()
        self._open_next()

    def _finish_file(self) -> None:
        assert self._writer is not None and self._file is not None
        writer, file = self._writer, self._file
        self._writer = None  # an error below leaves no half-usable writer behind
        writer.finish()
        file.flush()
        file.fsync()
        self._file = None
        self._bytes_closed_files += file.tell()
        file.close()
        self._syncs += 1

    def _next_path(self) -> Path:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        while True:
            path = self.directory / f"{self.prefix}-{stamp}-{self._file_index:03d}.mcap"
            self._file_index += 1
            if not path.exists():
                return path

    def _open_next(self) -> None:
        path = self._next_path()
        raw = self._open_file(path)
        self._path = path
        self._file = _CountingFile(raw)
        self._files += 1
        self.paths.append(path)
        self._file_opened_s = time.monotonic()
        self._channels = {}
        writer = _FastWriter(
            self._file,  # duck-typed stream: write/tell/flush
            chunk_size=self.chunk_size,
            compression=COMPRESSIONS[self.compression],
            # No attachment index: mcap would write a summary offset to an empty group,
            # which `pymcap-cli doctor` rejects (rigd writes no attachments).
            index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
            enable_crcs=True,
        )
        writer.start(profile="", library=f"rigd/{__version__} {LIBRARY_IDENTIFIER}")
        writer.add_metadata("rigd", self._metadata(path))
        self._writer = writer
        now_ns = time.monotonic_ns()
        self._write(_Item("/events", {"kind": "config", "text": f"rigd {__version__}",
                                      "data": self.config}, now_ns, now_ns, 0))

    def _metadata(self, path: Path) -> dict[str, str]:
        return {
            "rigd_version": __version__,
            "file": path.name,
            "file_index": str(self._files - 1),
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "clock": "log_time: host CLOCK_MONOTONIC ns; publish_time: device time ns",
            "image_every_n": str(self.image_every_n),
            "config": json.dumps(self.config, sort_keys=True),
        }

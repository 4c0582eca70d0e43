"""Reading rigd recordings back, finished or not (for replay, reports and recover).

A finished file (footer, summary, chunk index) is read with `mcap.reader.make_reader`.
An unfinished one (the recorder was killed, the machine lost power) has no summary:
`make_reader` fails on it. It is read record by record from the start, up to the end of
its last complete record, tolerating a truncated or zeroed tail; a complete but corrupt
chunk (CRC mismatch, bad compression) is skipped and counted. Damage mid-file (garbage,
zeros, a broken length field) does not end the walk: it goes on from the next intact
chunk (`rigd.record.resync`), the stretch skipped said in `SalvageInfo.skipped`. A
finished file read this way (`recover`) takes its schemas and channels from its summary
section too, when that section's CRC holds: the writer defines each only once, in the
chunk where it was first used, so that one chunk's damage would otherwise orphan every
later message. This is what `NonSeekingReader(f).iter_messages(log_time_order=False)`
does, done here with mcap's record classes directly so each chunk's place in the file is
known (for the order below) and one bad chunk does not end the salvage.

Messages come in one deterministic total order on both paths: log time, then position in
the file (chunk offset, then place in the chunk), the order of `make_reader`'s merged
iteration. Memory stays bounded by the chunks whose time ranges overlap.
"""

from __future__ import annotations

import heapq
import io
import json
import logging
import mmap
import os
import stat
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema, Statistics
from mcap.stream_reader import breakup_chunk
from mcap.summary import Summary

from rigd.errors import InputError
from rigd.record import resync, schemas

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = resync.RECORD_HEADER  # opcode, record length
_U64 = struct.Struct("<Q")
# what the scan reads of each record: its header and a chunk's fields up to its records
_HEAD_BYTES = 64
# Records not suspected of a wrong length when garbage follows them: chunks and message
# indexes have theirs checked against their fields (`resync.record_fits`); the header is
# never dropped (the scan requires one first).
_LENGTH_TRUSTED = frozenset({Opcode.CHUNK, Opcode.MESSAGE_INDEX, Opcode.HEADER})
_FOOTER_RECORD_BYTES = 1 + 8 + 20  # opcode, length, summary_start, offset_start, crc
# Errors mcap and the record parsers raise on corrupt bytes.
_CORRUPT = (McapError, struct.error, ValueError, EOFError, UnicodeDecodeError, zlib.error,
            RuntimeError, IndexError, KeyError)


@dataclass(frozen=True, slots=True)
class SkippedStretch:
    """Bytes mid-file the scan could not read as records: from the first that is none to
    the intact chunk it read on from. What they held is lost."""

    start: int  # offset of the first byte skipped
    end: int  # offset of the intact chunk after them
    reason: str  # why the record at `start` is none

    @property
    def n_bytes(self) -> int:
        return self.end - self.start


@dataclass(frozen=True, slots=True)
class SalvageInfo:
    """What the salvage scan of an unfinished file found (before decoding chunks)."""

    file_bytes: int
    complete_bytes: int  # up to the end of the last complete record
    chunks: int  # complete chunk records
    stop_reason: str  # why the scan ended: "end of file", "truncated record", ...
    skipped: tuple[SkippedStretch, ...] = ()  # damaged stretches mid-file, in file order

    @property
    def tail_bytes(self) -> int:
        """Bytes after the last complete record: the part lost to the crash."""
        return self.file_bytes - self.complete_bytes

    @property
    def skipped_bytes(self) -> int:
        return sum(s.n_bytes for s in self.skipped)


def describe_skipped(stretches: tuple[SkippedStretch, ...]) -> str:
    """One clause for the damaged stretches a scan skipped ("" if none)."""
    if not stretches:
        return ""
    if len(stretches) == 1:
        [s] = stretches
        return (f"skipped {s.n_bytes} bytes at offset {s.start}, up to the intact chunk at "
                f"offset {s.end} ({s.reason})")
    where = ", ".join(f"{s.start} ({s.n_bytes} bytes)" for s in stretches[:5])
    more = ", ..." if len(stretches) > 5 else ""
    return (f"skipped {sum(s.n_bytes for s in stretches)} bytes in {len(stretches)} damaged "
            f"stretches, at offsets {where}{more}")


@dataclass(slots=True)
class ReadCounters:
    """Counted while iterating (one iteration's worth) and reading metadata."""

    messages: int = 0
    corrupt_offsets: list[int] = field(default_factory=list)  # of records skipped as corrupt
    orphan_messages: int = 0  # skipped: no intact record defines their channel
    decode_errors: int = 0  # messages whose payload did not decode (skipped by `iter`)
    corrupt_metadata: int = 0  # metadata records that failed to parse (skipped by `metadata`)
    by_topic: dict[str, int] = field(default_factory=dict)

    @property
    def corrupt_records(self) -> int:
        """Complete records that failed to parse (skipped), metadata records aside."""
        return len(self.corrupt_offsets)


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One message with its channel and schema, payload not decoded."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    schema: Schema | None
    channel: Channel
    data: bytes


@dataclass(frozen=True, slots=True)
class _SummarySection:
    """What a salvage uses of a finished file's summary section (its CRC held)."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    message_count: int | None  # its Statistics record's, if it has one


@dataclass(frozen=True, slots=True)
class _Record:
    opcode: int
    start: int  # offset of the opcode byte
    end: int  # offset just past the record
    start_time_ns: int  # chunks: message_start_time; messages: log_time; else 0


class Recording:
    """A recording file opened by `open_recording`."""

    def __init__(self, path: Path, *, summary: Summary | None, records: list[_Record] | None,
                 salvage: SalvageInfo | None, finished: bool) -> None:
        self.path = path
        #: True if the file ends with a footer (it was closed properly)
        self.finished = finished
        self._summary = summary
        self._records = records
        #: None for a finished file; what was salvageable for an unfinished one
        self.salvage = salvage
        #: counters of the last completed `iter`/`iter_raw` pass
        self.last_read = ReadCounters()
        self._topics: dict[str, str] | None = None
        self._section: _SummarySection | None = None
        self._section_read = False

    def unfinished_note(self) -> str | None:
        """What a reader of this file is to be told: None if it is finished and was read
        whole; else that it is unfinished, where its reading stops (a crash's torn tail:
        what follows is not read), and which damaged stretches mid-file were skipped."""
        if self.salvage is None:
            return None
        s = self.salvage
        skipped = describe_skipped(s.skipped)
        if self.finished:
            if not skipped:
                return None
            return (f"{self.path}: damaged recording: {skipped}; `rigd recover` writes a "
                    "clean copy of what is readable")
        unread = (f", the last {s.tail_bytes} bytes not read ({s.stop_reason})"
                  if s.tail_bytes else "")
        return (f"{self.path}: unfinished recording (no summary): read to byte "
                f"{s.complete_bytes} of {s.file_bytes}{unread}"
                f"{'; ' + skipped if skipped else ''}; `rigd recover` writes a finished "
                "copy of what is readable")

    @property
    def indexed(self) -> bool:
        """True if read through its summary and chunk index (`make_reader`)."""
        return self._summary is not None

    def _open(self) -> IO[bytes]:
        try:
            return open(self.path, "rb")
        except OSError as err:
            raise InputError(f"{self.path}: cannot read recording: {err}") from err

    # -- contents ---------------------------------------------------------------------
    def topics(self) -> dict[str, str]:
        """Topic -> schema name. An unfinished file is read through once to find them."""
        if self._topics is None:
            if self._summary is not None:
                found = {c.topic: self._schema_name(self._summary.schemas.get(c.schema_id))
                         for c in self._summary.channels.values()}
            else:
                found = {}
                for schema, channel in self._scan_channels():
                    found[channel.topic] = self._schema_name(schema)
            self._topics = dict(sorted(found.items()))
        return dict(self._topics)

    @staticmethod
    def _schema_name(schema: Schema | None) -> str:
        return schema.name if schema is not None else ""

    def message_counts(self, *, counters: ReadCounters | None = None) -> dict[str, int]:
        """Messages per topic: from the statistics if finished, else by reading (what the
        reading skipped counted in `counters`)."""
        if self._summary is not None and self._summary.statistics is not None:
            channels = self._summary.channels
            out: dict[str, int] = {}
            for cid, n in self._summary.statistics.channel_message_counts.items():
                if cid in channels:
                    out[channels[cid].topic] = out.get(channels[cid].topic, 0) + n
            return dict(sorted(out.items()))
        counters = counters if counters is not None else ReadCounters()
        for _ in self.iter_raw(counters=counters):
            pass
        return dict(sorted(counters.by_topic.items()))

    def recorded_config(self) -> dict[str, Any] | None:
        """The configuration the file was recorded with (its ``rigd`` metadata), if it has
        one; one that does not parse is warned about and not used."""
        meta = self.metadata().get("rigd", {})
        if "config" not in meta:
            return None
        try:
            cfg = json.loads(meta["config"])
        except ValueError as err:
            cfg = err
        if not isinstance(cfg, dict):
            log.warning("%s: the configuration recorded in it is unreadable (%s): not used, "
                        "the default measurement instead", self.path,
                        cfg if isinstance(cfg, ValueError) else type(cfg).__name__)
            return None
        return cfg

    def metadata(self, *, counters: ReadCounters | None = None) -> dict[str, dict[str, str]]:
        """Metadata records by name (the recorder writes ``rigd``: version, config).

        A corrupt one is skipped with a warning and counted in `counters`: it holds no
        message, and the recorded configuration it carries has a default to fall back on
        (replay, analyze), so it must not cost the messages.
        """
        counters = counters if counters is not None else ReadCounters()
        if self._summary is not None:
            where = [_Record(Opcode.METADATA, m.offset, m.offset + m.length, 0)
                     for m in self._summary.metadata_indexes]
        else:
            where = [r for r in self._records or [] if r.opcode == Opcode.METADATA]
        out: dict[str, dict[str, str]] = {}
        with self._open() as f:
            for r in where:
                try:
                    [rec] = _read_record(f, r)
                except _CORRUPT as err:
                    counters.corrupt_metadata += 1
                    log.warning("%s: skipped corrupt metadata record at offset %d (%s): the "
                                "recorded configuration it holds is not used", self.path,
                                r.start, err)
                    continue
                out[rec.name] = dict(rec.metadata)
        return out

    @property
    def summary_message_count(self) -> int | None:
        """How many messages the file's summary says it holds; None without an intact
        summary (an unfinished file): what a salvage missed is then not known."""
        if self._summary is not None:
            stats = self._summary.statistics
            return stats.message_count if stats is not None else None
        section = self._summary_section()
        return section.message_count if section is not None else None

    def _summary_section(self) -> _SummarySection | None:
        if not self._section_read:
            with self._open() as f:
                self._section = _read_summary_section(f, self.path, self._records or [])
            self._section_read = True
        return self._section

    # -- messages ---------------------------------------------------------------------
    def iter(self, topics: Iterable[str] | None = None
             ) -> Iterator[tuple[str, int, int, Any]]:
        """Yield ``(topic, log_time_ns, publish_time_ns, obj)`` in total order.

        `obj` is a `schemas.RecordedImage` for RawImage messages (``.image`` is uint8
        (H, W)), a dict for JSON messages, and the raw bytes for other encodings. A
        message that does not decode is skipped and counted in `last_read`.
        """
        counters = self.last_read = ReadCounters()  # (counted as it goes)
        for msg in self.iter_raw(topics, counters=counters):
            try:
                obj = decode_message(msg)
            except (ValueError, UnicodeDecodeError, DecodeError) as err:
                counters.decode_errors += 1
                log.warning("%s: %s message at %d not decoded: %s", self.path, msg.topic,
                            msg.log_time_ns, err)
                continue
            yield msg.topic, msg.log_time_ns, msg.publish_time_ns, obj
        self.last_read = counters

    def iter_raw(self, topics: Iterable[str] | None = None, *,
                 counters: ReadCounters | None = None) -> Iterator[RawMessage]:
        """Messages undecoded, in total order (log time, then file position)."""
        wanted = None if topics is None else frozenset(topics)
        counters = counters if counters is not None else ReadCounters()
        source = (self._iter_indexed(wanted) if self._summary is not None
                  else self._iter_scanned(wanted, counters))
        for msg in source:
            counters.messages += 1
            counters.by_topic[msg.topic] = counters.by_topic.get(msg.topic, 0) + 1
            yield msg
        self.last_read = counters

    def _iter_indexed(self, wanted: frozenset[str] | None) -> Iterator[RawMessage]:
        with self._open() as f:
            # CRCs checked: a flipped bit on disk must not come back as a valid image.
            reader = make_reader(f, validate_crcs=True)
            try:
                for schema, channel, message in reader.iter_messages(
                        topics=None if wanted is None else list(wanted), log_time_order=True):
                    yield RawMessage(channel.topic, message.log_time, message.publish_time,
                                     message.sequence, schema, channel, message.data)
            except _CORRUPT as err:
                raise InputError(
                    f"{self.path}: corrupt recording ({err}); `rigd recover` may salvage it"
                ) from err

    def _iter_scanned(self, wanted: frozenset[str] | None,
                      counters: ReadCounters) -> Iterator[RawMessage]:
        records = self._records or []
        data_records = [r for r in records if r.opcode in (Opcode.CHUNK, Opcode.MESSAGE)]
        # suffix_min[i]: the earliest message any data record from i on can hold; a
        # message at or before it cannot be preceded by anything not yet loaded.
        suffix_min = [0] * (len(data_records) + 1)
        suffix_min[-1] = 2**64
        for i in range(len(data_records) - 1, -1, -1):
            suffix_min[i] = min(data_records[i].start_time_ns, suffix_min[i + 1])
        # The summary's definitions first: those of a corrupt chunk are there too. A
        # chunk's own (CRC checked as well) replace them as they come; they are the same.
        section = self._summary_section()
        schemas_by_id = dict(section.schemas) if section is not None else {}
        channels = dict(section.channels) if section is not None else {}
        heap: list[tuple[int, int, RawMessage]] = []
        order = 0
        next_data = 0
        with self._open() as f:
            for rec in records:
                if rec.opcode not in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.SCHEMA,
                                      Opcode.CHANNEL):
                    continue
                try:
                    loaded = _read_record(f, rec)
                except _CORRUPT as err:
                    counters.corrupt_offsets.append(rec.start)
                    log.warning("%s: skipped corrupt record at offset %d: %s",
                                self.path, rec.start, err)
                    loaded = []
                for item in loaded:
                    if isinstance(item, Schema):
                        schemas_by_id[item.id] = item
                    elif isinstance(item, Channel):
                        channels[item.id] = item
                    elif isinstance(item, Message):
                        channel = channels.get(item.channel_id)
                        if channel is None:
                            # its channel was defined only in a corrupt record (or after
                            # it, which no writer does): its topic cannot even be named
                            counters.orphan_messages += 1
                            continue
                        if wanted is not None and channel.topic not in wanted:
                            continue
                        schema = schemas_by_id.get(channel.schema_id)
                        msg = RawMessage(channel.topic, item.log_time, item.publish_time,
                                         item.sequence, schema, channel, item.data)
                        heapq.heappush(heap, (item.log_time, order, msg))
                        order += 1
                if rec.opcode in (Opcode.CHUNK, Opcode.MESSAGE):
                    next_data += 1
                    while heap and heap[0][0] <= suffix_min[next_data]:
                        yield heapq.heappop(heap)[2]
        while heap:
            yield heapq.heappop(heap)[2]

    def _scan_channels(self) -> Iterator[tuple[Schema | None, Channel]]:
        schemas_by_id: dict[int, Schema] = {}
        with self._open() as f:
            for rec in self._records or []:
                if rec.opcode not in (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL):
                    continue
                try:
                    loaded = _read_record(f, rec)
                except _CORRUPT:
                    continue
                for item in loaded:
                    if isinstance(item, Schema):
                        schemas_by_id[item.id] = item
                    elif isinstance(item, Channel):
                        yield schemas_by_id.get(item.schema_id), item


def _read_record(f: IO[bytes], rec: _Record) -> list[Any]:
    """Parse the complete record `rec` (a chunk is broken up, its CRC checked). Its
    place and framing are checked too: a metadata record's place comes from an index."""
    length = rec.end - rec.start - _RECORD_HEADER.size
    if rec.start < len(MAGIC) or length < 0 or rec.end > os.fstat(f.fileno()).st_size:
        raise ValueError(f"record at {rec.start} to {rec.end} not inside the file")
    f.seek(rec.start)
    if _RECORD_HEADER.unpack(f.read(_RECORD_HEADER.size)) != (rec.opcode, length):
        raise ValueError(f"no record of opcode 0x{rec.opcode:02x} and length {length} there")
    body = f.read(length)
    if len(body) != length:
        raise EOFError(f"record at {rec.start} shorter than its length")
    stream = ReadDataStream(io.BytesIO(body))
    if rec.opcode == Opcode.CHUNK:
        return list(breakup_chunk(Chunk.read(stream), validate_crc=True))
    if rec.opcode == Opcode.MESSAGE:
        return [Message.read(stream, length)]
    if rec.opcode == Opcode.SCHEMA:
        return [Schema.read(stream)]
    if rec.opcode == Opcode.CHANNEL:
        return [Channel.read(stream)]
    if rec.opcode == Opcode.METADATA:
        return [Metadata.read(stream)]
    if rec.opcode == Opcode.STATISTICS:
        return [Statistics.read(stream)]
    if rec.opcode == Opcode.FOOTER:
        return [Footer.read(stream)]
    return []


def _crc32(f: IO[bytes], start: int, end: int) -> int:
    crc = 0
    f.seek(start)
    while start < end:
        block = f.read(min(end - start, 1 << 20))
        if not block:
            break
        crc = zlib.crc32(block, crc)
        start += len(block)
    return crc


def _summary_intact(f: IO[bytes], footer_start: int, footer: Footer) -> bool:
    """True if the footer's summary start is inside the file and the summary's CRC holds
    (or it has none: a file written without CRCs, whose chunks go unchecked as well)."""
    if not len(MAGIC) <= footer.summary_start <= footer_start:
        return False
    # the CRC covers the section and the footer up to (not including) the CRC itself
    return footer.summary_crc in (0, _crc32(f, footer.summary_start,
                                             footer_start + _FOOTER_RECORD_BYTES - 4))


def _read_summary_section(f: IO[bytes], path: Path,
                          records: list[_Record]) -> _SummarySection | None:
    """The schemas, channels and message count of the summary section of a file that
    ends in a footer, if it has one and it is intact (`_summary_intact`). None otherwise."""
    if not records or records[-1].opcode != Opcode.FOOTER:
        return None
    footer_rec = records[-1]
    try:
        [footer] = _read_record(f, footer_rec)
    except _CORRUPT:
        return None
    if footer.summary_start == 0:
        return None
    if not _summary_intact(f, footer_rec.start, footer):
        log.warning("%s: corrupt summary section (fails its CRC) or footer; its schemas and "
                    "channels not used", path)
        return None
    schemas_by_id: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    message_count: int | None = None
    for rec in records:
        if rec.start < footer.summary_start or rec.opcode not in (
                Opcode.SCHEMA, Opcode.CHANNEL, Opcode.STATISTICS):
            continue
        try:
            [item] = _read_record(f, rec)
        except _CORRUPT as err:  # only without a CRC
            log.warning("%s: corrupt summary section (record at offset %d: %s); not used",
                        path, rec.start, err)
            return None
        if isinstance(item, Schema):
            schemas_by_id[item.id] = item
        elif isinstance(item, Channel):
            channels[item.id] = item
        elif isinstance(item, Statistics):
            message_count = item.message_count
    return _SummarySection(schemas_by_id, channels, message_count)


def decode_message(msg: RawMessage) -> Any:
    """The payload of `msg` as a RecordedImage, a dict (JSON) or bytes (anything else)."""
    encoding = msg.channel.message_encoding
    if encoding == schemas.PROTOBUF_ENCODING and msg.schema is not None \
            and msg.schema.name == schemas.IMAGE_SCHEMA_NAME:
        return schemas.decode_image(msg.data, msg.sequence)
    if encoding == schemas.JSON_ENCODING:
        return schemas.decode(msg.topic, msg.data)
    return msg.data


# -- opening --------------------------------------------------------------------------
def _looks_finished(f: IO[bytes], size: int) -> bool:
    if size < 2 * len(MAGIC) + _FOOTER_RECORD_BYTES:
        return False
    f.seek(size - len(MAGIC) - _FOOTER_RECORD_BYTES)
    tail = f.read(_FOOTER_RECORD_BYTES + len(MAGIC))
    opcode, length = _RECORD_HEADER.unpack_from(tail)
    return tail.endswith(MAGIC) and opcode == Opcode.FOOTER and length == 20


def _scan(f: IO[bytes], path: Path, size: int) -> tuple[list[_Record], SalvageInfo]:
    """Walk the record framing from the header on.

    At a record that is none mid-file (garbage, an impossible length or one its fields
    contradict, one running past the end) search on for the next intact chunk and walk on
    from there (`resync`), the stretch skipped recorded; stop where none follows: the
    torn or zeroed tail a crash leaves. Only each record's first bytes are read, through
    `f`'s buffer (the message indexes after a chunk come from it; on a clean 1 GB file a
    third of the time of page faults through a memory map)."""
    fd = f.fileno()
    records: list[_Record] = []
    skipped: list[SkippedStretch] = []
    pos = len(MAGIC)
    chunks = 0
    reason = "end of file"
    while pos < size:
        f.seek(pos)
        head = f.read(_HEAD_BYTES)
        framed = _framed_at(head, pos, size)
        if isinstance(framed, str):
            if not records:  # broken before its header: no recording to resync in
                reason = framed
                break
            # A record read since the last one whose length its fields check (chunks,
            # message indexes) may be the broken one: a length too long jumps over what
            # follows, into bytes that may parse as records for a while before they
            # break. Search from the first such record on then.
            first = len(records)
            while first > 1 and records[first - 1].opcode not in _LENGTH_TRUSTED:
                first -= 1
            search_from = records[first].start if first < len(records) else pos
            resume = _next_intact_chunk(fd, path, search_from + 1, size)
            if resume is None:
                reason = framed
                break
            # an intact chunk inside a record: that record is none, nor what it led to
            cut = next((j for j in range(first, len(records)) if records[j].end > resume),
                       None)
            if cut is not None:
                bogus = records[cut]
                del records[cut:]
                pos = bogus.start
                framed = (f"record of opcode 0x{bogus.opcode:02x} at offset {pos} runs "
                          f"into the intact chunk at offset {resume}")
            skipped.append(SkippedStretch(pos, resume, framed))
            log.warning("%s: %s: skipped %d bytes, read on from the intact chunk at offset "
                        "%d", path, framed, resume - pos, resume)
            pos = resume
            continue
        opcode, end = framed
        if not records and opcode != Opcode.HEADER:
            raise InputError(f"{path}: corrupt MCAP file: no header record after the magic")
        start_time = 0
        if opcode == Opcode.CHUNK:  # message_start_time first
            start_time = _U64.unpack_from(head, _RECORD_HEADER.size)[0]
            chunks += 1
        elif opcode == Opcode.MESSAGE and end - pos >= _RECORD_HEADER.size + 14:
            # channel u16, sequence u32, then log_time
            start_time = _U64.unpack_from(head, _RECORD_HEADER.size + 6)[0]
        records.append(_Record(opcode, pos, end, start_time))
        pos = end
        if opcode == Opcode.FOOTER:
            f.seek(pos)
            if f.read(len(MAGIC)) == MAGIC:
                pos += len(MAGIC)
            break
    if not records:
        raise InputError(f"{path}: corrupt MCAP file: no complete header record ({reason})")
    return records, SalvageInfo(size, pos, chunks, reason, tuple(skipped))


def _framed_at(head: bytes, pos: int, size: int) -> tuple[int, int] | str:
    """(opcode, end offset) of the record at `pos` whose first bytes are `head`, or why
    there is none."""
    if len(head) < _RECORD_HEADER.size:
        return "truncated record header"
    opcode, length = _RECORD_HEADER.unpack_from(head)
    if not resync.is_record_opcode(opcode) or length > resync.MAX_RECORD_BYTES:
        return f"garbage at offset {pos} (opcode 0x{opcode:02x})"
    end = pos + _RECORD_HEADER.size + length
    if end > size:
        return f"truncated record at offset {pos} ({end - size} bytes missing)"
    if not resync.record_fits(head, opcode, 0, end - pos):
        return f"record of opcode 0x{opcode:02x} at offset {pos} whose fields do not fit " \
            f"its length ({length} bytes)"
    return opcode, end


def _next_intact_chunk(fd: int, path: Path, start: int, size: int) -> int | None:
    """`resync.next_intact_chunk` over the file, memory-mapped for the search."""
    try:
        with mmap.mmap(fd, size, access=mmap.ACCESS_READ) as buf:
            return resync.next_intact_chunk(buf, start, size)
    except (OSError, ValueError) as err:  # not mappable: the scan cannot search past it
        log.warning("%s: cannot search past the damage at offset %d: %s", path, start - 1,
                    err)
        return None


def open_recording(path: str | os.PathLike[str], *, salvage: bool = False) -> Recording:
    """Open a recording. `InputError` (naming the file) if it is empty, not MCAP or
    unreadable. With `salvage`, even a finished file is read record by record (skipping
    corrupt chunks instead of failing), as `recover` does."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        raise InputError(f"{p}: no such recording") from None
    except OSError as err:  # a directory on the way we may not enter, a name too long
        raise InputError(f"{p}: cannot open recording: {err.strerror or err}") from err
    if stat.S_ISDIR(mode):  # `[Errno 21] Is a directory` said less
        raise InputError(f"{p}: is a directory, not a recording (give one .mcap file)")
    if not stat.S_ISREG(mode):  # a FIFO or a device: opening it could block forever
        raise InputError(f"{p}: not a regular file, not a recording")
    try:
        f = open(p, "rb")  # noqa: SIM115  (closed by the `with` below; open errors named)
    except OSError as err:
        raise InputError(f"{p}: cannot open recording: {err}") from err
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise InputError(f"{p}: empty file, not an MCAP recording")
        if f.read(len(MAGIC)) != MAGIC:
            raise InputError(f"{p}: not an MCAP file (bad magic)")
        if not salvage and _looks_finished(f, size):
            start = size - len(MAGIC) - _FOOTER_RECORD_BYTES
            [footer] = _read_record(f, _Record(Opcode.FOOTER, start,
                                               start + _FOOTER_RECORD_BYTES, 0))
            summary = None
            # mcap trusts its chunk index: one flipped offset there is a seek past the
            # end (an OSError traceback) where the scan would read every message
            if footer.summary_start and not _summary_intact(f, start, footer):
                log.warning("%s: corrupt summary section (fails its CRC); reading it as "
                            "unfinished", p)
            else:
                f.seek(0)
                try:
                    summary = make_reader(f).get_summary()
                except _CORRUPT as err:
                    log.warning("%s: summary unreadable (%s); reading it as unfinished", p,
                                err)
            if summary is not None and summary.chunk_indexes:
                return Recording(p, summary=summary, records=None, salvage=None, finished=True)
        records, info = _scan(f, p, size)
    finished = records[-1].opcode == Opcode.FOOTER
    return Recording(p, summary=None, records=records, salvage=info, finished=finished)

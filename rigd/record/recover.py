"""Rewrite a crashed (unfinished) recording into a finished, indexed MCAP file.

Every message of every complete, intact chunk is kept, with its channel, schema, log
and publish time and sequence number (a finished file's channels and schemas come from
its summary section too, so a corrupt chunk costs only its own messages); intact metadata
records are copied, a corrupt one is skipped and said to be. Damaged stretches mid-file
(garbage, zeros, a broken length: the reader resynchronises at the next intact chunk) are
reported with their offsets and sizes. Messages are written
in the reader's total order (log time, then file position). The output is written to a
temporary file beside `dst` and renamed into place, so a failed recovery leaves no half
file behind.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from rigd import __version__
from rigd.errors import InputError
from rigd.record.reader import ReadCounters, SkippedStretch, describe_skipped, open_recording
from rigd.record.writer import COMPRESSIONS


@dataclass(frozen=True, slots=True)
class RecoverReport:
    """What `recover` salvaged."""

    src: Path
    dst: Path
    src_finished: bool  # the input already had its footer (it was closed properly)
    file_bytes: int
    salvaged_bytes: int  # up to the end of the last complete record (skipped stretches in)
    stop_reason: str  # why the scan of the input ended
    chunks: int
    messages: int
    corrupt_offsets: tuple[int, ...]  # of the complete but damaged records skipped
    orphan_messages: int  # skipped: their channel was defined only in a damaged record
    metadata_records: int
    corrupt_metadata: int  # damaged metadata records skipped (not copied)
    expected_messages: int | None  # what the input's intact summary counts, if it has one
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    messages_by_topic: Mapping[str, int] = field(default_factory=dict)
    skipped: tuple[SkippedStretch, ...] = ()  # damaged stretches mid-file, in file order

    @property
    def lost_tail_bytes(self) -> int:
        return self.file_bytes - self.salvaged_bytes

    @property
    def skipped_bytes(self) -> int:
        return sum(s.n_bytes for s in self.skipped)

    @property
    def corrupt_records(self) -> int:
        return len(self.corrupt_offsets)

    def lines(self) -> list[str]:
        """A human summary, one line each."""
        span = ""
        if self.first_log_time_ns is not None and self.last_log_time_ns is not None:
            span = f" over {(self.last_log_time_ns - self.first_log_time_ns) * 1e-9:.3f} s"
        out = [
            f"{self.src}: {'finished' if self.src_finished else 'unfinished'} recording, "
            f"{self.file_bytes} bytes",
            f"salvaged {self.messages} messages{span} from {self.chunks} complete chunks "
            f"({self.salvaged_bytes - self.skipped_bytes} bytes); lost tail "
            f"{self.lost_tail_bytes} bytes ({self.stop_reason})",
        ]
        if self.skipped:
            out.append(f"{describe_skipped(self.skipped)}: the messages there are lost")
        if self.corrupt_offsets:
            offsets = ", ".join(str(o) for o in self.corrupt_offsets[:5])
            more = ", ..." if len(self.corrupt_offsets) > 5 else ""
            out.append(f"skipped {_n(self.corrupt_records, 'corrupt record')} at "
                       f"{'offset' if self.corrupt_records == 1 else 'offsets'} "
                       f"{offsets}{more}: {'its' if self.corrupt_records == 1 else 'their'} "
                       "messages are lost")
        if self.orphan_messages:
            out.append(f"skipped {_n(self.orphan_messages, 'message')} whose channel was "
                       "defined only in a corrupt record"
                       + (" or a skipped stretch" if self.skipped else ""))
        if self.expected_messages is not None and self.expected_messages > self.messages:
            out.append(f"lost {self.expected_messages - self.messages} of the "
                       f"{self.expected_messages} messages the input's summary counts")
        if self.corrupt_metadata:
            out.append(f"skipped {_n(self.corrupt_metadata, 'corrupt metadata record')} "
                       "(not copied)")
        out += [f"  {topic}: {n}" for topic, n in self.messages_by_topic.items()]
        out.append(f"wrote {self.dst}")
        return out


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def default_output(src: str | os.PathLike[str]) -> Path:
    """``IN.mcap`` -> ``IN.recovered.mcap``."""
    p = Path(src)
    stem = p.name[: -len(".mcap")] if p.name.endswith(".mcap") else p.name
    return p.with_name(f"{stem}.recovered.mcap")


def recover(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    compression: str = "none",
    chunk_size: int = 2 * 1024 * 1024,
) -> RecoverReport:
    """Rewrite `src` into a finished file `dst`. `InputError` naming `src` if it is not
    MCAP, is corrupt before its first chunk, or holds no salvageable message."""
    src_p, dst_p = Path(src), Path(dst)
    if src_p.resolve() == dst_p.resolve():
        raise InputError(f"{src_p}: recover would overwrite its own input; choose another -o")
    if compression not in COMPRESSIONS:
        raise InputError(f"{src_p}: compression {compression!r} not one of {sorted(COMPRESSIONS)}")
    recording = open_recording(src_p, salvage=True)
    assert recording.salvage is not None
    counters = ReadCounters()
    metadata = recording.metadata(counters=counters)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dst_p.name}.", suffix=".tmp",
                                    dir=dst_p.parent if str(dst_p.parent) else ".")
    tmp = Path(tmp_name)
    first: int | None = None
    last: int | None = None
    try:
        with os.fdopen(fd, "wb") as out:
            # Only indexes with content: mcap writes a summary offset even to an empty
            # group, which `pymcap-cli doctor` rejects.
            index_types = IndexType.CHUNK | IndexType.MESSAGE
            if metadata:
                index_types |= IndexType.METADATA
            writer = Writer(out, chunk_size=chunk_size, compression=COMPRESSIONS.get(
                compression, CompressionType.NONE), index_types=index_types)
            writer.start(profile="", library=f"rigd/{__version__} recover {LIBRARY_IDENTIFIER}")
            for name, data in metadata.items():
                writer.add_metadata(name, data)
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for msg in recording.iter_raw(counters=counters):
                channel_id = channel_ids.get(msg.channel.id)
                if channel_id is None:
                    schema_id = 0
                    if msg.schema is not None:
                        schema_id = schema_ids.get(msg.schema.id, 0)
                        if schema_id == 0:
                            schema_id = writer.register_schema(
                                msg.schema.name, msg.schema.encoding, msg.schema.data)
                            schema_ids[msg.schema.id] = schema_id
                    channel_id = writer.register_channel(
                        msg.channel.topic, msg.channel.message_encoding, schema_id,
                        dict(msg.channel.metadata))
                    channel_ids[msg.channel.id] = channel_id
                writer.add_message(channel_id, msg.log_time_ns, msg.data, msg.publish_time_ns,
                                   msg.sequence)
                first = msg.log_time_ns if first is None else first
                last = msg.log_time_ns
            if counters.messages == 0:
                raise InputError(
                    f"{src_p}: no salvageable message ({recording.salvage.stop_reason}, "
                    f"{recording.salvage.chunks} complete chunks, "
                    f"{counters.corrupt_records} corrupt records, "
                    f"{len(recording.salvage.skipped)} damaged stretches skipped, "
                    f"{counters.orphan_messages} messages whose channel was defined only "
                    "in a corrupt record or a skipped stretch)"
                )
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it owner-only; a recording is for sharing
        os.replace(tmp, dst_p)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    info = recording.salvage
    return RecoverReport(
        src=src_p, dst=dst_p, src_finished=recording.finished, file_bytes=info.file_bytes,
        salvaged_bytes=info.complete_bytes, stop_reason=info.stop_reason, chunks=info.chunks,
        messages=counters.messages, corrupt_offsets=tuple(counters.corrupt_offsets),
        orphan_messages=counters.orphan_messages, metadata_records=len(metadata),
        corrupt_metadata=counters.corrupt_metadata,
        expected_messages=recording.summary_message_count,
        first_log_time_ns=first, last_log_time_ns=last,
        messages_by_topic=dict(sorted(counters.by_topic.items())), skipped=info.skipped,
    )

"""Damage in the middle of a recording: the salvage scan resynchronises at the next intact
chunk instead of losing everything after it (a torn write, a flipped byte in a length
field, a stretch of zeros the file system left), and says what it skipped."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer
from test_record_crash import (  # sibling module (rootdir-less import)
    _chunk_messages,
    _messages,
    _small_recording,
    _two_topic_recording,
)
from test_record_writer import doctor

from rigd.cli import main as rigd_main
from rigd.record.reader import open_recording
from rigd.record.recover import recover

Msg = tuple[str, int, int]  # topic, log time, sequence
DAMAGED = 3  # the chunk damaged: not the first (it defines the channels), far from the end
_HEAD = 9  # a record's opcode and length


@dataclass(frozen=True)
class Damage:
    """What one kind of damage did to the file, as the scan must find it."""

    breaks_at: int  # where the record framing stops making sense
    resumes_at: int  # the next intact chunk
    lost_chunks: frozenset[int]  # chunk numbers whose messages are gone
    corrupt_chunk: int | None  # a chunk whose framing held but whose CRC cannot


def _chunks(path: Path) -> list[ChunkIndex]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


def _damage(data: bytearray, chunks: list[ChunkIndex], kind: str) -> Damage:
    c, after, two_after = chunks[DAMAGED], chunks[DAMAGED + 1], chunks[DAMAGED + 2]
    start, end = c.chunk_start_offset, c.chunk_start_offset + c.chunk_length
    next_start = after.chunk_start_offset
    if kind == "chunk length impossible":  # a high byte flipped: 2**63 and more
        data[start + 8] ^= 0x80
        return Damage(start, next_start, frozenset({DAMAGED}), None)
    if kind == "chunk length plausible":  # 4 kB more: it now ends inside the next chunk
        old = int.from_bytes(data[start + 1:start + _HEAD], "little")
        data[start + 1:start + _HEAD] = (old + 4096).to_bytes(8, "little")
        return Damage(start, next_start, frozenset({DAMAGED}), None)
    if kind == "message index length":  # the record after the chunk: nothing is lost
        assert data[end] == 0x07
        data[end + 1:end + _HEAD] = (10_000).to_bytes(8, "little")
        return Damage(end, next_start, frozenset(), None)
    # from the middle of a chunk to the middle of the next: the first's header holds (its
    # CRC fails), the next's is gone, and so are the message indexes between them
    lo, hi = start + c.chunk_length // 2, next_start + after.chunk_length // 2
    if kind == "garbage":
        data[lo:hi] = np.random.default_rng(7).integers(0, 256, hi - lo, np.uint8).tobytes()
    else:
        assert kind == "zeros"
        data[lo:hi] = bytes(hi - lo)
    return Damage(end, two_after.chunk_start_offset, frozenset({DAMAGED, DAMAGED + 1}),
                  DAMAGED)


def _crash(data: bytearray, chunks: list[ChunkIndex]) -> tuple[bytearray, int]:
    """As after kill -9 with the file system's zeros in the last chunk written: the file
    ends halfway through the second-to-last chunk, zeros from its start. The zeros' offset."""
    torn = chunks[-2]
    cut = torn.chunk_start_offset + torn.chunk_length // 2
    data = data[:cut]
    data[torn.chunk_start_offset:] = bytes(cut - torn.chunk_start_offset)
    return data, torn.chunk_start_offset


KINDS = ["chunk length impossible", "chunk length plausible", "message index length",
         "garbage", "zeros"]


@pytest.mark.parametrize("finished", [True, False], ids=["finished", "unfinished"])
@pytest.mark.parametrize(("kind", "compression"),
                         [(k, "none") for k in KINDS] + [("garbage", "lz4")])
def test_damage_mid_file_costs_only_the_damaged_chunks(
        tmp_path: Path, kind: str, compression: str, finished: bool,
        capsys: pytest.CaptureFixture[str]) -> None:
    path = _small_recording(tmp_path, 16, compression)
    chunks = _chunks(path)
    assert len(chunks) >= DAMAGED + 5
    data = bytearray(path.read_bytes())
    damage = _damage(data, chunks, kind)
    lost = set(damage.lost_chunks)
    zeros_at = None
    if not finished:
        data, zeros_at = _crash(data, chunks)
        lost |= {len(chunks) - 2, len(chunks) - 1}
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    lost_msgs = {m for i in lost for m in _chunk_messages(path, chunks[i])}
    everything = _messages(path)
    kept = [m for m in everything if m not in lost_msgs]
    images = [seq for topic, _, seq in kept if topic == "/camera/image"]
    assert images[0] == 100 and (len(images) < 16) == bool(lost)

    recording = open_recording(bad, salvage=finished)  # an unfinished file is scanned anyway
    assert recording.finished == finished and not recording.indexed
    got = sorted((m.topic, m.log_time_ns, m.sequence) for m in recording.iter_raw())
    assert got == kept  # every message of every intact chunk, before and after the damage
    assert [seq for topic, _, seq in got if topic == "/camera/image"] == images
    read = recording.last_read
    assert read.orphan_messages == 0
    corrupt = [] if damage.corrupt_chunk is None else \
        [chunks[damage.corrupt_chunk].chunk_start_offset]
    assert read.corrupt_offsets == corrupt
    info = recording.salvage
    assert info is not None
    [stretch] = info.skipped
    assert (stretch.start, stretch.end) == (damage.breaks_at, damage.resumes_at)
    assert f"offset {damage.breaks_at}" in stretch.reason
    skipped = f"skipped {damage.resumes_at - damage.breaks_at} bytes at offset " \
        f"{damage.breaks_at}"
    note = recording.unfinished_note()
    assert note is not None and skipped in note and str(bad) in note
    if finished:
        assert (info.stop_reason, info.tail_bytes) == ("end of file", 0)
        assert "damaged recording" in note
    else:  # the zeroed tail still ends the scan, and is reported lost, as before
        assert zeros_at is not None
        assert info.stop_reason == f"garbage at offset {zeros_at} (opcode 0x00)"
        assert (info.complete_bytes, info.tail_bytes) == (zeros_at, len(data) - zeros_at)
        assert f"the last {len(data) - zeros_at} bytes not read" in note

    out = tmp_path / "fixed.mcap"
    assert rigd_main(["recover", str(bad), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert skipped in printed and f"salvaged {len(kept)} messages" in printed
    assert _messages(out) == kept
    result = doctor(out)
    assert result.returncode == 0, result.stdout + result.stderr
    if finished:  # the summary counts what was lost
        assert f"lost {len(lost_msgs)} of the {len(everything)} messages" in printed \
            or not lost_msgs


def test_a_chunk_that_fails_its_crc_is_no_place_to_resynchronise(tmp_path: Path) -> None:
    """Zeros over a chunk's header and a flipped byte in the next chunk's images: the scan
    passes the second (its framing holds, its CRC does not) and resumes at the third."""
    path = _small_recording(tmp_path, 16)
    chunks = _chunks(path)
    data = bytearray(path.read_bytes())
    c, after, resume = chunks[DAMAGED], chunks[DAMAGED + 1], chunks[DAMAGED + 2]
    data[c.chunk_start_offset:c.chunk_start_offset + 64] = bytes(64)
    data[after.chunk_start_offset + after.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "fixed.mcap")
    lost = set(_chunk_messages(path, c)) | set(_chunk_messages(path, after))
    assert _messages(report.dst) == [m for m in _messages(path) if m not in lost]
    assert report.corrupt_records == 0  # the second chunk is inside the stretch, not parsed
    [stretch] = report.skipped
    assert (stretch.start, stretch.end) == (c.chunk_start_offset, resume.chunk_start_offset)


@pytest.mark.parametrize("finished", [True, False], ids=["finished", "unfinished"])
def test_channels_defined_only_in_the_skipped_stretch(tmp_path: Path, finished: bool) -> None:
    """The first chunk's length broken: it defined the camera's schemas and channels. A
    finished file's summary section defines them too; an unfinished file has none, and
    those messages are counted as lost, with why, not guessed at."""
    path = _two_topic_recording(tmp_path)
    chunks = _chunks(path)
    first, last = chunks[0], chunks[-1]
    data = bytearray(path.read_bytes())
    if not finished:
        data = data[:last.chunk_start_offset + last.chunk_length]
    data[first.chunk_start_offset + 8] ^= 0x80
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "fixed.mcap")
    [stretch] = report.skipped
    assert (stretch.start, stretch.end) == (first.chunk_start_offset,
                                            chunks[1].chunk_start_offset)
    after_first = [m for m in _messages(path) if m not in set(_chunk_messages(path, first))]
    if finished:
        assert _messages(report.dst) == after_first and report.orphan_messages == 0
        return
    lasers = [m for m in after_first if m[0] == "/laser"]
    assert lasers and _messages(report.dst) == lasers
    orphans = len(after_first) - len(lasers)
    assert orphans > 0 and report.orphan_messages == orphans
    assert f"skipped {orphans} messages whose channel was defined only in a corrupt record " \
        "or a skipped stretch" in report.lines()


def test_a_record_whose_length_jumps_over_chunks_is_dropped_not_the_chunks(
        tmp_path: Path) -> None:
    """The metadata record's length 2 MB too long: the walk would land in the images of a
    later chunk and resynchronise only after it. A record that an intact chunk turns out
    to be inside was no record: it is skipped, the chunks it seemed to hold are read."""
    path = _small_recording(tmp_path, 16)
    chunks = _chunks(path)
    with open(path, "rb") as f:
        [meta] = make_reader(f).get_summary().metadata_indexes  # type: ignore[union-attr]
    data = bytearray(path.read_bytes())
    old = int.from_bytes(data[meta.offset + 1:meta.offset + _HEAD], "little")
    data[meta.offset + 1:meta.offset + _HEAD] = (old + 2_000_000).to_bytes(8, "little")
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "fixed.mcap")
    assert _messages(report.dst) == _messages(path) and report.corrupt_records == 0
    assert report.metadata_records == 0  # the recorded configuration went with it
    [stretch] = report.skipped
    assert (stretch.start, stretch.end) == (meta.offset, chunks[0].chunk_start_offset)


def test_a_record_whose_length_lands_on_record_like_bytes_is_dropped_not_the_chunks(
        tmp_path: Path) -> None:
    """As above, but the metadata's length lands in a later chunk's image bytes that parse
    as a record (opcode 0x0C, 100 bytes) before they break: the scan had searched on from
    that last record only, losing the three intact chunks jumped over (2.15 MB) and
    counting them as salvaged (found in review)."""
    path = _small_recording(tmp_path, 16)
    chunks = _chunks(path)
    with open(path, "rb") as f:
        [meta] = make_reader(f).get_summary().metadata_indexes  # type: ignore[union-attr]
    data = bytearray(path.read_bytes())
    land = chunks[3].chunk_start_offset + chunks[3].chunk_length // 2
    data[meta.offset + 1:meta.offset + _HEAD] = (land - meta.offset - _HEAD).to_bytes(8,
                                                                                     "little")
    data[land] = 0x0C
    data[land + 1:land + _HEAD] = (100).to_bytes(8, "little")
    data[land + _HEAD + 100] = 0  # then garbage
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "fixed.mcap")
    # chunk 3's overwritten bytes fail its CRC: its messages are lost, no other chunk's
    lost = set(_chunk_messages(path, chunks[3]))
    assert _messages(report.dst) == [m for m in _messages(path) if m not in lost]
    first, *rest = report.skipped
    assert (first.start, first.end) == (meta.offset, chunks[0].chunk_start_offset)
    assert all(s.start >= chunks[3].chunk_start_offset for s in rest)


def test_chunks_without_a_crc_are_found_by_their_framing(tmp_path: Path) -> None:
    """Another writer's file without CRCs (uncompressed_crc 0), unfinished: the chunk to
    read on from is known by its fields and by its records tiling it exactly."""
    buf = io.BytesIO()
    writer = Writer(buf, compression=CompressionType.NONE, enable_crcs=False, chunk_size=400)
    writer.start()
    channel = writer.register_channel("/laser", "json", 0)
    for i in range(60):
        writer.add_message(channel, 1000 + i, b'{"distance_m": %d.5}' % i, 1000 + i, i)
    writer.finish()
    path = tmp_path / "no-crc.mcap"
    path.write_bytes(buf.getvalue())
    chunks = _chunks(path)
    assert len(chunks) >= 6 and all(c.uncompressed_size for c in chunks)
    c = chunks[2]
    crc_at = chunks[3].chunk_start_offset + _HEAD + 24  # past the times and the size
    assert buf.getvalue()[crc_at:crc_at + 4] == bytes(4)
    data = bytearray(buf.getvalue()[:chunks[-1].chunk_start_offset + chunks[-1].chunk_length])
    data[c.chunk_start_offset:c.chunk_start_offset + 40] = bytes(40)
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    recording = open_recording(bad)
    got = sorted((m.topic, m.log_time_ns, m.sequence) for m in recording.iter_raw())
    lost = set(_chunk_messages(path, c))
    assert lost and got == [m for m in _messages(path) if m not in lost]
    assert recording.salvage is not None
    [stretch] = recording.salvage.skipped
    assert (stretch.start, stretch.end) == (c.chunk_start_offset, chunks[3].chunk_start_offset)

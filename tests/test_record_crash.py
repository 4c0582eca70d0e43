"""Crash safety: a recorder killed with SIGKILL, reading the unfinished file, `rigd recover`,
and files that are not MCAP at all."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, ChunkIndex, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer
from test_record_writer import doctor, frames  # sibling module (rootdir-less import)

from rigd.cli import main as rigd_main
from rigd.errors import InputError
from rigd.record.reader import ReadCounters, open_recording
from rigd.record.recover import default_output, recover
from rigd.record.writer import Recorder
from rigd.runtime.replay import ReplayCamera

REPO = Path(__file__).resolve().parents[1]

_CHILD = """
import sys, time
import numpy as np
from drivers.camera.base import Frame
from rigd.record.writer import Recorder
# chunk_size far above what 2.5 s of data fills: every chunk end is the timed one
rec = Recorder(sys.argv[1], chunk_size=256 * 1024 * 1024, fsync_interval_s=1.0).start()
rng = np.random.default_rng(0)
images = [rng.integers(0, 256, (480, 640), dtype=np.uint8) for _ in range(4)]
print("READY", flush=True)
i = 0
next_t = time.monotonic()
while True:
    t = time.monotonic_ns()
    rec.log_image(Frame(i, t, t, images[i % 4]))
    rec.log("/slip/reference", {"t_ns": t, "slip": 0.01, "omega_rad_s": 40.0, "r_e_m": 0.3,
                                "speed_m_s": 12.0, "valid": True}, t)
    rec.log("/can", {"arbitration_id": 0x123, "is_extended": False, "dlc": 2, "data": b"\\x01\\x02",
                     "direction": "tx", "channel": "vcan0"}, t)
    i += 1
    next_t += 0.01
    time.sleep(max(0.0, next_t - time.monotonic()))
"""


@pytest.fixture(scope="module")
def crashed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A recording whose writer was SIGKILLed after ~2.8 s at 100 Hz; and the kill time."""
    directory = tmp_path_factory.mktemp("crash")
    with subprocess.Popen([sys.executable, "-c", _CHILD, str(directory)], cwd=REPO,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as child:
        try:
            assert child.stdout is not None
            ready = child.stdout.readline().strip()
            assert ready == "READY", child.communicate(timeout=30)[1]
            # ~0.8 s after the writer's second timed chunk end (it runs every 1.0 s from
            # start-up, just before READY): close to the worst case of the 1 s crash window
            time.sleep(2.8)
            kill_ns = time.monotonic_ns()  # CLOCK_MONOTONIC is system-wide: the child's base
            child.send_signal(signal.SIGKILL)
            _, err = child.communicate(timeout=30)
        finally:
            if child.poll() is None:
                child.kill()
                child.communicate()
    assert child.returncode == -signal.SIGKILL, err
    [path] = list(directory.glob("rigd-*.mcap"))
    return path, kill_ns


def test_killed_recording_is_readable_up_to_about_a_second_before_the_kill(
        crashed: tuple[Path, int]) -> None:
    path, kill_ns = crashed
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017  (mcap's own errors)
        make_reader(f).get_summary()  # no footer: mcap's indexed reader cannot open it
    recording = open_recording(path)
    assert not recording.finished and not recording.indexed
    assert recording.salvage is not None and recording.salvage.chunks >= 1
    got = list(recording.iter())
    assert recording.last_read.corrupt_records == 0
    last_ns = max(t for _, t, _, _ in got)
    lost_s = (kill_ns - last_ns) * 1e-9
    print(f"salvaged {len(got)} messages, {recording.salvage.complete_bytes} of "
          f"{recording.salvage.file_bytes} bytes; last message {lost_s:.3f} s before the kill")
    assert 0 < lost_s < 1.2
    images = [o for t, _, _, o in got if t == "/camera/image"]
    assert len(images) >= 100  # 100 Hz for more than a second
    assert [im.seq for im in images] == list(range(len(images)))  # nothing lost in between
    assert all(im.image.shape == (480, 640) for im in images)
    times = [t for _, t, _, _ in got]
    assert times == sorted(times)


def test_rigd_recover_makes_a_finished_file(crashed: tuple[Path, int], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = crashed
    salvaged = sum(1 for _ in open_recording(path).iter_raw())
    out = tmp_path / "fixed.mcap"
    assert rigd_main(["recover", str(path), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"salvaged {salvaged} messages" in printed and str(out) in printed
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == salvaged
        assert {c.topic for c in summary.channels.values()} >= {"/camera/image", "/can"}
        assert [m.name for m in reader.iter_metadata()] == ["rigd"]
    result = doctor(out)
    assert result.returncode == 0, result.stdout + result.stderr
    fixed = open_recording(out)
    assert fixed.finished and fixed.indexed
    assert [(t, lt) for t, lt, _, _ in fixed.iter()] == \
        [(t, lt) for t, lt, _, _ in open_recording(path).iter()]
    # an existing output is not overwritten without --force
    assert rigd_main(["recover", str(path), "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    # an output that cannot be written: a usage error too (exit 2, as every bad input)
    assert rigd_main(["recover", str(path), "-o", "/proc/rigd-nowhere/o.mcap"]) == 2
    assert "/proc/rigd-nowhere/o.mcap" in capsys.readouterr().err


def test_default_output_name() -> None:
    assert default_output("/x/rigd-1.mcap") == Path("/x/rigd-1.recovered.mcap")
    assert default_output("raw.bin") == Path("raw.bin.recovered.mcap")


@pytest.mark.parametrize("content", [b"", b"hello, not a recording\n" * 10, b"\x89MCAP0\r\n",
                                     b"\x89MCAP0\r\n" + b"\x00" * 64])
def test_non_mcap_or_empty_file_is_an_input_error_naming_it(
        tmp_path: Path, content: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(InputError, match=r"bad.mcap"):
        open_recording(path)
    assert rigd_main(["recover", str(path)]) == 2
    assert "bad.mcap" in capsys.readouterr().err
    assert not default_output(path).exists()


def test_missing_file_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nothing.mcap"):
        open_recording(tmp_path / "nothing.mcap")


@pytest.mark.parametrize("command", [["replay"], ["replay", "--fast"], ["recover"],
                                     ["analyze", "-o", "out.csv"]])
def test_a_directory_or_fifo_given_as_the_recording_is_named_as_one(
        tmp_path: Path, command: list[str], capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every command reading a recording: a directory was `[Errno 21] Is a directory`;
    a FIFO would have blocked the command until a writer came."""
    folder = tmp_path / "run.mcap"
    folder.mkdir()
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    monkeypatch.chdir(tmp_path)  # analyze's out.csv
    for path, said in ((folder, "is a directory"), (fifo, "not a regular file")):
        assert rigd_main([*command, str(path)]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and said in err and "Errno" not in err


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to another user")
def test_a_recording_behind_a_directory_we_may_not_enter_is_an_input_error(
        tmp_path: Path) -> None:
    """The path checks had turned EACCES into a PermissionError traceback (found in
    review): a child process, as nobody, opens a file in a root-only directory."""
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o700)
    (locked / "x.mcap").write_bytes(b"")
    os.chmod(tmp_path, 0o755)
    code = (  # imported first: the interpreter itself may live where nobody cannot read
        "import os, sys\n"
        "from rigd.errors import InputError\n"
        "from rigd.record.reader import open_recording\n"
        "os.setgid(65534); os.setuid(65534)\n"
        "try:\n    open_recording(sys.argv[1])\n"
        "except InputError as err:\n    print('INPUT', err)\n")
    out = subprocess.run([sys.executable, "-c", code, str(locked / "x.mcap")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("INPUT") and "x.mcap" in out.stdout
    assert "Permission denied" in out.stdout


def _small_recording(tmp_path: Path, n: int = 12, compression: str = "none") -> Path:
    # about two frames per chunk
    with Recorder(tmp_path, chunk_size=600_000, compression=compression) as rec:
        for frame in frames(n):
            rec.log_image(frame)
    return rec.paths[0]


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_truncated_at_any_point_keeps_complete_chunks(tmp_path: Path, compression: str) -> None:
    path = _small_recording(tmp_path, compression=compression)
    data = path.read_bytes()
    full = [o.seq for t, _, _, o in open_recording(path).iter(["/camera/image"])]
    assert full == list(range(100, 112))
    previous = -1
    for cut in range(200, len(data), len(data) // 23):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        recording = open_recording(cut_path)
        assert recording.salvage is not None and recording.salvage.file_bytes == cut
        seqs = [o.seq for t, _, _, o in recording.iter(["/camera/image"])]
        assert seqs == full[: len(seqs)]  # a prefix, never a wrong frame
        assert len(seqs) >= previous
        previous = len(seqs)
    assert previous >= 10


def test_corrupt_chunk_is_skipped_and_counted(tmp_path: Path) -> None:
    path = _small_recording(tmp_path)
    data = bytearray(path.read_bytes())
    # flip bytes in the middle of an image of the third chunk: its CRC no longer matches
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[2]  # type: ignore[union-attr]
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "bad-chunk.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"bad-chunk.mcap.*rigd recover"):
        list(open_recording(bad).iter())  # the indexed reader checks no CRC: decode fails
    report = recover(bad, tmp_path / "fixed.mcap")
    assert report.corrupt_records == 1 and report.src_finished
    seqs = [o.seq for t, _, _, o in open_recording(report.dst).iter(["/camera/image"])]
    assert 0 < len(seqs) < 12 and seqs == sorted(seqs)


def test_messages_out_of_order_come_back_in_total_order(tmp_path: Path) -> None:
    # log times jump back and forth across chunk boundaries; both reader paths must give
    # log time order, ties in the order written
    times = [50, 10, 30, 30, 20, 90, 10, 60, 60, 40, 15, 80, 70, 30, 5, 100] * 5
    with Recorder(tmp_path, chunk_size=200) as rec:
        for i, t in enumerate(times):
            rec.log("/laser", {"distance_m": float(i), "valid": True}, t)
    expected = [float(i) for i, _ in sorted(enumerate(times), key=lambda p: (p[1], p[0]))]
    indexed = open_recording(rec.paths[0])
    scanned = open_recording(rec.paths[0], salvage=True)
    assert indexed.indexed and not scanned.indexed
    for recording in (indexed, scanned):
        got = [o["distance_m"] for _, _, _, o in recording.iter(["/laser"])]
        assert got == expected


def test_unfinished_file_without_messages_cannot_be_recovered(tmp_path: Path) -> None:
    buf = io.BytesIO()
    writer = Writer(buf, compression=CompressionType.NONE)
    writer.start()
    writer.add_metadata("rigd", {"rigd_version": "0"})
    path = tmp_path / "early.mcap"
    path.write_bytes(buf.getvalue())
    recording = open_recording(path)
    assert list(recording.iter()) == [] and recording.metadata() == {"rigd": {"rigd_version": "0"}}
    with pytest.raises(InputError, match=r"early.mcap: no salvageable message"):
        recover(path, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_same_input_and_output_is_refused(tmp_path: Path) -> None:
    path = _small_recording(tmp_path, 2)
    with pytest.raises(InputError, match=r"overwrite its own input"):
        recover(path, path)
    assert os.path.getsize(path) > 0
    assert np.array_equal(next(open_recording(path).iter(["/camera/image"]))[3].image,
                          frames(1)[0].image)


def _messages(path: Path) -> list[tuple[str, int, int]]:
    """(topic, log time, sequence) of every message, read by mcap's own indexed reader."""
    with open(path, "rb") as f:
        return sorted((c.topic, m.log_time, m.sequence)
                      for _, c, m in make_reader(f).iter_messages())


def _chunk_messages(path: Path, index: ChunkIndex) -> list[tuple[str, int, int]]:
    """(topic, log time, sequence) of the messages of one chunk of a finished file."""
    with open(path, "rb") as f:
        channels = make_reader(f).get_summary().channels  # type: ignore[union-attr]
        f.seek(index.chunk_start_offset + 9)  # past opcode and length
        chunk = Chunk.read(ReadDataStream(f))
    return sorted((channels[r.channel_id].topic, r.log_time, r.sequence)
                  for r in breakup_chunk(chunk) if isinstance(r, Message))


def _flip(path: Path, offset: int, name: str) -> Path:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    out = path.with_name(name)
    out.write_bytes(bytes(data))
    return out


def _two_topic_recording(tmp_path: Path) -> Path:
    """Images from the start, /laser only from the sixth frame: the first chunk defines
    the image channel, a later one the laser's (each is written once, where first used)."""
    with Recorder(tmp_path, chunk_size=600_000) as rec:
        for i, frame in enumerate(frames(12)):
            rec.log_image(frame)
            if i >= 5:
                rec.log("/laser", {"distance_m": 0.25 + i, "valid": True}, frame.t_host_ns)
    return rec.paths[0]


def test_corrupt_first_chunk_loses_only_its_messages_channels_from_the_summary(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Recorded failure: a byte flipped in the chunk holding the schema and channel
    records of a finished file: recover salvaged 1 message and called the other 2835
    corrupt. The summary section (intact, CRC checked) defines them all as well."""
    path = _two_topic_recording(tmp_path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 4
    first = summary.chunk_indexes[0]
    lost = _chunk_messages(path, first)
    assert ("/camera/image", frames(1)[0].t_host_ns, 100) in lost
    bad = _flip(path, first.chunk_start_offset + first.chunk_length // 2, "bad-first.mcap")
    out = tmp_path / "fixed.mcap"
    assert rigd_main(["recover", str(bad), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    everything = _messages(path)
    kept = sorted(set(everything) - set(lost))
    assert _messages(out) == kept
    assert f"salvaged {len(kept)} messages" in printed
    assert f"skipped 1 corrupt record at offset {first.chunk_start_offset}: its messages " \
        "are lost" in printed
    assert f"lost {len(lost)} of the {len(everything)} messages" in printed
    assert doctor(out).returncode == 0
    report = recover(bad, tmp_path / "fixed2.mcap")
    assert (report.messages, report.corrupt_records, report.orphan_messages) == \
        (len(kept), 1, 0)
    assert report.expected_messages == len(everything)


def test_corrupt_first_chunk_of_an_unfinished_file_is_reported_per_channel(
        tmp_path: Path) -> None:
    """No summary: a channel is defined only where the writer first used it, so the
    camera's channels die with the first chunk; the laser's, in an intact chunk, does not.
    The camera's messages of the intact chunks are counted as such, not as corrupt
    records."""
    path = _two_topic_recording(tmp_path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    first, last = summary.chunk_indexes[0], summary.chunk_indexes[-1]
    data = bytearray(path.read_bytes()[: last.chunk_start_offset + last.chunk_length])
    data[first.chunk_start_offset + first.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "bad-unfinished.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "fixed.mcap")
    assert not report.src_finished and report.expected_messages is None
    lasers = [m for m in _messages(path) if m[0] == "/laser"]
    assert _messages(report.dst) == lasers
    # the camera's (image, frame info) after the first chunk: their channels were in it
    orphans = set(_messages(path)) - set(_chunk_messages(path, first)) - set(lasers)
    assert {topic for topic, _, _ in orphans} == {"/camera/image", "/camera/frame_info"}
    assert report.corrupt_records == 1 and report.orphan_messages == len(orphans)
    assert f"skipped {len(orphans)} messages whose channel was defined only in a corrupt " \
        "record" in report.lines()


def test_corrupt_metadata_record_is_skipped_not_fatal(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    """Recorded failure: a byte flipped in the `rigd` metadata record (an invalid UTF-8
    byte in the recorded configuration) made recover and replay refuse the whole file,
    while report and analyze read every message. The record is skipped and said to be."""
    path = _small_recording(tmp_path, 4)
    with open(path, "rb") as f:
        [meta] = make_reader(f).get_summary().metadata_indexes  # type: ignore[union-attr]
    bad = _flip(path, meta.offset + meta.length // 2, "bad-meta.mcap")
    for recording in (open_recording(bad), open_recording(bad, salvage=True)):
        caplog.clear()
        counters = ReadCounters()
        assert recording.metadata(counters=counters) == {}
        assert counters.corrupt_metadata == 1
        assert f"bad-meta.mcap: skipped corrupt metadata record at offset {meta.offset}" \
            in caplog.text
    # replay: the recorded configuration is gone; the default or --config one is used
    assert ReplayCamera(bad).recorded_config() is None
    out = tmp_path / "fixed.mcap"
    assert rigd_main(["recover", str(bad), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "skipped 1 corrupt metadata record" in printed
    assert _messages(out) == _messages(path)
    with open(out, "rb") as f:
        assert list(make_reader(f).iter_metadata()) == []
    assert doctor(out).returncode == 0


def test_corrupt_footer_or_metadata_index_costs_nothing(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Fuzzed: a flipped high byte of the footer's summary start, or of a metadata index's
    offset in a summary without a CRC, sent a seek far past the end of the file (OSError,
    ValueError tracebacks). Neither holds a message: the summary is not used, the metadata
    record is skipped."""
    path = _small_recording(tmp_path, 4)
    summary_start_field = path.stat().st_size - 8 - 20 + 7  # its most significant byte
    bad_footer = _flip(path, summary_start_field, "bad-footer.mcap")
    report = recover(bad_footer, tmp_path / "fixed.mcap")
    assert report.messages == len(_messages(path)) and report.expected_messages is None
    assert "bad-footer.mcap: corrupt summary section (fails its CRC) or footer" in caplog.text
    # a summary without a CRC (not rigd's writer) is trusted as far as it parses
    buf = io.BytesIO()
    writer = Writer(buf, compression=CompressionType.NONE, enable_crcs=False)
    writer.start()
    writer.add_metadata("rigd", {"rigd_version": "0"})
    writer.add_message(writer.register_channel("/x", "json", 0), 1, b"{}", 1)
    writer.finish()
    no_crc = tmp_path / "no-crc.mcap"
    no_crc.write_bytes(buf.getvalue())
    with open(no_crc, "rb") as f:
        [meta] = make_reader(f).get_summary().metadata_indexes  # type: ignore[union-attr]
    bad_index = _flip(no_crc, buf.getvalue().rindex(meta.offset.to_bytes(8, "little")) + 7,
                      "bad-index.mcap")
    recording = open_recording(bad_index)
    assert recording.indexed  # the index parses: only what it points at is wrong
    counters = ReadCounters()
    assert recording.metadata(counters=counters) == {} and counters.corrupt_metadata == 1
    assert "not inside the file" in caplog.text
    assert len(list(recording.iter())) == 1


def test_corrupt_chunk_index_is_read_as_unfinished(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Fuzzed: a flipped high byte of a chunk index's offset made every reader of the
    finished file (report, analyze, replay) die in mcap's seek, an OSError traceback. The
    summary fails its CRC: the file is read record by record, every message kept."""
    path = _small_recording(tmp_path, 4)
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[-1]  # type: ignore[union-attr]
    bad = _flip(path, data.rindex(chunk.chunk_start_offset.to_bytes(8, "little")) + 7,
                "bad-chunk-index.mcap")
    recording = open_recording(bad)
    assert recording.finished and not recording.indexed
    assert "bad-chunk-index.mcap: corrupt summary section" in caplog.text
    assert [o.seq for _, _, _, o in recording.iter(["/camera/image"])] == [100, 101, 102, 103]
    assert recording.last_read.corrupt_records == 0

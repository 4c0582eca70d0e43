"""`rigd bench` runs the simulated rig and reports the figures (it asserts no speed)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from rigd import cli


def test_bench_reports_fps_drops_latency_stages_and_memory(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["bench", "--duration", "3", "--no-record"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"ran \d+\.\d s: \d+ frames \(\d+\.\d fps\)", out)
    # live, the first pair bootstraps beside the stream (its frames sent unmeasured)
    assert re.search(r"\d+ sent unmeasured while the tyre's motion was bootstrapped", out), out
    assert re.search(r"drops \d+ \(queue \d+, camera seq gaps \d+\)", out)
    assert re.search(r"frame-to-CAN latency ms: p50 [\d.]+ p99 [\d.]+ max [\d.]+", out)
    assert re.search(r"stage ms p50/p99 \(last \d+ frames\): queue", out) and "update" in out
    assert re.search(r"RSS MiB: start [\d.]+, end [\d.]+", out)
    cam = re.search(r"^camera: (\d+) frames read", out, re.MULTILINE)
    assert cam is not None and int(cam[1]) > 0, out
    assert "targets: sustained" in out
    # the start-up shown apart: its late frames are among the run's, and counted
    start = re.search(r"start-up \(first 2 s, the SIFT bootstrap\): (\d+) of its (\d+) frames "
                      r"over 20 ms \(max [\d.]+ ms\), of (\d+) over 20 ms in the whole run; "
                      r"after it: p50 [\d.]+ p99 [\d.]+ max [\d.]+ ms \((\d+) frames\)", out)
    assert start is not None, out
    late_start, n_start, late_all, n_after = (int(g) for g in start.groups())
    assert late_start <= late_all and late_start <= n_start
    # every frame that reached CAN (a frame dropped from the queue is received, never sent)
    sent = re.search(r"frame-to-CAN latency ms: .* \(all (\d+) frames\)", out)
    assert sent is not None and n_start + n_after == int(sent[1]), out
    # the simulated GPS and laser lose no readings (every reading reaches the sink)
    sensors = re.findall(r"^(gps|laser): (\d+) readings .*$", out, re.MULTILINE)
    assert {name for name, _ in sensors} == {"gps", "laser"}, out
    assert all(int(n) > 0 for _, n in sensors)
    assert not re.search(r"^(gps|laser): .*dropped", out, re.MULTILINE), out
    # the whole rig's CPU: this process's threads and its two child processes
    assert re.search(r"CPU per thread, % of one core, over \d+ s from the first frame.*"
                     r"rigd-acquire \d+", out)
    assert re.search(r"start-up CPU before the first frame: MainThread [\d.]+ s", out)
    line = re.search(r"CPU per process, % of one core: (.*)", out)
    assert line is not None, out
    assert re.search(r"daemon process \d+", line[1]) and re.search(r"measure process \d+", line[1])
    assert re.search(r"render process \d+", line[1]) and "whole rig" in line[1]
    # where the measurement ran, and what the hypervisor took (its steal, from /proc/stat)
    if len(os.sched_getaffinity(0)) >= 2:
        assert re.search(r"measurement process on CPU \d+ alone, the rest of the rig on "
                         r"[\d,-]+", out), out
    else:
        assert "every process on every CPU (not isolated)" in out
    steal = re.search(r"^host: ([\d.]+) % of this machine's CPU time stolen", out, re.MULTILINE)
    assert steal is not None and 0.0 <= float(steal[1]) <= 100.0, out


def test_the_hypervisors_share_is_counted_from_proc_stat() -> None:
    from rigd.commands._proc import cpu_ticks
    from rigd.commands.bench import _steal_report

    ticks = cpu_ticks()
    assert ticks is not None and 0 <= ticks[0] <= ticks[1]
    assert _steal_report((10, 1000), (30, 2000)).startswith("host: 2.0 % of")
    assert _steal_report((10, 1000), (10, 1000)).startswith("host: 0.0 % of")


def test_bench_records_where_it_is_told_and_cleans_up(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert cli.main(["bench", "--duration", "1", "--record-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rec = re.search(r"^recording: (\S+\.mcap)", out, re.MULTILINE)
    assert rec is not None and Path(rec[1]).parent.parent == tmp_path, out
    assert list(tmp_path.iterdir()) == []  # the run's recording is gone afterwards
    assert cli.main(["bench", "--duration", "1", "--record-dir",
                     str(tmp_path / "missing")]) == 2
    assert "missing: not a directory" in capsys.readouterr().err


def test_bench_rejects_a_bad_worker_count(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["bench", "--duration", "1", "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err


def test_bench_measure_reports_throughput_steps_and_cpu(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["bench-measure", "--frames", "12", "--repeat", "1", "--trackers", "lk",
                     "--process-fps", "0"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"12 frames 640x480", out)
    line = re.search(r"^lk +pipelined +[\d.]+ frames/s \| serial +[\d.]+ frames/s .*$", out,
                     re.MULTILINE)
    assert line is not None, out
    for step in ("track", "homography", "cluster", "contact", "velocity", "slip"):
        assert re.search(rf"{step} [\d.]+", line[0]), step
    assert re.search(r"CPU [\d.]+ ms/frame \(all threads\)", line[0])
    assert re.search(r"first pair \d+ ms", line[0])
    valid = re.search(r"valid (\d+) %", line[0])
    assert valid is not None and int(valid[1]) >= 50  # the braking ramp measures from the start


def test_run_summary_says_where_the_camera_lost_frames() -> None:
    from rigd.runtime.daemon import RunSummary, format_summary
    from rigd.runtime.health import Percentiles

    def summary(camera: dict[str, int]) -> str:
        return format_summary(RunSummary(
            duration_s=1.0, frames=98, samples=98, valid=98, queue_drops=0, seq_gaps=2,
            stalls=0, disconnects=0, bad_frames=0, stale=0, can_sent=98, can_failed=0,
            status_sent=10,
            latency_ms=Percentiles.of([5.0]), stage_ms={}, recordings=(), camera=camera))

    out = summary({"frames": 98, "seq_gaps": 2, "timeouts": 0, "overruns": 2})
    assert "camera: 98 frames read (seq_gaps 2, overruns 2)" in out.splitlines()
    assert "camera: 98 frames read" in summary({"frames": 98, "timeouts": 0}).splitlines()


def test_bench_shows_the_measured_samples_latency_apart_when_frames_were_shed() -> None:
    """A shed frame goes out at once; `rigd bench` shows the measured ones' latency too."""
    from types import SimpleNamespace

    from rigd.commands.bench import _LatencyLog
    from rigd.measure.types import Reason

    def out(i: int, reason: Reason, latency_ms: float) -> SimpleNamespace:
        return SimpleNamespace(times=SimpleNamespace(latency_ms=latency_ms),
                               frame=SimpleNamespace(t_host_ns=i * 10_000_000),
                               sample=SimpleNamespace(reason=reason))

    log = _LatencyLog()
    for i in range(10):
        log.publish(out(i, Reason.OK, 40.0 + i))
    assert log.measured_report() is None  # nothing shed: the run's figures say it all
    for i in range(10, 20):
        log.publish(out(i, Reason.OVERLOAD, 31.0))
    text = log.measured_report()
    assert text is not None and "(10 of 20 frames" in text and "p50 44.5" in text
    assert "max 49.0" in text

"""`rigd bench` runs the simulated rig and reports the figures (it asserts no speed)."""

from __future__ import annotations

import re

import pytest

from rigd import cli


def test_bench_reports_fps_drops_latency_stages_and_memory(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["bench", "--duration", "2", "--no-record"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"ran \d+\.\d s: \d+ frames \(\d+\.\d fps\)", out)
    assert re.search(r"drops \d+ \(queue \d+, camera seq gaps \d+\)", out)
    assert re.search(r"frame-to-CAN latency ms: p50 [\d.]+ p99 [\d.]+ max [\d.]+", out)
    assert "stage ms p50/p99: queue" in out and "update" in out
    assert re.search(r"RSS MiB: start [\d.]+, end [\d.]+", out)
    assert "targets: sustained" in out


def test_bench_rejects_a_bad_worker_count(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["bench", "--duration", "1", "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err

"""Priorities per process: the measurement above the daemon, the render twin below; no
thread of the daemon's process reniced (a niced GIL holder stalls the others)."""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

import pytest

from drivers.priority import change_own_priority


def _in_thread(by: int) -> tuple[bool, int, int]:
    seen: list[tuple[bool, int, int]] = []

    def worker() -> None:
        tid = threading.get_native_id()
        before = os.getpriority(os.PRIO_PROCESS, tid)
        ok = change_own_priority(by)
        seen.append((ok, before, os.getpriority(os.PRIO_PROCESS, tid)))

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    return seen[0]


def test_changing_one_threads_priority_leaves_the_others(
        caplog: pytest.LogCaptureFixture) -> None:
    main_before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    ok, before, after = _in_thread(3)
    assert ok and after == min(19, before + 3)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_before
    assert change_own_priority(0) is True  # nothing asked, nothing done
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_before
    with caplog.at_level(logging.WARNING, logger="drivers.priority"):
        ok, before, after = _in_thread(-1)
    if ok:  # root, CAP_SYS_NICE or RLIMIT_NICE: raised
        assert after == max(-20, before - 1)
    else:  # refused: unchanged, and the log says what would allow it
        assert after == before and "CAP_SYS_NICE" in caplog.text


def _nice(thread: threading.Thread) -> int:
    assert thread.native_id is not None
    return os.getpriority(os.PRIO_PROCESS, thread.native_id)


def test_the_recorder_and_the_sensor_twins_run_at_the_daemons_priority(
        tmp_path: Path) -> None:
    from drivers.sim_sensors.runner import SimSensorRunner
    from rigd.record.writer import Recorder

    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    with Recorder(tmp_path) as rec:
        thread = rec._thread
        assert thread is not None
        time.sleep(0.1)  # past its start-up, where it once lowered its priority
        assert _nice(thread) == mine

    class Tick:
        rate_hz = 50.0

        def emit(self, t_s: float) -> None:
            pass

    runner = SimSensorRunner([Tick()])
    runner.start()
    try:
        twin_thread = runner._thread
        assert twin_thread is not None
        time.sleep(0.1)
        assert _nice(twin_thread) == mine
    finally:
        runner.stop()

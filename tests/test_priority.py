"""Per-thread priority: the background threads lower their own, not the daemon's."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from drivers.priority import lower_thread_priority


def test_lowering_one_threads_priority_leaves_the_others() -> None:
    main_before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen: dict[str, int] = {}

    def worker() -> None:
        tid = threading.get_native_id()
        before = os.getpriority(os.PRIO_PROCESS, tid)
        seen["ok"] = lower_thread_priority(3)
        seen["before"], seen["after"] = before, os.getpriority(os.PRIO_PROCESS, tid)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["ok"] and seen["after"] == min(19, seen["before"] + 3)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_before
    assert lower_thread_priority(0) is False  # nothing asked, nothing done


def _nice(thread: threading.Thread) -> int:
    assert thread.native_id is not None
    return os.getpriority(os.PRIO_PROCESS, thread.native_id)


def test_the_recorder_and_the_sensor_twins_run_below_the_daemon(tmp_path: Path) -> None:
    from drivers.sim_sensors.runner import _TWIN_NICE, SimSensorRunner
    from rigd.record.writer import _WRITER_NICE, Recorder

    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    with Recorder(tmp_path) as rec:
        thread = rec._thread
        assert thread is not None
        deadline = time.monotonic() + 5.0
        while _nice(thread) == mine and time.monotonic() < deadline:
            time.sleep(0.01)  # the thread lowers its own priority when it starts
        assert _nice(thread) == min(19, mine + _WRITER_NICE)

    class Tick:
        rate_hz = 50.0

        def emit(self, t_s: float) -> None:
            pass

    runner = SimSensorRunner([Tick()])
    runner.start()
    try:
        twin_thread = runner._thread
        assert twin_thread is not None
        deadline = time.monotonic() + 5.0
        while _nice(twin_thread) == mine and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _nice(twin_thread) == min(19, mine + _TWIN_NICE)
    finally:
        runner.stop()

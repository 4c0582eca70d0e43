"""The measurement process alone on a CPU, the rest of the rig on the others
([pipeline] isolate_measure; drivers/cpu_affinity.py), the start-up objects out of the
garbage collector's walks (drivers/gc_freeze.py), and everything back as it was when the
daemon closes."""

from __future__ import annotations

import dataclasses
import gc
import os
import threading
import uuid
from pathlib import Path
from typing import Any

import pytest

from drivers.camera.sim import SimCamera
from drivers.cpu_affinity import allowed_cpus, cpu_list, pin_process, restore
from rigd.config import load_config, parse_config
from rigd.errors import ConfigError
from rigd.runtime.daemon import Daemon, plan_cpu_split
from rigd.runtime.measure_process import MeasureProcess
from rigd.runtime.pipeline import Output

MINE = allowed_cpus()
needs_two = pytest.mark.skipif(len(MINE) < 2, reason="needs two or more CPUs to split")


def test_cpu_lists_are_written_as_taskset_does() -> None:
    assert cpu_list({0, 1, 2, 3, 6}) == "0-3,6"
    assert cpu_list([5]) == "5" and cpu_list([3, 1]) == "1,3" and cpu_list([]) == "none"


@needs_two
def test_pinning_the_process_moves_threads_already_running() -> None:
    seen: dict[str, Any] = {}
    go, done = threading.Event(), threading.Event()

    def worker() -> None:
        go.wait(5)
        seen["cpus"] = os.sched_getaffinity(0)
        done.set()

    t = threading.Thread(target=worker)
    t.start()  # before the pinning: its affinity is changed from outside
    one = min(MINE)
    saved = pin_process({one})
    try:
        assert saved is not None and saved[threading.get_native_id()] == MINE
        go.set()
        assert done.wait(5)
        assert seen["cpus"] == {one} and os.sched_getaffinity(0) == {one}
    finally:
        restore(saved or {})
        t.join(5)
    assert os.sched_getaffinity(0) == MINE


@needs_two
def test_a_pinning_refused_half_way_leaves_every_thread_as_it_was(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The kernel refusing the third thread (found in review: the first two had stayed
    moved, and nothing put them back)."""
    stop = threading.Event()
    threads = [threading.Thread(target=stop.wait) for _ in range(3)]
    for t in threads:
        t.start()
    real = os.sched_setaffinity
    calls = {"n": 0}

    def refuse_the_third(tid: int, cpus: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            raise PermissionError(1, "refused")
        real(tid, cpus)

    try:
        monkeypatch.setattr(os, "sched_setaffinity", refuse_the_third)
        assert pin_process({min(MINE)}) is None
        monkeypatch.setattr(os, "sched_setaffinity", real)
        tids = [int(n) for n in os.listdir("/proc/self/task")]
        assert all(os.sched_getaffinity(tid) == MINE for tid in tids)
    finally:
        stop.set()
        for t in threads:
            t.join(5)


def test_the_split_follows_the_configuration() -> None:
    cfg = load_config(None)
    split = plan_cpu_split(cfg)
    if len(MINE) < 2:
        assert split is None
        return
    assert split is not None
    assert split.measure == {max(MINE)} and split.rest == MINE - {max(MINE)}
    assert f"CPU {max(MINE)} alone" in split.describe()
    pick = min(MINE)
    chosen = plan_cpu_split(parse_config(f"[pipeline]\nmeasure_cpu = {pick}\n", "t.toml"))
    assert chosen is not None and chosen.measure == {pick} and pick not in chosen.rest
    assert plan_cpu_split(parse_config("[pipeline]\nisolate_measure = false\n", "t.toml")) \
        is None
    assert plan_cpu_split(parse_config("[pipeline]\nmeasure_process = false\n", "t.toml")) \
        is None


def test_a_cpu_this_process_may_not_use_is_a_config_error() -> None:
    absent = max(MINE) + 1
    cfg = parse_config(f"[pipeline]\nmeasure_cpu = {absent}\n", "rig.toml")
    with pytest.raises(ConfigError) as err:
        plan_cpu_split(cfg)
    text = str(err.value)
    assert "rig.toml" in text and "pipeline.measure_cpu" in text and str(absent) in text


@needs_two
def test_the_measurement_child_runs_on_the_cpu_it_is_given() -> None:
    one = max(MINE)
    with MeasureProcess(cpus=frozenset({one})) as mp:
        assert mp.pid is not None and mp.child_cpus == (one,)
        # every thread of it: also OpenBLAS's, started by numpy's import before its main
        # (found in review: that one had kept every CPU)
        tids = os.listdir(f"/proc/{mp.pid}/task")
        assert len(tids) > 1
        assert {int(t): os.sched_getaffinity(int(t)) for t in tids} == {
            int(t): {one} for t in tids}
    assert os.sched_getaffinity(0) == MINE  # the parent's own untouched


class _Spy:
    """Looks, from the ordered stage, where the daemon's threads and its measurement
    child may run."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.ordered_cpus: set[int] | None = None
        self.child_cpus: set[int] | None = None
        self.frozen = 0  # objects out of the garbage collector's walks, during the run

    def publish(self, out: Output) -> None:
        self.daemon.request_stop()  # one look is enough
        if self.ordered_cpus is None:
            self.frozen = gc.get_freeze_count()
            self.ordered_cpus = os.sched_getaffinity(0)
            pipeline = self.daemon.pipeline
            assert pipeline is not None
            pid = getattr(pipeline.estimator, "pid", None)
            self.child_cpus = None if pid is None else os.sched_getaffinity(pid)


@needs_two
def test_the_daemon_isolates_its_measurement_and_restores_all_at_close(
        tmp_path: Path) -> None:
    cfg = parse_config(
        f'[can]\ninterface = "virtual"\nchannel = "aff-{uuid.uuid4().hex}"\n'
        "[recording]\nenabled = false\n", "aff.toml")
    cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, backend="sim"))
    cam = SimCamera("slow-drive", fps=25.0, realtime=False)
    daemon = Daemon(cfg, camera=cam, lossless=True)
    spy = _Spy(daemon)
    daemon._extra.append(spy)
    summary = daemon.run(duration_s=60.0)
    measure = max(MINE)
    assert spy.child_cpus == {measure}
    assert spy.ordered_cpus == MINE - {measure}
    assert f"CPU {measure} alone" in summary.cpus
    assert os.sched_getaffinity(0) == MINE  # the test process goes on as it was
    # its start-up objects were frozen while it ran (drivers/gc_freeze.py), thawed after
    assert spy.frozen > 1000 and gc.get_freeze_count() == 0


"""CPU affinity: which CPUs the rig's processes may run on (Linux; elsewhere a no-op).

Why: the frame's deadline is spent in the measurement process. Sharing cores with the
daemon's threads and the simulated camera's renderer, its updates wait behind them at
random (measured, `rigd bench` 60 s on the 2-core VM: update p99 20.5 ms against 6.5 ms
offline). Alone on a CPU of its own, the rest of the rig on the others, its p99 was
9.7 ms and frame-to-CAN p99 15 ms against 26 ms. A priority (drivers/priority.py) cannot
do this without privilege, and raised it starved the camera's reader instead.

Linux keeps an affinity per thread, inherited by the threads and processes a thread
starts afterwards: `pin_process` sets it on every thread the process has (its
/proc/self/task entries), so threads already running move too.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable

log = logging.getLogger(__name__)


def supported() -> bool:
    return hasattr(os, "sched_setaffinity") and hasattr(os, "sched_getaffinity")


def allowed_cpus() -> frozenset[int]:
    """The CPUs the calling thread may run on (empty where the platform cannot say)."""
    if not supported():
        return frozenset()
    return frozenset(os.sched_getaffinity(0))


def cpu_list(cpus: Iterable[int]) -> str:
    """`0-3,6` for {0, 1, 2, 3, 6}: the notation of taskset and /proc/*/status."""
    out: list[str] = []
    ordered = sorted(set(cpus))
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and ordered[j + 1] == ordered[j] + 1:
            j += 1
        out.append(str(ordered[i]) if i == j else f"{ordered[i]}-{ordered[j]}")
        i = j + 1
    return ",".join(out) or "none"


def _threads() -> list[int]:
    try:
        return [int(name) for name in os.listdir("/proc/self/task")]
    except OSError:
        return [0]  # no procfs: the calling thread only


def pin_process(cpus: Iterable[int]) -> bool:
    """Every thread of this process (and what they start later) on `cpus`. False (and a
    log line) where the platform has no affinities or refuses (a CPU outside this
    process's cpuset). Threads that end meanwhile are skipped."""
    wanted = set(cpus)
    if not supported() or not wanted:
        return False
    done = False
    for tid in _threads():
        try:
            os.sched_setaffinity(tid, wanted)
            done = True
        except ProcessLookupError:
            continue  # the thread ended after the listing
        except OSError as err:
            log.warning("cannot run thread %d on CPUs %s: %s", tid, cpu_list(wanted),
                        err.strerror or err)
            return False
    return done


def pin_calling_thread(cpus: Iterable[int]) -> bool:
    """The calling thread (and the threads and processes it starts later) on `cpus`;
    False where unsupported or refused. For a process about to start its threads."""
    wanted = set(cpus)
    if not supported() or not wanted:
        return False
    try:
        os.sched_setaffinity(0, wanted)
    except OSError:
        return False
    return True

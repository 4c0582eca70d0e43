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


#: each thread's CPUs before a change (thread id -> CPUs), to put them back
Saved = dict[int, frozenset[int]]


def pin_process(cpus: Iterable[int], *, quiet: bool = False) -> Saved | None:
    """Every thread of this process (and what they start later) on `cpus`: what each
    had before (for `restore`), or None where the platform has no affinities or refuses
    (a CPU outside this process's cpuset; logged unless `quiet`), every thread then left
    as it was. Threads that end meanwhile are skipped."""
    wanted = set(cpus)
    if not supported() or not wanted:
        return None
    saved: Saved = {}
    for tid in _threads():
        try:
            before = frozenset(os.sched_getaffinity(tid))
            os.sched_setaffinity(tid, wanted)
        except ProcessLookupError:
            continue  # the thread ended after the listing
        except OSError as err:
            if not quiet:
                log.warning("cannot run thread %d on CPUs %s: %s", tid, cpu_list(wanted),
                            err.strerror or err)
            restore(saved)  # none half moved
            return None
        saved[tid] = before
    return saved


def restore(saved: Saved) -> None:
    """The threads of `saved` back on their CPUs (those that ended are skipped)."""
    for tid, cpus in saved.items():
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:  # ended (ProcessLookupError), or its cpuset changed meanwhile
            continue

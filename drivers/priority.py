"""Scheduling priority of the calling thread (Linux: every thread has its own nice value,
and threads and processes it starts afterwards inherit it).

Priorities are set per *process* of the rig, never per thread within one Python process:
a thread of lower priority that holds the GIL when the scheduler preempts it stalls every
other thread of its process until it runs again (priority inversion; measured: niced
recorder and twin threads with a raised measurement process cost dropped frames). So:

* the measurement process (the frame's deadline is spent there) may run above the
  daemon (`[pipeline] measure_nice`, negative); raising a priority needs root,
  CAP_SYS_NICE or an RLIMIT_NICE allowance (systemd's `LimitNICE=`);
* the simulated camera's render process runs below it (on the rig the camera costs the
  computer nothing; its frames are requested ahead, so it has slack to wait).
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)


def change_own_priority(by: int, *, warn: bool = True) -> bool:
    """Add `by` to the calling thread's nice value (negative: more CPU priority), clamped
    to -20..19. False (and a log line naming the refusal) where the platform has no
    priorities or refuses (raising without the privilege); True if done or nothing asked.
    Call it before starting threads or processes that should inherit it. `warn=False`:
    a refusal is logged at debug only (the caller reports it with more context)."""
    if by == 0:
        return True
    if not hasattr(os, "setpriority"):
        log.info("no per-thread priorities on this platform: nice %+d not applied", by)
        return False
    tid = threading.get_native_id()
    try:
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, max(-20, min(19, now + by)))
    except OSError as err:
        log.log(logging.WARNING if warn else logging.DEBUG,
                "cannot change the priority of thread %s by %+d (%s): it runs at nice "
                "%d; raising needs root, CAP_SYS_NICE or LimitNICE= in the service",
                tid, by, err.strerror or err, os.getpriority(os.PRIO_PROCESS, tid))
        return False
    return True

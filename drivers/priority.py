"""Scheduling priority of the calling thread (Linux: every thread has its own nice value).

The daemon's threads are not equally urgent: the camera, the measurement and the CAN
output carry each frame's deadline; the MCAP writer and the simulated sensors' twins work
through bounded queues that absorb a few milliseconds of waiting. On two cores the
urgent ones should get the CPU first, so the others lower their own priority.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)


def lower_thread_priority(by: int) -> bool:
    """Raise the calling thread's nice value by `by` (lower its priority); False (and a
    debug log) where the platform has no per-thread priority or refuses."""
    if by <= 0 or not hasattr(os, "setpriority"):
        return False
    tid = threading.get_native_id()
    try:
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, now + by))
    except OSError as err:
        log.debug("cannot lower the priority of thread %s: %s", tid, err)
        return False
    return True

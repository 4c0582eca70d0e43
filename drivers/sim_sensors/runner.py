"""Runs twins in real time: each `emit(t_s)` at its own rate on one paced thread."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

log = logging.getLogger(__name__)


class Twin(Protocol):
    rate_hz: float

    def emit(self, t_s: float) -> object: ...


class SimSensorRunner:
    """Calls each twin's `emit(clock())` every 1/rate_hz s of monotonic time.

    `clock` gives the truth time in s (default: seconds since `start`); pass the
    simulated camera's clock so sensors and frames share a timeline. A twin that falls
    behind skips the missed epochs (counted in `skipped`) rather than bursting.
    """

    def __init__(self, twins: Sequence[Twin], clock: Callable[[], float] | None = None) -> None:
        self.twins = list(twins)
        self._clock = clock
        self._t0 = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.emitted = [0] * len(self.twins)
        self.skipped = [0] * len(self.twins)
        self.errors = 0

    def now_s(self) -> float:
        return self._clock() if self._clock is not None else time.monotonic() - self._t0

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="sim-sensors", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        # At the daemon's priority: a niced thread preempted while it holds the GIL
        # stalls the daemon's threads (drivers/priority.py).
        start = time.monotonic()
        periods = [1.0 / t.rate_hz for t in self.twins]
        due = [start] * len(self.twins)
        while not self._stop.is_set():
            now = time.monotonic()
            t_s: float | None = None
            for i, twin in enumerate(self.twins):
                if now < due[i]:
                    continue
                if t_s is None:  # one truth time for the twins due together (LastTruth)
                    t_s = self.now_s()
                try:
                    twin.emit(t_s)
                    self.emitted[i] += 1
                except Exception:  # a twin's bug must not stop the others; counted
                    self.errors += 1
                    log.exception("simulated sensor failed")
                due[i] += periods[i]
                if due[i] < now:  # fell behind by more than a period: skip, count
                    missed = int((now - due[i]) / periods[i]) + 1
                    self.skipped[i] += missed
                    due[i] += missed * periods[i]
            self._stop.wait(max(0.0, min(due) - time.monotonic()))

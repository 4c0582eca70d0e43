"""An error that repeats every frame is logged once, then once per interval with its count."""

from __future__ import annotations

import logging
import time


class RateLimitedLog:
    """Log the first error of a kind, then one line per `interval_s` with the count (a
    calibration for another image size, say, fails every frame: 100 lines a second would
    bury everything else)."""

    def __init__(self, logger: logging.Logger, what: str, interval_s: float = 5.0) -> None:
        self.logger = logger
        self.what = what
        self.interval_s = interval_s
        self.count = 0
        self._last = -1e9

    def __call__(self, err: BaseException) -> None:
        self.count += 1
        now = time.monotonic()
        if now - self._last >= self.interval_s:
            self._last = now
            self.logger.error("%s (%d so far): %s", self.what, self.count, err, exc_info=err)

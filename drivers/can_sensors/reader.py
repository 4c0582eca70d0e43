"""A reader thread on a python-can bus delivering sensor readings (bounded queue)."""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Self

import can

from drivers.can_sensors.decode import CanSensorDecoder, SensorReading

log = logging.getLogger(__name__)


class CanSensorReader:
    """Receives frames from `bus`, decodes them, queues readings and/or calls `sink`.

    The queue holds `max_queue` readings; when full the oldest is dropped and counted.
    `on_frame` sees every received frame (e.g. to write a CAN log). Bus errors are
    counted and the loop continues after `error_backoff_s`; nothing here raises.
    The bus belongs to the caller (not shut down by `stop`).
    """

    def __init__(
        self,
        bus: can.BusABC,
        decoder: CanSensorDecoder,
        *,
        sink: Callable[[SensorReading], None] | None = None,
        on_frame: Callable[[can.Message], None] | None = None,
        max_queue: int = 1024,
        recv_timeout_s: float = 0.05,
        error_backoff_s: float = 0.1,
    ) -> None:
        self.bus = bus
        self.decoder = decoder
        self._sink = sink
        self._on_frame = on_frame
        self._queue: collections.deque[SensorReading] = collections.deque(maxlen=max_queue)
        self._cond = threading.Condition()
        self._timeout_s = recv_timeout_s
        self._backoff_s = error_backoff_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._counts = {"frames": 0, "readings": 0, "dropped": 0, "bus_errors": 0,
                        "callback_errors": 0}
        self.last_error = ""

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="can-sensors", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def get(self, timeout_s: float = 1.0) -> SensorReading | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._queue.popleft()

    def drain(self) -> list[SensorReading]:
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            return out

    def counters(self) -> dict[str, int]:
        with self._cond:
            out = dict(self._counts)
            out.update(self.decoder.counters())
        return out

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=self._timeout_s)
            except (can.CanError, OSError, ValueError) as err:
                with self._cond:
                    self._counts["bus_errors"] += 1
                self.last_error = str(err)
                log.warning("CAN receive failed: %s", err)
                self._stop.wait(self._backoff_s)
                continue
            if msg is None:
                continue
            t_ns = time.monotonic_ns()
            self._callback(self._on_frame, msg)
            with self._cond:
                self._counts["frames"] += 1
                reading = self.decoder.feed(msg, t_ns)
                if reading is None:
                    continue
                if len(self._queue) == self._queue.maxlen:
                    self._counts["dropped"] += 1
                self._queue.append(reading)
                self._counts["readings"] += 1
                self._cond.notify()
            self._callback(self._sink, reading)

    def _callback(self, fn: Callable[[Any], None] | None, arg: object) -> None:
        if fn is None:
            return
        try:
            fn(arg)
        except Exception:  # a consumer's bug must not stop the reader; counted
            with self._cond:
                self._counts["callback_errors"] += 1
            log.exception("CAN sensor callback failed")

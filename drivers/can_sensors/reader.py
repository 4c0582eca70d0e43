"""A reader thread on a python-can bus delivering sensor readings (bounded queue)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import can

from drivers.can_sensors.decode import CanSensorDecoder, SensorReading
from drivers.reader_thread import ReaderThread

log = logging.getLogger(__name__)


class CanSensorReader(ReaderThread[SensorReading]):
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
        super().__init__(name="can-sensors", sink=sink, max_queue=max_queue,
                         counters=("frames", "bus_errors", "frame_callback_errors"))
        self.bus = bus
        self.decoder = decoder
        self._on_frame = on_frame
        self._timeout_s = recv_timeout_s
        self._backoff_s = error_backoff_s

    def _source_counters(self) -> dict[str, int]:
        return self.decoder.counters()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=self._timeout_s)
            except (can.CanError, OSError, ValueError) as err:
                self._count("bus_errors")
                self.last_error = str(err)
                log.warning("CAN receive failed: %s", err)
                self._stop.wait(self._backoff_s)
                continue
            if msg is None:
                continue
            t_ns = time.monotonic_ns()
            if self._on_frame is not None:
                try:
                    self._on_frame(msg)
                except Exception:  # a consumer's bug must not stop the reader; counted
                    self._count("frame_callback_errors")
                    log.exception("CAN frame callback failed")
            self._count("frames")
            reading = self.decoder.feed(msg, t_ns)
            if reading is not None:
                self._deliver(reading)

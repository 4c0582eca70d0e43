"""A reader thread for byte-stream sensors on a serial port (GPS, laser).

The port is opened with `serial.serial_for_url(url)`, so a device path (/dev/ttyUSB0),
a pty, or a pyserial URL (`loop://`, `socket://`, `spy://`) all work. Bytes go to a
`StreamParser`; its readings go to a bounded queue (when full the oldest reading is
dropped and counted) and/or a callback. A port that fails is closed, counted and
reopened every `reopen_interval_s`; the thread never dies on bad input or a lost port.

Readings are stamped with the host's monotonic time at which their chunk of bytes was
read (`time.monotonic_ns()`), so their timing resolution is one read (<= `read_timeout_s`
while idle, less when data flows).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Generic, Protocol, Self, TypeVar

import serial

log = logging.getLogger(__name__)

R = TypeVar("R")
R_co = TypeVar("R_co", covariant=True)

_MAX_READ = 4096  # bytes per read call: bounds the work per loop iteration


class SensorPortError(Exception):
    """A serial sensor port cannot be opened or used; names the port."""

    def __init__(self, url: str, problem: str) -> None:
        super().__init__(f"{url}: {problem}")
        self.url = url
        self.problem = problem


class StreamParser(Protocol[R_co]):
    """Incremental parser of a byte stream: bytes in, complete readings out."""

    def feed(self, data: bytes, t_ns: int) -> Sequence[R_co]: ...

    def counters(self) -> dict[str, int]: ...


def open_port(url: str, baudrate: int, timeout_s: float) -> serial.SerialBase:
    """`serial.serial_for_url(url)`, with `SensorPortError` naming the port on failure."""
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout_s)
    except (serial.SerialException, OSError, ValueError) as err:
        raise SensorPortError(url, f"cannot open: {err}") from err


class SerialSensorReader(Generic[R]):
    """Reads a serial sensor on its own thread. Either pass `url` (the reader opens and
    reopens the port) or an already open `port` (used as is, e.g. a `loop://` a test
    also writes into; it is not reopened if it fails)."""

    def __init__(
        self,
        parser: StreamParser[R],
        url: str = "",
        *,
        port: serial.SerialBase | None = None,
        baudrate: int = 115_200,
        sink: Callable[[R], None] | None = None,
        max_queue: int = 256,
        read_timeout_s: float = 0.02,
        reopen_interval_s: float = 1.0,
        name: str = "serial-sensor",
    ) -> None:
        if port is None and not url:
            raise ValueError("SerialSensorReader needs a url or an open port")
        self.parser = parser
        self.url = url or str(getattr(port, "port", "") or "<port>")
        self._port = port
        self._own_port = port is None
        self._baudrate = baudrate
        self._sink = sink
        self._queue: collections.deque[R] = collections.deque(maxlen=max_queue)
        self._cond = threading.Condition()
        self._read_timeout_s = read_timeout_s
        self._reopen_interval_s = reopen_interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._name = name
        self._counts = {"bytes": 0, "readings": 0, "dropped": 0, "port_errors": 0,
                        "reopens": 0, "sink_errors": 0}
        self.last_error = ""

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        if self._own_port:
            self._port = open_port(self.url, self._baudrate, self._read_timeout_s)
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._own_port and self._port is not None:
            self._port.close()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- consuming ---------------------------------------------------------------------
    def get(self, timeout_s: float = 1.0) -> R | None:
        """The oldest queued reading, or None after `timeout_s` without one."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._queue.popleft()

    def drain(self) -> list[R]:
        """All queued readings, oldest first."""
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            return out

    def counters(self) -> dict[str, int]:
        with self._cond:
            out = dict(self._counts)
        out.update(self.parser.counters())
        return out

    # -- the thread --------------------------------------------------------------------
    def _count(self, key: str, n: int = 1) -> None:
        with self._cond:
            self._counts[key] += n

    def _run(self) -> None:
        while not self._stop.is_set():
            port = self._port
            if port is None or not port.is_open:
                if not self._own_port or not self._reopen():
                    self._stop.wait(self._reopen_interval_s)
                continue
            try:
                waiting = port.in_waiting
                data = port.read(min(max(waiting, 1), _MAX_READ))
            except (serial.SerialException, OSError, TypeError, AttributeError) as err:
                # TypeError/AttributeError: pyserial's posix port on a vanished device
                self._port_failed(err)
                continue
            if not data:
                continue
            t_ns = time.monotonic_ns()
            self._count("bytes", len(data))
            for reading in self.parser.feed(data, t_ns):
                self._deliver(reading)

    def _deliver(self, reading: R) -> None:
        with self._cond:
            if len(self._queue) == self._queue.maxlen:
                self._counts["dropped"] += 1  # deque(maxlen) drops the oldest
            self._queue.append(reading)
            self._counts["readings"] += 1
            self._cond.notify()
        if self._sink is not None:
            try:
                self._sink(reading)
            except Exception:  # a consumer's bug must not kill the reader; counted
                self._count("sink_errors")
                log.exception("%s: reading callback failed", self.url)

    def _port_failed(self, err: Exception) -> None:
        self._count("port_errors")
        self.last_error = str(err)
        log.warning("%s: serial port failed: %s", self.url, err)
        if self._own_port and self._port is not None:
            try:
                self._port.close()
            except Exception:
                log.debug("%s: close after failure failed", self.url, exc_info=True)
            self._port = None
        else:
            self._stop.wait(self._reopen_interval_s)

    def _reopen(self) -> bool:
        try:
            self._port = open_port(self.url, self._baudrate, self._read_timeout_s)
        except SensorPortError as err:
            self.last_error = str(err)
            return False
        self._count("reopens")
        return True

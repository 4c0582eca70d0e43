"""Opening the CAN bus, sending without ever raising, and logging every frame.

    open_bus(interface, channel, bitrate)  -> can.BusABC, or CanBusError naming both
    CanSender(bus, log=..., opener=...)    -> send(msg) -> bool; counts failures, reopens
    CanLog(path)                           -> python-can logger (.asc, .blf, ...) on its
                                              own thread behind a bounded queue

A failed send (`can.CanError`: bus-off, full TX queue, interface down) is counted and the
frame is dropped, not retried: the next frame (10 ms later) carries fresher data, and a
late slip value is worse than a missing one, which the receiver's counter check sees.
After `reopen_after` consecutive failures the sender closes and reopens the bus (if it
has an `opener`), at most once per `reopen_interval_s`.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from rigd.errors import RigdError

log = logging.getLogger(__name__)


class CanBusError(RigdError):
    """The CAN bus cannot be opened; the message names interface and channel."""

    def __init__(self, interface: str, channel: str, problem: str) -> None:
        super().__init__(f"CAN {interface}:{channel}: {problem}")
        self.interface = interface
        self.channel = channel
        self.problem = problem


def open_bus(
    interface: str, channel: str, bitrate: int | None = None, **kwargs: Any
) -> can.BusABC:
    """A python-can bus, e.g. ``open_bus("socketcan", "can0")`` or ``("virtual", "x")``.

    `bitrate` is passed to interfaces that set it themselves; on socketcan the bitrate is
    the kernel's (set with `ip link`, see systemd/), so it is not passed there.
    """
    if interface == "udp_multicast":
        # sends real multicast traffic on the network; never what a rig wants
        raise CanBusError(interface, channel, "udp_multicast is not supported")
    args: dict[str, Any] = dict(kwargs)
    if bitrate is not None and interface not in ("socketcan", "virtual"):
        args["bitrate"] = bitrate
    try:
        return can.Bus(interface=interface, channel=channel, **args)
    except can.CanInterfaceNotImplementedError as err:
        raise CanBusError(interface, channel, f"interface unavailable: {err}") from err
    except (can.CanError, OSError, ValueError) as err:
        raise CanBusError(interface, channel, f"cannot open: {err}") from err


class SendState(enum.IntEnum):
    OK = 0
    FAILING = 1  # the last send failed (bus-off, no ACK, interface down, TX queue full)
    CLOSED = 2


class CanLog:
    """Writes every frame sent and received with python-can's loggers (`can.Logger`).

    The format follows the file suffix (.asc, .blf, .log, .csv, ...). Writing happens on
    its own thread; `write` never blocks: when the queue (`max_queue` frames) is full the
    frame is dropped and counted in `dropped`.
    """

    def __init__(self, path: str | Path, max_queue: int = 10_000) -> None:
        self.path = Path(path)
        try:
            self._writer = can.Logger(str(self.path))
        except (OSError, ValueError) as err:
            raise RigdError(f"{self.path}: cannot open the CAN log: {err}") from err
        self._queue: queue.Queue[can.Message | None] = queue.Queue(maxsize=max_queue)
        self._lock = threading.Lock()
        self.written = 0
        self.dropped = 0
        self.errors = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="can-log", daemon=True)
        self._thread.start()

    def write(self, msg: can.Message, *, rx: bool) -> None:
        """Queue `msg` (copied, stamped `is_rx`, wall-clock time if it has none)."""
        if self._closed:
            return
        stamped = can.Message(
            timestamp=msg.timestamp or time.time(),  # log files use epoch seconds
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame,
            dlc=msg.dlc,
            data=msg.data,
            is_fd=msg.is_fd,
            is_rx=rx,
            channel=msg.channel,
        )
        try:
            self._queue.put_nowait(stamped)
        except queue.Full:
            with self._lock:
                self.dropped += 1

    def _run(self) -> None:
        while True:
            msg = self._queue.get()
            if msg is None:
                return
            try:
                self._writer.on_message_received(msg)
                with self._lock:
                    self.written += 1
            except Exception:  # a full disk must not stop the daemon; counted
                with self._lock:
                    self.errors += 1
                log.exception("CAN log %s: write failed", self.path)

    def close(self) -> None:
        """Flush the queued frames and close the file."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)  # blocking put: the writer thread is draining
        self._thread.join(timeout=10.0)
        self._writer.stop()

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"written": self.written, "dropped": self.dropped, "errors": self.errors}

    def __enter__(self) -> CanLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class CanSender:
    """Sends frames on a bus; never raises on send failure, counts and reports instead.

    `opener` (e.g. ``lambda: open_bus(...)``) lets the sender reopen the bus after
    `reopen_after` consecutive failures. Thread-safe: slip and status may be sent from
    different threads.
    """

    def __init__(
        self,
        bus: can.BusABC,
        log: CanLog | None = None,
        *,
        opener: Callable[[], can.BusABC] | None = None,
        send_timeout_s: float = 0.005,
        reopen_after: int = 100,
        reopen_interval_s: float = 1.0,
    ) -> None:
        self.bus = bus
        self._log = log
        self._opener = opener
        self._timeout_s = send_timeout_s
        self._reopen_after = reopen_after
        self._reopen_interval_ns = int(reopen_interval_s * 1e9)
        self._last_reopen_ns = time.monotonic_ns()
        self._lock = threading.Lock()
        self.state = SendState.OK
        self.sent = 0
        self.failed = 0
        self.consecutive_failures = 0
        self.reopens = 0
        self.last_error = ""
        self.last_ok_ns: int | None = None  # monotonic time of the last successful send

    def send(self, msg: can.Message) -> bool:
        """Send `msg`; True if the interface accepted it."""
        with self._lock:
            if self.state is SendState.CLOSED:
                return False
            try:
                self.bus.send(msg, timeout=self._timeout_s)
            except (can.CanError, OSError) as err:
                self.failed += 1
                self.consecutive_failures += 1
                if self.state is not SendState.FAILING:
                    log.warning("CAN send failed (counting further failures): %s", err)
                self.state = SendState.FAILING
                self.last_error = str(err)
                self._maybe_reopen()
                return False
            self.sent += 1
            self.consecutive_failures = 0
            self.last_ok_ns = time.monotonic_ns()
            if self.state is SendState.FAILING:
                log.info("CAN send recovered after %s failures", self.failed)
            self.state = SendState.OK
        if self._log is not None:
            self._log.write(msg, rx=False)
        return True

    def _maybe_reopen(self) -> None:
        if self._opener is None or self.consecutive_failures < self._reopen_after:
            return
        now = time.monotonic_ns()
        if now - self._last_reopen_ns < self._reopen_interval_ns:
            return
        self._last_reopen_ns = now
        try:
            self.bus.shutdown()
        except Exception:  # already broken; we replace it anyway
            log.debug("CAN shutdown before reopen failed", exc_info=True)
        try:
            self.bus = self._opener()
            self.reopens += 1
            self.consecutive_failures = 0
        except RigdError as err:
            self.last_error = str(err)
            log.warning("CAN reopen failed: %s", err)

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {
                "sent": self.sent,
                "failed": self.failed,
                "consecutive_failures": self.consecutive_failures,
                "reopens": self.reopens,
                "state": int(self.state),
            }

    def close(self) -> None:
        """Stop sending and shut the bus down (the log is closed by its owner)."""
        with self._lock:
            self.state = SendState.CLOSED
            self.bus.shutdown()

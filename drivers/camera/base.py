"""The common camera interface: a `Frame`, counters, and the `Camera` template class.

Backends implement `_open`, `_close` and `_read_internal`; the public `read_frame` handles
the deadline, stamps host time, and counts frames, timeouts and sequence gaps, so every
backend reports drops the same way (a gap in sequence numbers is a dropped frame).
"""

from __future__ import annotations

import abc
import enum
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from drivers.camera.errors import (
    CameraDisconnected,
    CameraError,
    CameraNotFound,
    CameraTimeout,
    EndOfStream,
)

_log = logging.getLogger(__name__)


class FrameStatus(enum.IntEnum):
    """Why a frame may not be a complete, trustworthy image."""

    OK = 0
    INCOMPLETE = 1  # fewer bytes than announced (lost packets, short transfer)
    CORRUPT = 2  # protocol check failed (trailer status, size mismatch)


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera image and its timing.

    `seq` is the device's frame counter (trigger count); `t_device_ns` the device's own
    timestamp mapped to nanoseconds (None if the device has none); `t_host_ns` the host's
    monotonic time the frame was received (`time.monotonic_ns()`).
    """

    seq: int
    t_device_ns: int | None
    t_host_ns: int
    image: npt.NDArray[np.uint8]
    status: FrameStatus = FrameStatus.OK

    @property
    def t_ns(self) -> int:
        """The best timestamp of the exposure: device time if known, else host time."""
        return self.t_device_ns if self.t_device_ns is not None else self.t_host_ns


@dataclass(slots=True)
class CameraCounters:
    """Monotonic counters every backend keeps (read them under `Camera.counters()`)."""

    frames: int = 0
    incomplete: int = 0
    seq_gaps: int = 0  # frames missing between consecutive sequence numbers
    timeouts: int = 0
    errors: int = 0
    reconnects: int = 0
    extra: dict[str, int] = field(default_factory=dict)  # backend-specific counters

    def snapshot(self) -> dict[str, int]:
        out = {
            "frames": self.frames,
            "incomplete": self.incomplete,
            "seq_gaps": self.seq_gaps,
            "timeouts": self.timeouts,
            "errors": self.errors,
            "reconnects": self.reconnects,
        }
        out.update(self.extra)
        return out


class CameraState(enum.IntEnum):
    """Camera state as reported on CAN and in diagnostics."""

    CLOSED = 0
    STREAMING = 1
    STALLED = 2  # open, but no frame within the deadline (trigger stopped?)
    DISCONNECTED = 3
    ERROR = 4


#: the highest frame rate a backend takes (a Flea3 at a small ROI runs a few hundred Hz)
MAX_FPS = 10_000.0


def check_fps(fps: object, backend: str) -> float:
    """`fps` as a float, or CameraError naming `backend` unless it is a number in
    (0, MAX_FPS] (1e9 ran nothing but overruns; a string failed a comparison inside)."""
    if not (isinstance(fps, int | float) and not isinstance(fps, bool)
            and 0 < fps <= MAX_FPS):
        raise CameraError(f"{backend} camera: fps must be a number in (0, {MAX_FPS:g}], "
                          f"got {fps!r}")
    return float(fps)


class Camera(abc.ABC):
    """Base class of every backend. Not thread-safe for concurrent readers: one reader."""

    #: short backend name, as used in the configuration (`camera.backend`)
    backend: str = "?"

    def __init__(self) -> None:
        self._counters = CameraCounters()
        self._lock = threading.Lock()
        self._last_seq: int | None = None
        self.state = CameraState.CLOSED

    # -- public API -------------------------------------------------------------------
    def open(self) -> None:
        self._open()
        self.state = CameraState.STREAMING

    def close(self) -> None:
        try:
            self._close()
        finally:
            self.state = CameraState.CLOSED

    def read_frame(self, timeout_s: float = 1.0) -> Frame:
        """The next frame, or `CameraTimeout` after `timeout_s` seconds without one."""
        try:
            frame = self._read_internal(timeout_s)
        except CameraTimeout:
            with self._lock:
                self._counters.timeouts += 1
            self.state = CameraState.STALLED
            raise
        except EndOfStream:
            raise
        except CameraError:
            with self._lock:
                self._counters.errors += 1
            raise
        with self._lock:
            self._counters.frames += 1
            if frame.status is not FrameStatus.OK:
                self._counters.incomplete += 1
            if self._last_seq is not None and frame.seq > self._last_seq + 1:
                self._counters.seq_gaps += frame.seq - self._last_seq - 1
            self._last_seq = frame.seq
        self.state = CameraState.STREAMING
        return frame

    def counters(self) -> dict[str, int]:
        with self._lock:
            return self._counters.snapshot()

    def count(self, name: str, n: int = 1) -> None:
        """Bump a backend-specific counter (e.g. ``size_mismatch``)."""
        with self._lock:
            self._counters.extra[name] = self._counters.extra.get(name, 0) + n

    def note_reconnect(self) -> None:
        with self._lock:
            self._counters.reconnects += 1
            self._last_seq = None  # a re-bootstrapped device may restart its counter

    def poll_reconnect(self, deadline: float, connect: Callable[[], bool], *, poll_s: float,
                       still_gone: str, back: str) -> None:
        """Call `connect` (True once the same device is back and configured) until the
        monotonic `deadline`; then `CameraDisconnected` with `still_gone` and the last error.

        Any failure while the device comes back (not there yet, still booting, permissions
        not yet set, gone again) means "not back yet"; the last one goes into the message,
        except a plain "not found".
        """
        last: CameraError | None = None
        while True:
            try:
                if connect():
                    self.note_reconnect()
                    _log.warning("%s", back)
                    return
            except CameraError as err:
                last = err
            left = deadline - time.monotonic()
            if left <= 0:
                self.state = CameraState.DISCONNECTED
                why = f" ({last})" if last is not None and not isinstance(
                    last, CameraNotFound) else ""
                raise CameraDisconnected(f"{still_gone}{why}")
            time.sleep(min(poll_s, left))

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- backend hooks ----------------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def _read_internal(self, timeout_s: float) -> Frame:
        """Block up to `timeout_s` for one frame; raise `CameraTimeout` if none came."""


def host_now_ns() -> int:
    """The host clock every frame and message is stamped with (monotonic, ns)."""
    return time.monotonic_ns()

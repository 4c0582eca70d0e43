"""Health of the running pipeline: counters, fps, latency percentiles, camera state, and
systemd's notify protocol.

`HealthMonitor` is fed by the pipeline's threads (each call takes one short lock) and read
by the status publisher, the terminal readout and the watchdog. `SdNotifier` is a tiny
client of systemd's notify socket (`$NOTIFY_SOCKET`, a unix datagram socket, `@` meaning
the abstract namespace); it does nothing when the variable is unset, so the daemon runs
the same outside systemd.
"""

from __future__ import annotations

import collections
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from drivers.camera.base import CameraState
from rigd.measure.types import Reason

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class StageTimes:
    """Where one frame's time went, in ms (host monotonic clock)."""

    queue_ms: float  # receive -> a worker picked it up (queue + in-flight wait)
    extract_ms: float  # feature extraction in the pool
    reorder_ms: float  # extraction done -> the ordered stage took it
    update_ms: float  # estimator.update (the ordered stage)
    can_ms: float  # encoding and sending the slip frame
    latency_ms: float  # host receive time -> CAN send returned


@dataclass(frozen=True, slots=True)
class Percentiles:
    p50: float
    p99: float
    max: float
    n: int

    @staticmethod
    def of(values: list[float]) -> Percentiles:
        if not values:
            nan = float("nan")
            return Percentiles(nan, nan, nan, 0)
        # sorted() and numpy's default ("linear") interpolation between order statistics:
        # a tenth of np.percentile's cost on the health loop's 1000-value windows (the
        # list-to-array conversion dominated), which holds the daemon's GIL 10 times a second
        ordered = sorted(values)
        if any(v != v for v in ordered):  # numpy's answer for a window with a NaN
            nan = float("nan")
            return Percentiles(nan, nan, nan, len(ordered))
        last = len(ordered) - 1

        def at(q: float) -> float:
            pos = q * last
            lo = int(pos)
            hi = min(lo + 1, last)
            return float(ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo))

        return Percentiles(at(0.50), at(0.99), float(ordered[-1]), len(ordered))


class LatencyHistogram:
    """Every latency of a run in fixed bins (constant memory however long the run), for
    whole-run percentiles: a rolling window shows the present, a target over 60 s needs
    all of it. Resolution `bin_ms`; values beyond `top_ms` land in the last bin (the exact
    maximum is kept apart). Not thread-safe: the monitor's lock guards it."""

    def __init__(self, bin_ms: float = 0.05, top_ms: float = 2000.0) -> None:
        self.bin_ms = float(bin_ms)
        self._counts = np.zeros(int(np.ceil(top_ms / bin_ms)) + 1, dtype=np.int64)
        self._max = float("nan")
        self.n = 0
        self._used = 0  # bins [0, _used) hold every count: copies and sums stop there

    def add(self, value_ms: float) -> None:
        if value_ms != value_ms:  # NaN: not a latency
            return
        k = min(len(self._counts) - 1, max(0, int(value_ms / self.bin_ms)))
        self._counts[k] += 1
        self._used = max(self._used, k + 1)
        self.n += 1
        self._max = value_ms if self.n == 1 else max(self._max, value_ms)

    def copy(self) -> LatencyHistogram:
        """A snapshot (to compute percentiles from outside the monitor's lock)."""
        twin = LatencyHistogram.__new__(LatencyHistogram)
        twin.bin_ms, twin._counts, twin._max, twin.n, twin._used = (
            self.bin_ms, self._counts[:self._used].copy(), self._max, self.n, self._used)
        return twin

    def percentiles(self) -> Percentiles:
        """p50 and p99 to the bin's upper edge (never optimistic by more than nothing,
        pessimistic by at most one bin), the exact max."""
        if self.n == 0:
            nan = float("nan")
            return Percentiles(nan, nan, nan, 0)
        cum = np.cumsum(self._counts[:self._used])

        def upper_edge(q: float) -> float:
            k = int(np.searchsorted(cum, q * self.n, side="left"))
            return min(self._max, (k + 1) * self.bin_ms)

        return Percentiles(upper_edge(0.50), upper_edge(0.99), self._max, self.n)


@dataclass(frozen=True, slots=True)
class HealthSnapshot:
    camera_state: CameraState
    fps: float  # frames received over the last second
    frames: int  # frames received
    samples: int  # samples published
    valid: int  # of which valid
    queue_drops: int  # shed by the frame queue
    seq_gaps: int  # missing camera sequence numbers (dropped before us)
    stalls: int
    disconnects: int
    bad_frames: int
    stale: int  # valid samples sent as invalid (STALE): they were too late
    #: frames sent unmeasured (BOOTSTRAPPING) while a bootstrapping pair ran aside
    unmeasured: int
    #: frames sent unmeasured (OVERLOAD): they waited too long for the measurement, or
    #: their measurement came too late for CAN (`Pipeline._collect_in_time`)
    overload: int
    can_errors: int
    queue_depth: int
    queue_high_water: int
    latency_ms: Percentiles  # the last `window` frames
    stage_ms: dict[str, Percentiles]
    latency_run_ms: Percentiles  # every frame since the start
    last_slip: float
    last_valid: bool
    last_reason: int
    since_frame_s: float  # time since the last frame arrived (inf before the first)
    since_can_ok_s: float  # time since the last successful CAN send
    #: invalid samples by reason name (LOW_SPEED, BAD_FRAME, ...): why the run was not valid
    invalid_by_reason: dict[str, int] = field(default_factory=dict)

    @property
    def drops(self) -> int:
        """Every frame lost on the way: before the host (seq gaps) and in the queue."""
        return self.queue_drops + self.seq_gaps


_STAGES = ("queue_ms", "extract_ms", "reorder_ms", "update_ms", "can_ms")


class HealthMonitor:
    """Thread-safe counters and rolling windows of the pipeline's figures."""

    def __init__(self, window: int = 1000) -> None:
        self._lock = threading.Lock()
        self._window = window
        self._latency: collections.deque[float] = collections.deque(maxlen=window)
        self._latency_run = LatencyHistogram()
        self._stages: dict[str, collections.deque[float]] = {
            s: collections.deque(maxlen=window) for s in _STAGES
        }
        # arrival times of the last second's frames; bounded (a 100 Hz camera needs ~100)
        self._arrivals: collections.deque[int] = collections.deque(maxlen=4096)
        self.camera_state = CameraState.CLOSED
        self._frames = 0
        self._samples = 0
        self._valid = 0
        self._queue_drops = 0
        self._seq_gaps = 0
        self._stalls = 0
        self._disconnects = 0
        self._bad_frames = 0
        self._stale = 0
        self._unmeasured = 0
        self._overload = 0
        self._can_errors = 0
        self._queue_depth = 0
        self._queue_high_water = 0
        self._last_slip = float("nan")
        self._last_valid = False
        self._last_reason = 1
        self._last_frame_ns: int | None = None
        self._last_can_ok_ns: int | None = None
        self._invalid_by_reason: collections.Counter[int] = collections.Counter()

    # -- fed by the pipeline ----------------------------------------------------------
    def frame_arrived(self, t_host_ns: int, seq_gap: int = 0) -> None:
        with self._lock:
            self._frames += 1
            self._seq_gaps += seq_gap
            self._arrivals.append(t_host_ns)
            self._last_frame_ns = t_host_ns
            self.camera_state = CameraState.STREAMING

    def stalled(self) -> None:
        with self._lock:
            self._stalls += 1
            self.camera_state = CameraState.STALLED

    def disconnected(self) -> None:
        with self._lock:
            self._disconnects += 1
            self.camera_state = CameraState.DISCONNECTED

    def bad_frame(self) -> None:
        with self._lock:
            self._bad_frames += 1

    def stale_sample(self) -> None:
        with self._lock:
            self._stale += 1

    def queue(self, depth: int, high_water: int, dropped: int) -> None:
        with self._lock:
            self._queue_depth = depth
            self._queue_high_water = high_water
            self._queue_drops = dropped

    def can_sent(self, ok: bool, t_ns: int | None = None) -> None:
        with self._lock:
            if ok:
                self._last_can_ok_ns = time.monotonic_ns() if t_ns is None else t_ns
            else:
                self._can_errors += 1

    def sample(self, slip: float, valid: bool, reason: int, times: StageTimes | None) -> None:
        with self._lock:
            self._samples += 1
            self._valid += int(valid)
            self._last_slip = slip
            self._last_valid = valid
            self._last_reason = reason
            if not valid:
                self._invalid_by_reason[reason] += 1
            self._unmeasured += reason == Reason.BOOTSTRAPPING
            self._overload += reason == Reason.OVERLOAD
            if times is not None:
                self._latency.append(times.latency_ms)
                self._latency_run.add(times.latency_ms)
                if reason != Reason.OVERLOAD:  # a shed frame passed no stage: not its times
                    for s in _STAGES:
                        self._stages[s].append(getattr(times, s))

    # -- read by publishers -----------------------------------------------------------
    def snapshot(self) -> HealthSnapshot:
        now = time.monotonic_ns()
        with self._lock:
            while self._arrivals and now - self._arrivals[0] > 1_000_000_000:
                self._arrivals.popleft()
            fps = float(len(self._arrivals))
            latency = list(self._latency)
            latency_run = self._latency_run.copy()
            stages = {s: list(d) for s, d in self._stages.items()}
            since_frame = (
                float("inf") if self._last_frame_ns is None else (now - self._last_frame_ns) * 1e-9
            )
            since_can = (
                float("inf")
                if self._last_can_ok_ns is None
                else (now - self._last_can_ok_ns) * 1e-9
            )
            invalid_by_reason = dict(self._invalid_by_reason)
            snap_counts = (
                self.camera_state,
                self._frames,
                self._samples,
                self._valid,
                self._queue_drops,
                self._seq_gaps,
                self._stalls,
                self._disconnects,
                self._bad_frames,
                self._stale,
                self._unmeasured,
                self._overload,
                self._can_errors,
                self._queue_depth,
                self._queue_high_water,
                self._last_slip,
                self._last_valid,
                self._last_reason,
            )
        # percentiles outside the lock: the pipeline threads must not wait for numpy
        (state, frames, samples, valid, qd, gaps, stalls, disc, bad, stale, unmeasured,
         overload, canerr, depth, hw, slip, last_valid, reason) = snap_counts
        return HealthSnapshot(
            camera_state=state,
            fps=fps,
            frames=frames,
            samples=samples,
            valid=valid,
            queue_drops=qd,
            seq_gaps=gaps,
            stalls=stalls,
            disconnects=disc,
            bad_frames=bad,
            stale=stale,
            unmeasured=unmeasured,
            overload=overload,
            can_errors=canerr,
            queue_depth=depth,
            queue_high_water=hw,
            latency_ms=Percentiles.of(latency),
            stage_ms={s: Percentiles.of(v) for s, v in stages.items()},
            latency_run_ms=latency_run.percentiles(),
            last_slip=slip,
            last_valid=last_valid,
            last_reason=reason,
            since_frame_s=since_frame,
            since_can_ok_s=since_can,
            invalid_by_reason={_reason_name(r): n for r, n in sorted(invalid_by_reason.items())},
        )

    def healthy(self, max_silence_s: float) -> bool:
        """Frames are arriving and CAN sends succeed (the watchdog condition)."""
        s = self.snapshot()
        return s.since_frame_s <= max_silence_s and s.since_can_ok_s <= max_silence_s


class SdNotifier:
    """systemd's notify protocol over `$NOTIFY_SOCKET`; a no-op when it is unset."""

    def __init__(self, address: str | None = None) -> None:
        addr = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self._sock: socket.socket | None = None
        self._addr: str | bytes | None = None
        self.sent = 0
        self.errors = 0
        if not addr:
            return
        if addr.startswith("@"):
            # abstract namespace: a leading NUL instead of '@'
            self._addr = b"\0" + addr[1:].encode()
        elif addr.startswith("/"):
            self._addr = addr
        else:
            log.warning("NOTIFY_SOCKET=%r is neither a path nor @abstract; not notifying", addr)
            return
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @staticmethod
    def watchdog_interval_s() -> float | None:
        """How often systemd wants WATCHDOG=1 (half its timeout), or None if not asked."""
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        if not usec or (pid and pid.isdigit() and int(pid) != os.getpid()):
            return None
        try:
            return max(int(usec) / 2e6, 0.01)
        except ValueError:
            return None

    def notify(self, **fields: str | int) -> bool:
        """Send `KEY=value` lines (e.g. ``READY=1``); False if not sent."""
        if self._sock is None or self._addr is None:
            return False
        msg = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            self._sock.sendto(msg, self._addr)
        except OSError as err:
            # systemd gone or socket full: never let this take the daemon down
            self.errors += 1
            if self.errors == 1:
                log.warning("sd_notify failed: %s", err)
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        if status:
            return self.notify(READY=1, STATUS=status)
        return self.notify(READY=1)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def stopping(self) -> bool:
        return self.notify(STOPPING=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _reason_name(reason: int) -> str:
    try:
        return Reason(reason).name
    except ValueError:  # a measurement process of another version: its number, not a crash
        return str(reason)


def status_text(s: HealthSnapshot) -> str:
    """One line for STATUS= and the log."""
    slip = "   nan" if s.last_slip != s.last_slip else f"{s.last_slip:+.3f}"
    p99 = s.latency_ms.p99
    reason = _reason_name(s.last_reason)
    validity = "valid" if s.last_valid else f"INVALID ({reason})"
    return (
        f"slip {slip} {validity:26s} "
        f"fps {s.fps:5.1f} drops {s.drops} (queue {s.queue_drops}, seq {s.seq_gaps}) "
        + (f"shed {s.overload} " if s.overload else "")
        + f"latency p99 {p99:5.1f} ms camera {s.camera_state.name.lower()}"
    )

"""The live pipeline: camera -> frame queue -> worker pool -> ordered stage -> publishers.

    acquisition thread      camera.read_frame loop; never waits for downstream: frames go
         |                  into the FrameQueue, which drops its oldest when full. A read
         |                  timeout is a stall event, a disconnect a disconnect event.
    FrameQueue (bounded)
         |
    dispatcher thread       numbers every item (the sequence counter) and submits frames
         |                  to the pool; at most `workers + 1` items in flight, so a slow
         |                  pool backs up into the FrameQueue, where drops are counted
    ThreadPoolExecutor      `estimator.extract(image)` (pure; OpenCV releases the GIL)
         |
    Reorderer               results come back in any order; released in sequence order
         |
    ordered stage thread    `estimator.update` / `estimator.invalid` in frame order, then
                            the slip goes to CAN first (latency-critical), then the other
                            publishers (recorder, live view) get the sample, the image and
                            the stage times. With the measurement process the requests are
                            pipelined (two out at most): the next frame's update is sent
                            before the previous sample is collected and published

The acquisition thread also hands every frame to `on_frame` (the recorder's non-blocking
`log_image`) before queueing it, so the recording has the frames the queue dropped.

Every stage's time and the frame-to-CAN latency (host receive time -> CAN send returned)
go into `HealthMonitor`.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import enum
import itertools
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np
import numpy.typing as npt

from drivers.camera.base import Camera, Frame, FrameStatus
from drivers.camera.errors import CameraDisconnected, CameraError, CameraTimeout, EndOfStream
from rigd.measure.types import Reason, SlipSample
from rigd.runtime.frame_queue import FrameQueue, QueueClosed
from rigd.runtime.health import HealthMonitor, StageTimes
from rigd.runtime.rate_log import RateLimitedLog

log = logging.getLogger(__name__)


class Estimator(Protocol):
    """What the pipeline needs of `rigd.measure.estimator.SlipEstimator`."""

    def extract(self, image: npt.NDArray[np.uint8]) -> Any: ...

    def update(self, features: Any, t_ns: int, frame: int) -> SlipSample: ...

    def invalid(self, t_ns: int, frame: int, reason: Reason) -> SlipSample: ...


@runtime_checkable
class PipelinedEstimator(Estimator, Protocol):
    """An estimator in another process (`rigd.runtime.measure_process.MeasureProcess`):
    requests are sent, then collected in the order sent, so the next frame's update can
    start while the ordered stage publishes the previous one."""

    def submit_update(self, features: Any, t_ns: int, frame: int) -> Any: ...

    def submit_invalid(self, t_ns: int, frame: int, reason: Reason) -> Any: ...

    def collect(self, ticket: Any, timeout_s: float | None = None) -> SlipSample | None:
        """The request's sample; with `timeout_s`, None if it has not come by then (the
        request given up: its sample is dropped when it comes)."""


@runtime_checkable
class Discards(Protocol):
    """An estimator holding on to what `extract` returned until it is measured (the
    measurement process's copy of the frame): told when a frame will not be."""

    def discard(self, features: Any) -> None: ...


@runtime_checkable
class PreparesNext(Protocol):
    """An in-process estimator with work for the next pair that can run between frames
    (`SlipEstimator.prepare_next`; a measurement process calls its own)."""

    def prepare_next(self) -> None: ...


class SlipSender(Protocol):
    """The CAN side: sends one slip sample; False if the bus refused it."""

    def send_sample(self, sample: SlipSample) -> bool: ...


class EventKind(enum.IntEnum):
    FRAME = 0
    STALL = 1  # no frame within the stall timeout
    DISCONNECT = 2  # the camera went away (sent once per failed reconnect attempt)


@dataclass(frozen=True, slots=True)
class Item:
    """What the acquisition thread queues: a frame or an event in its place."""

    kind: EventKind
    frame: Frame | None
    t_recv_ns: int  # host time the frame arrived or the event happened
    seq: int  # camera sequence number (of the last frame, for events)


@dataclass(frozen=True, slots=True)
class Output:
    """One published result: the sample, the frame it came from (if any) and its times."""

    index: int  # pipeline sequence number (every item, frames and events)
    sample: SlipSample
    frame: Frame | None
    kind: EventKind
    times: StageTimes | None  # None for events
    can_ok: bool


class Publisher(Protocol):
    """Anything fed each output after CAN (recorder, live view). Must not block long."""

    def publish(self, out: Output) -> None: ...


@dataclass(slots=True)
class _Done:
    item: Item
    features: Any
    error: BaseException | None
    t_start_ns: int
    t_end_ns: int


@dataclass(slots=True)
class _Begun:
    """An item the ordered stage has taken: its sample, or the ticket to collect it by."""

    done: _Done
    t_ordered_ns: int
    reason: Reason | None  # why it is invalid before measuring (None: a frame to measure)
    sample: SlipSample | None = None
    ticket: Any = None
    error: Exception | None = None  # submitting failed


def _sample_time(item: Item) -> tuple[int, int]:
    """(t_ns, frame) of an item's sample: the frame's, or the event's receive time and seq."""
    if item.frame is None:
        return item.t_recv_ns, item.seq
    return item.frame.t_ns, item.frame.seq


class Reorderer:
    """Holds results that finish out of order and releases them by sequence number.

    Bounded by its producer: the dispatcher never has more than `in_flight` items out.
    """

    def __init__(self) -> None:
        self._lock = threading.Condition()
        self._pending: dict[int, Any] = {}
        self._next = 0
        self._closed = False

    def put(self, index: int, value: Any) -> None:
        with self._lock:
            self._pending[index] = value
            if index == self._next:
                self._lock.notify_all()

    def close(self) -> None:
        """No more results after those already numbered; `get` drains, then returns None."""
        with self._lock:
            self._closed = True
            self._lock.notify_all()

    def get(self, timeout_s: float | None = None) -> tuple[int, Any] | None:
        """The next result in sequence order; None on timeout or once closed and drained."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._lock:
            while self._next not in self._pending:
                if self._closed and not self._pending:
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._lock.wait(remaining)
            index = self._next
            self._next += 1
            return index, self._pending.pop(index)

    def drained(self) -> bool:
        """Closed, and every result released."""
        with self._lock:
            return self._closed and not self._pending

    def __len__(self) -> int:
        with self._lock:
            return len(self._pending)


@dataclass(frozen=True, slots=True)
class PipelineOptions:
    queue_depth: int = 8
    workers: int = 2
    stall_timeout_s: float = 0.1
    reconnect_interval_s: float = 0.5
    #: replay --fast: the frame queue blocks instead of dropping (deterministic output)
    lossless: bool = False
    #: a valid sample older than this (its frame's receive time -> now, just before the
    #: CAN send) is sent invalid, reason STALE; None: never (lossless replay ignores it
    #: too: there, how long a frame waits depends on the machine, the output must not)
    max_sample_age_s: float | None = 0.1
    #: a frame that has waited longer than this when its turn to be measured comes (its
    #: arrival -> the ordered stage) is sent at once unmeasured, reason OVERLOAD, and the
    #: estimator pairs the next frame across it: overload sheds samples instead of
    #: delaying every one. None: never (lossless replay never sheds either)
    shed_after_s: float | None = None


class Pipeline:
    """Runs the threads; `start`, then `stop` (or wait for `done` on a finite source)."""

    def __init__(
        self,
        camera: Camera,
        estimator: Estimator,
        *,
        can: SlipSender | None,
        publishers: Sequence[Publisher] = (),
        health: HealthMonitor | None = None,
        options: PipelineOptions | None = None,
        on_first_frame: Callable[[], None] | None = None,
        on_frame: Callable[[Frame], object] | None = None,
    ) -> None:
        self.options = options or PipelineOptions()
        self.camera = camera
        self.estimator = estimator
        self.can = can
        self.publishers = list(publishers)
        self.health = health or HealthMonitor()
        self._on_first_frame = on_first_frame
        # every frame received, before the queue can drop it (the recorder: a recording
        # keeps the frames the measurement had to skip, so a replay can process them)
        self._on_frame = on_frame
        opts = self.options
        self.queue: FrameQueue[Item] = FrameQueue(
            opts.queue_depth, block_when_full=opts.lossless
        )
        self._reorder = Reorderer()
        self._in_flight = threading.BoundedSemaphore(opts.workers + 1)
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=opts.workers, thread_name_prefix="rigd-extract"
        )
        self._stop = threading.Event()
        self.done = threading.Event()  # the ordered stage has published its last output
        self._threads: list[threading.Thread] = []
        self._extract_errors = RateLimitedLog(log, "feature extraction failed")
        self._update_errors = RateLimitedLog(log, "estimator update failed")
        self._publish_errors = RateLimitedLog(log, "publisher failed")
        self._can_errors = RateLimitedLog(log, "CAN send failed")
        self._prepare_errors = RateLimitedLog(log, "preparing the next pair failed")
        self.outputs = 0
        self.error: str | None = None  # why a pipeline thread died (a bug), if one did
        self._started = False
        self._read_started = 0.0
        self._last_disconnect_event = -1e9
        self._disconnect_streak = 0
        self._shed_in_a_row = 0  # frames shed (OVERLOAD) since the last one measured

    # -- control ----------------------------------------------------------------------
    def start(self) -> None:
        if self._started:
            raise RuntimeError("pipeline already started")
        self._started = True
        for name, target in (
            ("rigd-acquire", self._acquire_loop),
            ("rigd-dispatch", self._dispatch_loop),
            ("rigd-ordered", self._ordered_loop),
        ):
            t = threading.Thread(target=self._guard(target), name=name, daemon=True)
            self._threads.append(t)
            t.start()

    def stop(self) -> None:
        """Ask the acquisition thread to stop; the rest drains what is queued."""
        self._stop.set()

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for every thread; True if all ended."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for t in self._threads:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            t.join(remaining)
        alive = any(t.is_alive() for t in self._threads)
        if not alive:
            self._pool.shutdown(wait=True)
        return not alive

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def _guard(self, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except BaseException as err:
                log.exception("pipeline thread %s died", threading.current_thread().name)
                self.error = f"{threading.current_thread().name}: {err!r}"
                self._stop.set()
                self.queue.close()
                self._reorder.close()
                self.done.set()
                # not re-raised: logged with its traceback above, and `error` makes the
                # daemon end with a failure status

        return run

    # -- acquisition ------------------------------------------------------------------
    def _acquire_loop(self) -> None:
        opts = self.options
        last_seq: int | None = None
        first = True
        try:
            while not self._stop.is_set():
                self._read_started = time.monotonic()
                try:
                    frame = self.camera.read_frame(opts.stall_timeout_s)
                except CameraTimeout:
                    self.health.stalled()
                    self._put(Item(EventKind.STALL, None, time.monotonic_ns(), last_seq or 0))
                    continue
                except EndOfStream:
                    break
                except CameraDisconnected as err:
                    self._lost_camera(err, last_seq)
                    last_seq = None  # a reconnected device may restart its counter
                    continue
                except CameraError as err:
                    # any other failure mid-stream: treat as lost and keep trying
                    self._lost_camera(err, last_seq)
                    last_seq = None
                    continue
                if self._disconnect_streak:
                    log.warning("camera back after %d failed reads", self._disconnect_streak)
                    self._disconnect_streak = 0
                gap = 0 if last_seq is None else max(0, frame.seq - last_seq - 1)
                last_seq = frame.seq
                self.health.frame_arrived(frame.t_host_ns, gap)
                if self._on_frame is not None:
                    try:
                        self._on_frame(frame)
                    except Exception as err:
                        self._publish_errors(err)
                self._put(Item(EventKind.FRAME, frame, frame.t_host_ns, frame.seq))
                if first:
                    first = False
                    if self._on_first_frame is not None:
                        self._on_first_frame()
        finally:
            self.queue.close()

    def _put(self, item: Item) -> None:
        self.queue.put(item)
        st = self.queue.stats()
        self.health.queue(st.depth, st.high_water, st.dropped)

    def _lost_camera(self, err: BaseException, last_seq: int | None) -> None:
        """One invalid sample (CAMERA_DISCONNECTED) per failed read, at most one per stall
        timeout, so the brake controller keeps hearing why while the camera is away.

        Backends reconnect by themselves inside `read_frame` (u3v polls for the same
        serial number and re-bootstraps, sim resumes after its outage), so the camera is
        not closed and reopened here; a read that fails at once is retried after
        `reconnect_interval_s`, never in a busy loop.
        """
        now = time.monotonic()
        if now - self._last_disconnect_event >= self.options.stall_timeout_s:
            self._last_disconnect_event = now
            if self._disconnect_streak == 0:
                log.warning("camera lost: %s", err)
            self.health.disconnected()
            self._put(Item(EventKind.DISCONNECT, None, time.monotonic_ns(), last_seq or 0))
        self._disconnect_streak += 1
        if time.monotonic() - self._read_started < 0.005:
            self._stop.wait(self.options.reconnect_interval_s)

    # -- dispatch to the pool ---------------------------------------------------------
    def _dispatch_loop(self) -> None:
        counter = itertools.count()
        try:
            while True:
                try:
                    item = self.queue.get(timeout_s=0.2)
                except QueueClosed:
                    break
                if item is None:
                    continue
                st = self.queue.stats()
                self.health.queue(st.depth, st.high_water, st.dropped)
                # bounded in-flight work: the FrameQueue, not this thread, absorbs overload
                while not self._in_flight.acquire(timeout=0.5):
                    if self.done.is_set():  # the ordered stage died: nobody will release
                        return
                index = next(counter)
                frame = item.frame
                if item.kind is EventKind.FRAME and frame is not None:
                    if frame.status is not FrameStatus.OK:
                        now = time.monotonic_ns()
                        self._reorder.put(index, _Done(item, None, None, now, now))
                        continue
                    fut = self._pool.submit(self._extract, item)
                    fut.add_done_callback(self._make_callback(index))
                else:
                    now = time.monotonic_ns()
                    self._reorder.put(index, _Done(item, None, None, now, now))
        finally:
            # the pool finishes what was submitted; then the reorderer drains and closes
            self._pool.shutdown(wait=True)
            self._reorder.close()

    def _extract(self, item: Item) -> _Done:
        t0 = time.monotonic_ns()
        assert item.frame is not None
        try:
            features = self.estimator.extract(item.frame.image)
        except Exception as err:  # a bad image must cost one invalid sample, not the daemon
            return _Done(item, None, err, t0, time.monotonic_ns())
        return _Done(item, features, None, t0, time.monotonic_ns())

    def _make_callback(self, index: int) -> Callable[[concurrent.futures.Future[_Done]], None]:
        def done(fut: concurrent.futures.Future[_Done]) -> None:
            try:
                result = fut.result()
            except BaseException as err:  # cancelled or died outside _extract's guard
                now = time.monotonic_ns()
                result = _Done(Item(EventKind.FRAME, None, now, -1), None, err, now, now)
            self._reorder.put(index, result)

        return done

    # -- ordered stage and publishers -------------------------------------------------
    def _ordered_loop(self) -> None:
        # With an estimator in another process, up to two requests are out: the next
        # item's is sent as soon as it is ready, before the previous item's sample is
        # collected, sent and published, so the child never waits for this thread (a
        # backlog drains at the child's pace). In-process, one at a time: an update run
        # ahead would hold back the previous sample's CAN frame.
        pipelined = isinstance(self.estimator, PipelinedEstimator)
        ahead = 2 if pipelined else 1
        prepare = (self.estimator.prepare_next
                   if not pipelined and isinstance(self.estimator, PreparesNext) else None)
        begun: collections.deque[tuple[int, _Begun]] = collections.deque()
        try:
            while True:
                while len(begun) < ahead:
                    got = self._reorder.get(timeout_s=0.0 if begun else 0.5)
                    if got is None:
                        break
                    index, done = got
                    self._in_flight.release()
                    begun.append((index, self._begin(done, pipelined)))
                if not begun:
                    if self._reorder.drained():
                        break
                    continue
                index, b = begun.popleft()
                self._finish(index, b)
                if prepare is not None:
                    try:  # the sample is out: the next pair's own work, before it comes
                        prepare()
                    except Exception as err:  # the next update does it again, and reports
                        self._prepare_errors(err)
        finally:
            self.done.set()

    def _begin(self, done: _Done, pipelined: bool) -> _Begun:
        """The item's estimator call: made now (in-process), or its request sent."""
        item = done.item
        frame = item.frame
        t_ordered = time.monotonic_ns()
        reason: Reason | None = None
        if item.kind is EventKind.STALL:
            reason = Reason.CAMERA_STALLED
        elif item.kind is EventKind.DISCONNECT:
            reason = Reason.CAMERA_DISCONNECTED
        elif frame is None:
            # the worker future itself failed; nothing to pair with
            self._extract_errors(done.error or RuntimeError("lost frame"))
            self.health.bad_frame()
            reason = Reason.BAD_FRAME
        elif frame.status is not FrameStatus.OK or done.error is not None:
            if done.error is not None:
                self._extract_errors(done.error)
            self.health.bad_frame()
            reason = Reason.BAD_FRAME
        t_ns, seq = _sample_time(item)
        b = _Begun(done, t_ordered, reason)
        behind = reason is None and self._behind(item, t_ordered)
        self._shed_in_a_row = self._shed_in_a_row + 1 if behind else 0
        if behind:
            # not given to the estimator: its next pair spans this frame, as a dropped one
            # (counted by health from the sample's reason, as BOOTSTRAPPING)
            b.reason = Reason.OVERLOAD
            b.sample = SlipSample.unmeasured(t_ns, seq, Reason.OVERLOAD)
            if isinstance(self.estimator, Discards):
                try:
                    self.estimator.discard(done.features)
                except Exception as err:  # a lost child: the next update restarts it
                    self._update_errors(err)
            return b
        est = self.estimator
        try:
            if pipelined:
                p = cast(PipelinedEstimator, est)
                b.ticket = (p.submit_update(done.features, t_ns, seq) if reason is None
                            else p.submit_invalid(t_ns, seq, reason))
            elif reason is None:
                b.sample = est.update(done.features, t_ns, seq)
            else:
                b.sample = est.invalid(t_ns, seq, reason)
        except Exception as err:
            if reason is not None:
                raise  # as before pipelining: an invalid() that fails is a pipeline bug
            b.error = err
        return b

    def _behind(self, item: Item, now_ns: int) -> bool:
        """The frame waited longer than `shed_after_s` for its turn and a newer one is
        already waiting: the measurement is behind the camera. At most a whole backlog in
        a row (the queue, the frames in flight and the one held): more can only mean that
        even the freshest frame is older than the limit when its turn comes (an
        extraction slower than the limit, e.g. SIFT in-process), where shedding on would
        measure nothing; one is measured, however old, and shedding resumes."""
        opts = self.options
        limit = opts.shed_after_s
        if limit is None or opts.lossless or item.kind is not EventKind.FRAME:
            return False
        if (now_ns - item.t_recv_ns) * 1e-9 <= limit:
            return False
        if self._shed_in_a_row >= opts.queue_depth + opts.workers + 2:
            return False
        return len(self._reorder) > 0 or self.queue.stats().depth > 0

    def _finish(self, index: int, b: _Begun) -> None:
        """Collect the sample, send it on CAN, publish it with the stage times."""
        done = b.done
        item = done.item
        est = self.estimator
        frame = item.frame
        t_ordered = b.t_ordered_ns
        times: StageTimes | None = None
        sample = b.sample
        if sample is None and b.error is None:
            try:
                sample = self._collect_in_time(b, item)
            except Exception as err:
                b.error = err
        if sample is None:  # the request failed (a lost measurement process): say why here
            self._update_errors(b.error or RuntimeError("no sample"))
            sample = est.invalid(*_sample_time(item), b.reason or Reason.INCONSISTENT)
        t_updated = time.monotonic_ns()
        sample = self._fresh_or_stale(sample, item, t_updated)
        can_ok = self._send_can(sample)
        t_sent = time.monotonic_ns()
        if item.kind is EventKind.FRAME and frame is not None:
            times = StageTimes(
                queue_ms=(done.t_start_ns - item.t_recv_ns) * 1e-6,
                extract_ms=(done.t_end_ns - done.t_start_ns) * 1e-6,
                reorder_ms=(t_ordered - done.t_end_ns) * 1e-6,
                update_ms=(t_updated - t_ordered) * 1e-6,
                can_ms=(t_sent - t_updated) * 1e-6,
                latency_ms=(t_sent - item.t_recv_ns) * 1e-6,
            )
        self.health.sample(sample.slip, sample.valid, int(sample.reason), times)
        out = Output(index, sample, frame, item.kind, times, can_ok)
        for pub in self.publishers:
            try:
                pub.publish(out)
            except Exception as err:
                self._publish_errors(err)
        self.outputs += 1

    def _collect_in_time(self, b: _Begun, item: Item) -> SlipSample:
        """The request's sample, waited for at most `max_sample_age_s`: by then it could
        only go out STALE, and waiting on would leave the brake controller hearing nothing
        while one update takes long (a first pair's contact search on a loaded machine:
        1.2 s of silence on CAN). Then the frame goes out unmeasured now, as the frames shed
        meanwhile (OVERLOAD: the measurement was behind), or with its own reason (a stall);
        its late sample is dropped. (Counted from now, not from the frame's arrival: a
        backlog's samples, each a frame's update away, still come, late: STALE.) Lossless
        runs (replay) wait for every sample."""
        est = cast(PipelinedEstimator, self.estimator)
        limit = self.options.max_sample_age_s
        if limit is None or self.options.lossless:
            sample = est.collect(b.ticket)
        else:
            sample = est.collect(b.ticket, limit)
        if sample is None:
            sample = SlipSample.unmeasured(*_sample_time(item), b.reason or Reason.OVERLOAD)
        return sample

    def _fresh_or_stale(self, sample: SlipSample, item: Item, now_ns: int) -> SlipSample:
        """The sample as it may go out: a valid value measured on a frame that arrived
        more than `max_sample_age_s` ago is presented as invalid (STALE), never as valid.
        Its measured figures stay (the recording shows what was late, and by how much)."""
        limit = self.options.max_sample_age_s
        if (limit is None or self.options.lossless or not sample.valid
                or item.kind is not EventKind.FRAME):
            return sample
        if (now_ns - item.t_recv_ns) * 1e-9 <= limit:
            return sample
        self.health.stale_sample()
        return dataclasses.replace(sample, valid=False, reason=Reason.STALE)

    def _send_can(self, sample: SlipSample) -> bool:
        if self.can is None:
            return True
        try:
            ok = self.can.send_sample(sample)
        except Exception as err:  # bus-off, buffer full: report, keep measuring
            self._can_errors(err)
            ok = False
        self.health.can_sent(ok)
        return ok


__all__ = [
    "EndOfStream",
    "Estimator",
    "EventKind",
    "Item",
    "Output",
    "Pipeline",
    "PipelineOptions",
    "Publisher",
    "Reorderer",
    "SlipSender",
]

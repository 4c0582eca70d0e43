"""The pipeline: frame order through the pool, events, drops, bounded latency.

The camera and estimator here are small test stand-ins (the real SimCamera and
SlipEstimator are exercised by the daemon end-to-end tests); what is under test is the
pipeline's threading: queue, pool, reordering, events and counting.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest

from drivers.camera.base import Camera, Frame, FrameStatus
from drivers.camera.errors import CameraDisconnected, CameraTimeout
from rigd.measure.types import Reason, SlipSample
from rigd.runtime.health import HealthMonitor, status_text
from rigd.runtime.pipeline import (
    EndOfStream,
    EventKind,
    Output,
    Pipeline,
    PipelineOptions,
    Reorderer,
)

# -- test stand-ins ------------------------------------------------------------------


def _sample(frame: int, t_ns: int, valid: bool, reason: Reason, slip: float) -> SlipSample:
    return SlipSample(
        frame=frame, t_ns=t_ns, dt_s=0.01, slip=slip, v_tyre_px_s=0.0, v_road_px_s=0.0,
        contact_y_px=0.0, n_tyre=0, n_road=0, n_outlier=0, road_fit_rms_px_s=0.0,
        tyre_fit_rms_px_s=0.0, tyre_gradient_px_s_per_px=0.0, valid=valid, reason=reason,
    )


class StandInEstimator:
    """Features = the image's first pixel; slip = that value / 1000 once paired."""

    def __init__(self, extract_delay_s: dict[int, float] | None = None) -> None:
        self.delay = extract_delay_s or {}
        self.update_order: list[int] = []
        self.extract_done_order: list[int] = []
        self._lock = threading.Lock()
        self._prev: int | None = None

    def extract(self, image: npt.NDArray[np.uint8]) -> int:
        value = int(image[0, 0]) + 256 * int(image[0, 1])
        time.sleep(self.delay.get(value, 0.0))
        with self._lock:
            self.extract_done_order.append(value)
        return value

    def update(self, features: int, t_ns: int, frame: int) -> SlipSample:
        self.update_order.append(frame)
        paired = self._prev is not None
        self._prev = frame
        if not paired:
            return _sample(frame, t_ns, False, Reason.STARTING, float("nan"))
        return _sample(frame, t_ns, True, Reason.OK, features / 1000.0)

    def invalid(self, t_ns: int, frame: int, reason: Reason) -> SlipSample:
        self._prev = None
        return _sample(frame, t_ns, False, reason, float("nan"))


class PipelinedStandIn(StandInEstimator):
    """The same estimator behind submit/collect, computed in order on a thread of its own
    (as the measurement process serves its requests): the pipelined ordered stage."""

    def __init__(self, extract_delay_s: dict[int, float] | None = None,
                 update_s: float = 0.002) -> None:
        super().__init__(extract_delay_s)
        self.update_s = update_s
        self.outstanding = 0
        self.max_outstanding = 0
        self.discarded: list[int] = []  # features of frames extracted, never to be measured
        self._requests: queue.SimpleQueue[tuple[int, Callable[[], SlipSample]]] = (
            queue.SimpleQueue())
        self._results: dict[int, SlipSample] = {}
        self._given_up: set[int] = set()
        self.given_up: list[int] = []  # frames whose collect's timeout passed
        self._frame_of: dict[int, int] = {}  # ticket -> frame
        self._answered = threading.Condition()
        self._next = 0
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            ticket, call = self._requests.get()
            time.sleep(self.update_s)
            sample = call()
            with self._answered:
                if ticket in self._given_up:  # its collector stopped waiting: dropped
                    self._given_up.discard(ticket)
                    self.outstanding -= 1
                else:
                    self._results[ticket] = sample
                self._answered.notify_all()

    def _submit(self, call: Callable[[], SlipSample], frame: int) -> int:
        ticket, self._next = self._next, self._next + 1
        self._frame_of[ticket] = frame
        with self._answered:
            self.outstanding += 1
            self.max_outstanding = max(self.max_outstanding, self.outstanding)
        self._requests.put((ticket, call))
        return ticket

    def submit_update(self, features: int, t_ns: int, frame: int) -> int:
        return self._submit(lambda: self.update(features, t_ns, frame), frame)

    def submit_invalid(self, t_ns: int, frame: int, reason: Reason) -> int:
        return self._submit(lambda: self.invalid(t_ns, frame, reason), frame)

    def discard(self, features: int) -> None:
        self.discarded.append(features)

    def collect(self, ticket: int, timeout_s: float | None = None) -> SlipSample | None:
        with self._answered:
            if not self._answered.wait_for(lambda: ticket in self._results,
                                           10.0 if timeout_s is None else timeout_s):
                assert timeout_s is not None, f"request {ticket} never answered"
                self._given_up.add(ticket)  # its sample is dropped when it comes
                self.given_up.append(self._frame_of[ticket])
                return None
            self.outstanding -= 1
            return self._results.pop(ticket)


def _image(seq: int) -> npt.NDArray[np.uint8]:
    img = np.zeros((4, 4), np.uint8)
    img[0, 0] = seq % 256
    img[0, 1] = seq // 256
    return img


class ScriptCamera(Camera):
    """Plays a script: ints are frame sequence numbers, "stall"/"gone" raise, then ends."""

    backend = "script"

    def __init__(self, script: list[int | str], period_s: float = 0.0) -> None:
        super().__init__()
        self.script = list(script)
        self.period_s = period_s
        self.reads = 0
        self.opens = 0
        self.sink: Collect | None = None
        self.at_arrival: dict[int, int] = {}

    def _open(self) -> None:
        self.opens += 1

    def _close(self) -> None:
        pass

    def _read_internal(self, timeout_s: float) -> Frame:
        if self.period_s:
            time.sleep(self.period_s)
        if not self.script:
            raise EndOfStream("script done")
        step = self.script.pop(0)
        self.reads += 1
        if step == "stall":
            raise CameraTimeout("no trigger")
        if step == "gone":
            raise CameraDisconnected("unplugged")
        if step == "bad":
            return Frame(self.reads, None, time.monotonic_ns(), _image(0), FrameStatus.INCOMPLETE)
        assert isinstance(step, int)
        if self.sink is not None:
            self.at_arrival[step] = len(self.sink.outputs)
        return Frame(step, step * 10_000_000, time.monotonic_ns(), _image(step))


@dataclass
class Collect:
    outputs: list[Output]
    camera: ScriptCamera | None = None
    ahead: list[int] | None = None

    def publish(self, out: Output) -> None:
        if self.camera is not None and self.ahead is not None and out.frame is not None:
            # outputs published between this frame's arrival and its own output
            self.ahead.append(len(self.outputs) - self.camera.at_arrival[out.frame.seq])
        self.outputs.append(out)


class CanStandIn:
    def __init__(self) -> None:
        self.sent: list[SlipSample] = []

    def send_sample(self, sample: SlipSample) -> bool:
        self.sent.append(sample)
        return True


def _run(cam: Camera, est: StandInEstimator, opts: PipelineOptions,
         sink: Collect, can: CanStandIn) -> HealthMonitor:
    health = HealthMonitor()
    pipe = Pipeline(cam, est, can=can, publishers=[sink], health=health, options=opts)
    cam.open()
    pipe.start()
    assert pipe.done.wait(30), "pipeline did not drain"
    assert pipe.join(10)
    return health


# -- tests ----------------------------------------------------------------------------


def test_reorderer_releases_in_sequence_order() -> None:
    r = Reorderer()
    for i in (3, 1, 0, 2, 5, 4):
        r.put(i, f"v{i}")
    r.close()
    got = []
    while (x := r.get(0.1)) is not None:
        got.append(x)
    assert got == [(i, f"v{i}") for i in range(6)]
    assert r.drained()


@pytest.mark.parametrize("estimator", [StandInEstimator, PipelinedStandIn])
def test_ordered_stage_keeps_frame_order_when_pool_finishes_out_of_order(
        estimator: type[StandInEstimator]) -> None:
    # every 4th frame takes much longer to extract, so later frames finish first
    delays = {i: 0.03 for i in range(0, 40, 4)}
    est = estimator(delays)
    cam = ScriptCamera(list(range(40)))
    sink = Collect([])
    can = CanStandIn()
    _run(cam, est, PipelineOptions(queue_depth=64, workers=3, lossless=True), sink, can)
    # the pool really did finish out of order ...
    assert est.extract_done_order != sorted(est.extract_done_order)
    assert sorted(est.extract_done_order) == list(range(40))
    # ... yet the estimator, CAN and the publishers saw frame order
    assert est.update_order == list(range(40))
    assert [s.frame for s in can.sent] == list(range(40))
    assert [o.sample.frame for o in sink.outputs] == list(range(40))
    assert [o.index for o in sink.outputs] == list(range(40))
    # and the slip of frame k is the feature of frame k (no mix-up between frames)
    for o in sink.outputs[1:]:
        assert o.sample.slip == o.sample.frame / 1000.0
        assert o.times is not None and o.times.latency_ms >= o.times.extract_ms
    if isinstance(est, PipelinedStandIn):  # the next request went out before a collect
        assert est.max_outstanding == 2 and est.outstanding == 0


@pytest.mark.parametrize("estimator", [StandInEstimator, PipelinedStandIn])
def test_stall_and_disconnect_become_invalid_samples_in_order(
        estimator: type[StandInEstimator]) -> None:
    script: list[int | str] = [0, 1, 2, "stall", "stall", 3, 4, "gone", 10, 11, "bad", 12]
    est = estimator()
    cam = ScriptCamera(script)
    sink = Collect([])
    can = CanStandIn()
    opts = PipelineOptions(queue_depth=64, workers=2, lossless=True,
                           reconnect_interval_s=0.01)
    health = _run(cam, est, opts, sink, can)
    kinds = [(o.kind, o.sample.reason, o.sample.valid) for o in sink.outputs]
    F, S, D = EventKind.FRAME, EventKind.STALL, EventKind.DISCONNECT
    assert kinds == [
        (F, Reason.STARTING, False), (F, Reason.OK, True), (F, Reason.OK, True),
        (S, Reason.CAMERA_STALLED, False), (S, Reason.CAMERA_STALLED, False),
        # the stall reset pairing: frame 3 starts a new pair
        (F, Reason.STARTING, False), (F, Reason.OK, True),
        (D, Reason.CAMERA_DISCONNECTED, False),
        (F, Reason.STARTING, False), (F, Reason.OK, True),
        (F, Reason.BAD_FRAME, False),
        (F, Reason.STARTING, False),
    ]
    assert [s.reason for s in can.sent] == [k[1] for k in kinds]
    snap = health.snapshot()
    assert (snap.stalls, snap.disconnects, snap.bad_frames) == (2, 1, 1)
    # the backend reconnects itself: the pipeline never reopens it; the seq jump after
    # the outage is not counted as a gap (the camera counts what it lost meanwhile)
    assert cam.opens == 1
    assert snap.seq_gaps == 0
    assert snap.frames == 9


def test_sequence_gaps_are_counted_as_drops() -> None:
    est = StandInEstimator()
    cam = ScriptCamera([0, 1, 5, 6, 9])
    sink = Collect([])
    health = _run(cam, est, PipelineOptions(lossless=True), sink, CanStandIn())
    snap = health.snapshot()
    assert snap.seq_gaps == 3 + 2
    assert snap.drops == 5


def test_overflow_drops_oldest_counts_and_bounds_latency() -> None:
    # extraction (5 ms with one worker) is slower than the camera: the queue overflows
    n = 300
    est = StandInEstimator({i: 0.005 for i in range(n)})
    cam = ScriptCamera(list(range(n)))
    ahead: list[int] = []
    sink = Collect([], cam, ahead)
    cam.sink = sink
    can = CanStandIn()
    depth, workers = 4, 1
    health = _run(cam, est, PipelineOptions(queue_depth=depth, workers=workers), sink, can)
    snap = health.snapshot()
    published = [o.sample.frame for o in sink.outputs]
    assert snap.queue_drops > 0
    # every frame is either published or counted as dropped, never silently lost
    assert len(published) + snap.queue_drops == n
    assert published == sorted(published)
    assert snap.queue_high_water <= depth
    # bounded latency: a frame waits for at most the queue, the in-flight items
    # (workers + 1), the one the dispatcher holds and the one being measured
    assert ahead and max(ahead) <= depth + (workers + 1) + 2



class _SlowUpdate(StandInEstimator):
    """One update takes `hold_s` (a host stall, a long bootstrap): the frames behind it
    wait in the queue; every update takes `every_s` (a measurement slower than the
    camera)."""

    def __init__(self, slow_frame: int = -1, hold_s: float = 0.0, every_s: float = 0.0
                 ) -> None:
        super().__init__()
        self.slow_frame, self.hold_s, self.every_s = slow_frame, hold_s, every_s

    def update(self, features: int, t_ns: int, frame: int) -> SlipSample:
        time.sleep(self.hold_s if frame == self.slow_frame else self.every_s)
        return super().update(features, t_ns, frame)


class _PipelinedSlowUpdate(PipelinedStandIn):
    """`_SlowUpdate`'s one slow update, behind submit/collect."""

    def __init__(self, slow_frame: int, hold_s: float) -> None:
        super().__init__(update_s=0.0)
        self.slow_frame, self.hold_s = slow_frame, hold_s

    def update(self, features: int, t_ns: int, frame: int) -> SlipSample:
        if frame == self.slow_frame:
            time.sleep(self.hold_s)
        return super().update(features, t_ns, frame)


@pytest.mark.parametrize("mode", ["live", "lossless", "no limit"])
def test_a_late_valid_sample_goes_out_invalid_as_stale(mode: str) -> None:
    """A valid measurement of a frame that arrived more than `max_sample_age_s` before
    its CAN send is sent with valid=False, reason STALE (its figures kept), and counted;
    the fresh ones after the backlog are valid again. Lossless replay and no limit leave
    every sample as the estimator made it."""
    n, limit_s = 60, 0.1
    est = _SlowUpdate(slow_frame=10, hold_s=0.3)
    cam = ScriptCamera(list(range(n)), period_s=0.01)
    sink = Collect([])
    can = CanStandIn()
    opts = PipelineOptions(queue_depth=64, workers=1, lossless=mode == "lossless",
                           max_sample_age_s=None if mode == "no limit" else limit_s)
    health = _run(cam, est, opts, sink, can)
    frames = [o for o in sink.outputs if o.times is not None]
    assert len(frames) == n and [s.frame for s in can.sent] == list(range(n))
    assert [s.valid for s in can.sent] == [o.sample.valid for o in sink.outputs]
    stale = [o for o in frames if o.sample.reason is Reason.STALE]
    assert health.snapshot().stale == len(stale)
    if mode != "live":
        assert not stale and all(o.sample.valid for o in frames[1:])
        assert max(o.times.latency_ms for o in frames if o.times) > 200  # late, yet valid
        return
    # the slow frame and those queued behind it were late: none of them presented valid
    assert len(stale) >= 10
    for o in stale:
        assert o.times is not None and o.times.latency_ms > 1e3 * limit_s
        assert not o.sample.valid and o.sample.slip == o.sample.frame / 1000.0
    for o in frames[1:]:
        assert o.times is not None
        if o.times.latency_ms > 2e3 * limit_s:
            assert o.sample.reason is Reason.STALE
    assert all(o.sample.valid for o in frames[-5:])  # the backlog drained: fresh again

@pytest.mark.parametrize("mode", ["live", "pipelined", "lossless"])
def test_frames_that_waited_too_long_are_sent_at_once_unmeasured(mode: str) -> None:
    """Behind a 0.3 s update, the frames that waited longer than `shed_after_s` go out at
    once, invalid with reason OVERLOAD, without reaching the estimator (the next pair
    spans them, as it spans a dropped frame); they are counted, every frame still has
    its sample in order, and after them the samples are measured, valid and fresh again
    (none STALE but the slow one). With the measurement in another process (pipelined)
    the slow frame itself does not hold the CAN output: once its sample has been waited
    for `max_sample_age_s` it goes out unmeasured (OVERLOAD), its late sample dropped.
    Lossless replay measures every frame."""
    n = 60
    est = (_PipelinedSlowUpdate(slow_frame=10, hold_s=0.3) if mode == "pipelined"
           else _SlowUpdate(slow_frame=10, hold_s=0.3))
    cam = ScriptCamera(list(range(n)), period_s=0.01)
    sink = Collect([])
    can = CanStandIn()
    opts = PipelineOptions(queue_depth=64, workers=1, lossless=mode == "lossless",
                           max_sample_age_s=0.1, shed_after_s=0.05)
    health = _run(cam, est, opts, sink, can)
    assert [s.frame for s in can.sent] == list(range(n))
    shed = [s.frame for s in can.sent if s.reason is Reason.OVERLOAD]
    snap = health.snapshot()
    assert snap.overload == len(shed)
    assert (f"shed {len(shed)} " in status_text(snap)) == bool(shed)  # the readout says so
    # every frame's latency counts; the stage times only of the frames that went through
    assert snap.latency_ms.n == n and snap.stage_ms["update_ms"].n == n - len(shed)
    if mode == "lossless":
        assert not shed and est.update_order == list(range(n))
        return
    # the frames that arrived during the hold, and only they (a few at its end may be
    # measured: shedding is fast, so the backlog's last ones are still young)
    given_up = est.given_up if isinstance(est, PipelinedStandIn) else []
    # the slow frame, and any sent while its hold lasted (young enough not to be shed)
    assert given_up[:1] == ([10] if mode == "pipelined" else [])
    assert len(shed) >= 15 and min(shed) == min([11, *given_up]) and max(shed) < 45
    assert set(given_up) <= set(shed)
    assert set(shed) & set(est.update_order) == set(given_up)  # measured, too late
    if isinstance(est, PipelinedStandIn):  # what it holds of them let go (features = seq)
        assert est.discarded == [f for f in shed if f not in given_up]
        slow = next(o for o in sink.outputs if o.sample.frame == 10)
        assert slow.times is not None and slow.times.latency_ms < 1e3 * est.hold_s
    assert all(not s.valid and math.isnan(s.slip) for s in can.sent if s.frame in shed)
    stale = [s.frame for s in can.sent if s.reason is Reason.STALE]
    if mode == "pipelined":  # the slow one given up; one sent during the hold may be late
        assert 10 not in stale and set(stale) <= set(est.update_order) - set(given_up)
    else:
        assert stale == [10]
    after = [s for s in can.sent if s.frame > max(shed)]
    assert after and all(s.valid for s in after)  # paired across the shed frames


@pytest.mark.parametrize("shed_after_s", [None, 0.05])
def test_sustained_overload_sheds_samples_instead_of_sending_all_stale(
        shed_after_s: float | None) -> None:
    """Updates at 25 ms for a 100 Hz camera: without shedding the queue stays full and
    every measured frame goes out STALE; shedding the frames that waited too long keeps
    the measured ones fresh: fewer samples measured, but valid on time."""
    n = 150
    est = _SlowUpdate(every_s=0.025)
    cam = ScriptCamera(list(range(n)), period_s=0.01)
    sink = Collect([])
    can = CanStandIn()
    opts = PipelineOptions(queue_depth=8, workers=1, max_sample_age_s=0.1,
                           shed_after_s=shed_after_s)
    health = _run(cam, est, opts, sink, can)
    snap = health.snapshot()
    assert len(can.sent) + snap.queue_drops == n  # every frame answered or counted
    valid = sum(s.valid for s in can.sent)
    stale = sum(s.reason is Reason.STALE for s in can.sent)
    if shed_after_s is None:
        assert snap.overload == 0 and valid <= 0.1 * n and stale >= 0.5 * len(est.update_order)
    else:
        assert snap.overload >= 0.3 * n
        assert valid >= 0.2 * n and stale <= 0.05 * n


def test_a_frame_is_shed_only_for_a_newer_one_and_never_all_of_them() -> None:
    """Extraction alone (50 ms) longer than `shed_after_s` (30 ms): a frame with nothing
    newer waiting is measured however old (at 5 Hz every one is), and at 100 Hz, where a
    newer one always waits, at most a whole backlog is shed in a row before one is
    measured: shedding never starves the measurement."""
    slow = {i: 0.05 for i in range(200)}
    for period_s, n in ((0.2, 8), (0.01, 120)):
        est = StandInEstimator(slow)
        cam = ScriptCamera(list(range(n)), period_s=period_s)
        sink = Collect([])
        can = CanStandIn()
        opts = PipelineOptions(queue_depth=4, workers=2, max_sample_age_s=None,
                               shed_after_s=0.03)
        _run(cam, est, opts, sink, can)
        reasons = [s.reason for s in can.sent]
        if period_s > 0.05:
            assert Reason.OVERLOAD not in reasons and len(est.update_order) == n
            continue
        assert Reason.OVERLOAD in reasons
        run = longest = 0
        for r in reasons:
            run = run + 1 if r is Reason.OVERLOAD else 0
            longest = max(longest, run)
        assert longest <= 4 + 2 + 2
        assert sum(s.valid for s in can.sent) >= len(can.sent) // 10


class _BrokenInvalid(StandInEstimator):
    def invalid(self, t_ns: int, frame: int, reason: Reason) -> SlipSample:
        raise RuntimeError("bug in the estimator")


def test_a_dying_pipeline_thread_ends_the_run_and_is_reported() -> None:
    cam = ScriptCamera([0, 1, "stall", 2, 3])
    sink = Collect([])
    pipe = Pipeline(cam, _BrokenInvalid(), can=CanStandIn(), publishers=[sink],
                    options=PipelineOptions(lossless=True))
    cam.open()
    pipe.start()
    assert pipe.done.wait(30)
    assert pipe.join(10)
    assert pipe.error is not None and "rigd-ordered" in pipe.error
    assert [o.sample.frame for o in sink.outputs] == [0, 1]

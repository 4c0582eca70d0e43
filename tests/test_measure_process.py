"""The measurement in its own process (rigd/runtime/measure_process.py): the same samples as
in the daemon's process, and a dead child costs invalid samples, never the daemon."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from rigd.measure.config import MeasureConfig
from rigd.measure.estimator import SlipEstimator
from rigd.measure.types import Reason, SlipSample
from rigd.runtime.measure_process import MeasureProcess, MeasureProcessLost

N_FRAMES = 40


@pytest.fixture(scope="module")
def scene_frames() -> tuple[list[np.ndarray], list[int]]:
    scene = Scene(get_scenario("braking-ramp", duration_s=N_FRAMES / 100))
    n = min(N_FRAMES, scene.n_frames)
    return [scene.render(i) for i in range(n)], [round(scene.time_s(i) * 1e9) for i in range(n)]


def _same(a: SlipSample, b: SlipSample) -> bool:
    for name in SlipSample.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True


def _in_dev_shm(name: str | None) -> bool:
    assert name is not None
    return (Path("/dev/shm") / name.lstrip("/")).exists()


@pytest.mark.parametrize("overlap", [True, False], ids=["overlap", "in-turn"])
def test_same_samples_as_in_process(scene_frames: tuple[list[np.ndarray], list[int]],
                                    overlap: bool) -> None:
    """The child's samples are the in-process estimator's (which overlaps its steps),
    whether the child overlaps them on two threads or runs them in turn."""
    images, times = scene_frames
    ref = SlipEstimator()
    want = [ref.update(ref.extract(im), t, i)
            for i, (im, t) in enumerate(zip(images, times, strict=True))]
    with MeasureProcess(debug=True, overlap=overlap) as mp:
        # as the pipeline does: extraction from a pool, updates in frame order
        with ThreadPoolExecutor(2) as pool:
            got = []
            for i, token in enumerate(pool.map(mp.extract, images)):
                got.append(mp.update(token, times[i], i))
                if i == 0:
                    ring = mp.ring_name
                    # attached by the child: the name is gone already (nothing to leak)
                    assert not _in_dev_shm(ring)
                if got[-1].valid:
                    assert mp.last_debug is not None and mp.last_debug.frame1 == i
                    assert mp.last_quality["sigma_slip"] > 0
        pid = mp.pid
        assert pid is not None
    assert sum(s.valid for s in want) >= N_FRAMES - 5
    assert all(_same(a, b) for a, b in zip(want, got, strict=True))
    # closed: no child left, no shared memory left
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert mp.ring_name is None and not _in_dev_shm(ring)



class _CountingSift:
    """The estimator's own SIFT, counting its detections (a spy, not a stand-in)."""

    def __init__(self, sift: object) -> None:
        self.sift = sift
        self.calls = 0

    def detectAndCompute(self, image: np.ndarray, mask: np.ndarray) -> object:
        self.calls += 1
        return self.sift.detectAndCompute(image, mask)  # type: ignore[attr-defined]


@pytest.mark.parametrize("overlap", [True, False], ids=["overlap", "in-turn"])
def test_preparing_the_next_pair_between_frames_changes_no_sample(
        scene_frames: tuple[list[np.ndarray], list[int]], overlap: bool) -> None:
    """`prepare_next` after each sample (as the measurement process does) gives the very
    samples of an estimator that never calls it, and takes the first pair's SIFT of frame
    t out of that pair's update: its update detects once (frame t+1) instead of twice."""
    import cv2

    from rigd.measure import estimator

    images, times = scene_frames
    estimator.set_step_overlap(overlap)
    try:
        runs: dict[bool, tuple[list[SlipSample], int]] = {}
        for prepare in (False, True):
            # (the contact not located: frame 0's tyre region is known ahead)
            est = SlipEstimator(MeasureConfig(locate_attempts=0))
            spy = _CountingSift(cv2.SIFT_create(nfeatures=est.config.max_keypoints))
            est._sift = spy  # type: ignore[assignment]
            samples = [est.update(est.extract(images[0]), times[0], 0)]
            if prepare:
                est.prepare_next()
                assert est._history[-1].sift is not None  # frame 0's tyre region, ahead
            before = spy.calls
            samples.append(est.update(est.extract(images[1]), times[1], 1))
            in_bootstrap = spy.calls - before
            for i in range(2, len(images)):
                if prepare:
                    est.prepare_next()
                samples.append(est.update(est.extract(images[i]), times[i], i))
            runs[prepare] = samples, in_bootstrap
    finally:
        estimator.set_step_overlap(True)
    (plain, plain_calls), (prepared, prepared_calls) = runs[False], runs[True]
    # the first pair is measured (sent RATE_UNKNOWN: no rate yet to carry it to its frame)
    assert plain[1].reason is Reason.RATE_UNKNOWN and math.isfinite(plain[1].slip)
    assert sum(s.valid for s in plain) >= N_FRAMES - 5
    assert all(_same(a, b) for a, b in zip(plain, prepared, strict=True))
    assert (plain_calls, prepared_calls) == (2, 1)


def test_overlap_off_runs_the_steps_inline_on_the_calling_thread() -> None:
    """With overlap off, what the estimator would hand to its auxiliary threads runs at
    once on the caller's thread (a failure kept in the future, as a pool's would be)."""
    import threading

    from rigd.measure import estimator

    estimator.set_step_overlap(False)
    try:
        pool = estimator._aux_pool()
        done = pool.submit(threading.get_ident)
        assert done.done() and done.result() == threading.get_ident()
        failed = pool.submit(int, "not a number")
        assert failed.done() and isinstance(failed.exception(), ValueError)
    finally:
        estimator.set_step_overlap(True)
    on = estimator._aux_pool().submit(threading.get_ident)
    assert on.result(5) != threading.get_ident()  # back on the auxiliary threads

def test_killed_child_costs_invalid_samples_then_recovers(
        scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    images, times = scene_frames
    with MeasureProcess() as mp:
        first = [mp.update(mp.extract(im), t, i)
                 for i, (im, t) in enumerate(zip(images[:10], times[:10], strict=True))]
        assert sum(s.valid for s in first) >= 7
        pid = mp.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        time.sleep(0.2)
        token = None
        with pytest.raises(MeasureProcessLost, match="measurement process"):
            token = mp.extract(images[10])
            mp.update(token, times[10], 10)
        # what the pipeline then does: an invalid sample, from a new child
        lost = mp.invalid(times[10], 10, Reason.INCONSISTENT)
        assert not lost.valid and lost.reason is Reason.INCONSISTENT
        assert mp.restarts == 1 and mp.pid not in (None, pid)
        again = [mp.update(mp.extract(im), t, i)
                 for i, (im, t) in enumerate(zip(images[11:], times[11:], strict=True), start=11)]
        assert not again[0].valid  # a fresh start: the first frame has no partner
        assert sum(s.valid for s in again) >= len(again) - 4


def test_service_stop_signals_are_for_the_daemon(
        scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    """systemd's stop and Ctrl-C reach every process of the group: the child keeps
    measuring (the daemon drains its last frames through it, then stops it)."""
    images, times = scene_frames
    with MeasureProcess() as mp:
        pid = mp.pid
        assert pid is not None
        first = [mp.update(mp.extract(im), t, i)
                 for i, (im, t) in enumerate(zip(images[:6], times[:6], strict=True))]
        os.kill(pid, signal.SIGTERM)
        os.kill(pid, signal.SIGINT)
        time.sleep(0.2)
        later = [mp.update(mp.extract(im), t, i)
                 for i, (im, t) in enumerate(zip(images[6:12], times[6:12], strict=True),
                                             start=6)]
        assert mp.pid == pid and mp.restarts == 0
        assert sum(s.valid for s in first + later) >= 9


def test_bad_images_are_bad_frames(scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    images, times = scene_frames
    with MeasureProcess() as mp:
        ok = [mp.update(mp.extract(im), t, i)
              for i, (im, t) in enumerate(zip(images[:5], times[:5], strict=True))]
        assert ok[-1].valid
        # two channels: no grey conversion for that, extraction fails in the child
        two = np.zeros((480, 640, 2), np.uint8)
        bad = mp.update(mp.extract(two), times[5], 5)
        assert not bad.valid and bad.reason is Reason.BAD_FRAME
        # a larger frame than the ring's slots: a new ring; measured (honestly) as usual
        big = np.zeros((480, 640, 3), np.uint8)
        big[:] = images[6][:, :, None]
        sample = mp.update(mp.extract(big), times[6], 6)
        assert sample.frame == 6 and (not sample.valid or math.isfinite(sample.slip))
        after = [mp.update(mp.extract(im), t, i)
                 for i, (im, t) in enumerate(zip(images[7:], times[7:], strict=True), start=7)]
        assert sum(s.valid for s in after) >= len(after) - 4


def test_a_discarded_frame_is_let_go_and_the_others_wait_for_their_update(
        scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    """Frames the pipeline sheds (OVERLOAD) are extracted but never updated: discarded,
    the child drops its copy of each, so however many there are, a frame that is still
    to be measured keeps its place (without `discard` the child holds at most 64 and
    lets the oldest go: that frame would come out BAD_FRAME)."""
    images, times = scene_frames
    with MeasureProcess() as mp:
        first = [mp.update(mp.extract(im), t, i)
                 for i, (im, t) in enumerate(zip(images[:5], times[:5], strict=True))]
        assert first[-1].valid
        kept = mp.extract(images[5])
        for k in range(100):
            mp.discard(mp.extract(images[6 + k % 10]))
        sample = mp.update(kept, times[5], 5)
        assert sample.frame == 5 and sample.reason is not Reason.BAD_FRAME and sample.valid


def test_the_child_runs_at_the_configured_priority_or_says_why_not(
        caplog: pytest.LogCaptureFixture) -> None:
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    with MeasureProcess(nice=3) as mp:  # lowering is always allowed
        assert mp.pid is not None and mp.child_nice == min(19, mine + 3)
        assert os.getpriority(os.PRIO_PROCESS, mp.pid) == mp.child_nice
    with MeasureProcess(nice=-2) as mp:
        assert mp.pid is not None
        raised = mp.child_nice == max(-20, mine - 2)
        assert raised or os.geteuid() != 0  # root may always raise it
        if raised:
            assert "measure_nice" not in caplog.text
        else:  # refused: it runs at the daemon's priority, and the log says what is missing
            assert mp.child_nice == mine
            assert "CAP_SYS_NICE" in caplog.text and "measure_nice -2" in caplog.text
        assert os.getpriority(os.PRIO_PROCESS, mp.pid) == mp.child_nice


def test_a_slow_start_is_explained_and_one_past_its_timeout_is_reported_cleanly(
        caplog: pytest.LogCaptureFixture) -> None:
    """A machine's first start compiles the kernels (67 s on the 2-core VM: it had timed
    out at 60 s, `rigd run` ending in a traceback on a fresh machine). A start slower than
    the notice says why; one past the timeout is a RigdError (the commands print it, no
    traceback) and leaves no child behind."""
    from rigd.errors import RigdError

    with (caplog.at_level(logging.WARNING, logger="rigd.runtime.measure_process"),
          MeasureProcess(start_notice_s=0.01) as mp):  # spawning alone takes longer
        assert mp.pid is not None
        sample = mp.update(mp.extract(np.zeros((480, 640), np.uint8)), 0, 0)
        assert sample.reason is Reason.STARTING
    assert "still starting after 0 s: its first start on this machine compiles" in caplog.text
    mp = MeasureProcess(start_timeout_s=0.05)
    with pytest.raises(RigdError, match=r"^measurement process did not start within 0.05 s$"):
        mp.start()
    assert mp.pid is None
    mp.close()


def test_pipelined_requests_give_the_same_samples_in_order(
        scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    images, times = scene_frames
    n = 16
    ref = SlipEstimator()
    want = [ref.update(ref.extract(im), t, i)
            for i, (im, t) in enumerate(zip(images[:n], times[:n], strict=True))]
    with MeasureProcess() as mp:
        tokens = [mp.extract(im) for im in images[:n]]
        got: list[SlipSample] = []
        ahead = []
        for i in range(n):  # two requests out at a time, as the ordered stage keeps them
            ahead.append(mp.submit_update(tokens[i], times[i], i))
            if len(ahead) == 2:
                got.append(mp.collect(ahead.pop(0)))
        got.extend(mp.collect(t) for t in ahead)
        assert [s.frame for s in got] == list(range(n))
        assert all(_same(a, b) for a, b in zip(want, got, strict=True))
        # a request sent and answered while two others are out: their answers wait for
        # their tickets (a result is never handed to the wrong request)
        more = [mp.extract(im) for im in images[n:n + 2]]
        first = mp.submit_update(more[0], times[n], n)
        second = mp.submit_update(more[1], times[n + 1], n + 1)
        gap = mp.invalid(times[n + 1] + 1, n + 2, Reason.CAMERA_STALLED)
        assert gap.frame == n + 2 and gap.reason is Reason.CAMERA_STALLED and not gap.valid
        assert mp.collect(first).frame == n and mp.collect(second).frame == n + 1


def test_a_ticket_of_a_lost_child_fails_at_once(
        scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    images, times = scene_frames
    with MeasureProcess(hang_s=2.0) as mp:
        mp.collect(mp.submit_update(mp.extract(images[0]), times[0], 0))
        pid = mp.pid
        assert pid is not None
        tokens = [mp.extract(im) for im in images[1:3]]
        time.sleep(0.2)  # extracted: the child holds the features
        os.kill(pid, signal.SIGSTOP)  # it cannot answer what follows
        first = mp.submit_update(tokens[0], times[1], 1)
        second = mp.submit_update(tokens[1], times[2], 2)
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(MeasureProcessLost, match="exited"):
            mp.collect(first)
        fresh = mp.invalid(times[1], 1, Reason.INCONSISTENT)  # from a new child
        assert fresh.frame == 1 and not fresh.valid and mp.pid not in (None, pid)
        with pytest.raises(MeasureProcessLost, match="lost before it answered"):
            mp.collect(second)  # sent to the old child: fails without reading an answer


def test_a_request_given_up_is_measured_and_its_late_answer_dropped(
        scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    """`collect` with a timeout (the ordered stage's, so that one slow update does not
    silence CAN): the child, stopped, cannot answer in time, so the request is given up;
    it is still measured in order, its answer is dropped when it comes, and the next
    request gets its own sample: the in-process estimator's for that frame."""
    images, times = scene_frames
    n = 6
    ref = SlipEstimator()
    want = [ref.update(ref.extract(im), t, i)
            for i, (im, t) in enumerate(zip(images[:n], times[:n], strict=True))]
    with MeasureProcess(hang_s=30.0) as mp:
        tokens = [mp.extract(im) for im in images[:n]]
        got = [mp.collect(mp.submit_update(tokens[i], times[i], i)) for i in range(n - 2)]
        pid = mp.pid
        assert pid is not None
        os.kill(pid, signal.SIGSTOP)
        try:
            slow = mp.submit_update(tokens[n - 2], times[n - 2], n - 2)
            assert mp.collect(slow, 0.05) is None
            nxt = mp.submit_update(tokens[n - 1], times[n - 1], n - 1)
        finally:
            os.kill(pid, signal.SIGCONT)
        last = mp.collect(nxt, 30.0)
        assert last is not None and last.frame == n - 1 and mp.pid == pid
        assert all(_same(a, b) for a, b in zip(want[:n - 2], got, strict=True))
        assert _same(want[n - 1], last)  # paired with the frame given up: it was measured


def test_a_child_that_answers_nothing_while_given_up_on_is_lost(
        scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    """Timeouts do not hide a hung child: silent for `hang_s` while asked, it is lost
    (and the next request goes to a new one)."""
    images, times = scene_frames
    with MeasureProcess(hang_s=0.5) as mp:
        mp.collect(mp.submit_update(mp.extract(images[0]), times[0], 0))
        pid = mp.pid
        assert pid is not None
        token = mp.extract(images[1])
        time.sleep(0.2)  # extracted: the child holds the features
        os.kill(pid, signal.SIGSTOP)
        try:
            ticket = mp.submit_update(token, times[1], 1)
            with pytest.raises(MeasureProcessLost, match="no answer within"):
                for _ in range(100):
                    assert mp.collect(ticket, 0.05) is None
                    ticket = mp.submit_invalid(times[1], 1, Reason.CAMERA_STALLED)
        finally:
            with contextlib.suppress(ProcessLookupError):  # lost: the daemon ended it
                os.kill(pid, signal.SIGCONT)
        fresh = mp.invalid(times[2], 2, Reason.CAMERA_STALLED)
        assert fresh.frame == 2 and mp.pid not in (None, pid)


def test_a_grown_frames_ring_stays_until_the_child_has_attached(
        scene_frames: tuple[list[np.ndarray], list[int]]) -> None:
    """A frame larger than the ring's slots brings a new ring. Its name is unlinked only on
    an answer to a request sent after it: an answer to an earlier one can come from the
    child's ordered thread before its reader has attached (recorded failure: a replay
    whose frames grew from 320 x 240 to 640 x 480 lost the child 1 run in 6-10: its attach
    found no such file, or died of SIGSEGV: the old ring closed under a copy in flight)."""
    images, times = scene_frames
    small = [np.ascontiguousarray(im[::2, ::2]) for im in images[:3]]
    with MeasureProcess() as mp:
        for i in range(2):
            mp.collect(mp.submit_update(mp.extract(small[i]), times[i], i))
        before = mp.submit_update(mp.extract(small[2]), times[2], 2)
        grown = mp.extract(images[3])  # a new, larger ring: its message sent now
        ring = mp.ring_name
        assert _in_dev_shm(ring)
        # answered for a request sent before the ring: kept; and measured from the old
        # ring, not lost with it
        assert mp.collect(before).reason is not Reason.BAD_FRAME
        assert _in_dev_shm(ring)
        sample = mp.collect(mp.submit_update(grown, times[3], 3))
        assert sample.frame == 3 and sample.reason is Reason.BAD_FRAME  # another size
        assert not _in_dev_shm(ring)  # attached: the name is gone
        pid = mp.pid
        after = mp.update(mp.extract(images[4]), times[4], 4)
        assert after.frame == 4 and mp.pid == pid  # the same child, measuring on

"""A bootstrapping pair beside the stream (rigd/measure/bootstrap_aside.py): the frames that
arrive meanwhile are answered at once, unmeasured, and the measurement goes on from them
with the motion the bootstrap found; a replay still measures every frame in turn."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from rigd.measure.bootstrap_aside import BootstrapAside
from rigd.measure.estimator import FrameFeatures, SlipEstimator
from rigd.measure.types import Reason, SlipSample
from rigd.runtime.measure_process import MeasureProcess

N_FRAMES = 120  # 1.2 s: the first pair also locates the contact (~0.2 s here, more on a busy host)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene(get_scenario("braking-ramp", duration_s=N_FRAMES / 100))


@pytest.fixture(scope="module")
def frames(scene: Scene) -> tuple[list[np.ndarray], list[int]]:
    n = min(N_FRAMES, scene.n_frames)
    return [scene.render(i) for i in range(n)], [round(scene.time_s(i) * 1e9) for i in range(n)]


def _paced(images: list[np.ndarray], times: list[int]) -> Iterator[tuple[np.ndarray, int]]:
    """The frames at the camera's pace (what arrives during a bootstrap depends on it)."""
    t0 = time.monotonic()
    for im, t in zip(images, times, strict=True):
        time.sleep(max(0.0, t0 + (t - times[0]) * 1e-9 - time.monotonic()))
        yield im, t


def _in_turn(images: list[np.ndarray], times: list[int]) -> list[SlipSample]:
    ref = SlipEstimator()
    return [ref.update(ref.extract(im), t, i)
            for i, (im, t) in enumerate(zip(images, times, strict=True))]


class _HeldBootstrap(SlipEstimator):
    """The real estimator, its bootstrapping update held until the test lets it go: which
    frames arrive during the bootstrap is then the test's choice, not the machine's speed."""

    def __init__(self, fail: bool = False) -> None:
        super().__init__()
        self.release = threading.Event()
        self.fail = fail
        self.bootstrap_threads: list[str] = []

    def update(self, features: FrameFeatures, t_ns: int, frame: int) -> SlipSample:
        if self.bootstraps_next(t_ns):
            self.bootstrap_threads.append(threading.current_thread().name)
            assert self.release.wait(20.0), "the bootstrap held the caller (not run aside)"
            if self.fail:
                raise RuntimeError("injected bootstrap failure")
        return super().update(features, t_ns, frame)


def _first_measured(samples: list[SlipSample]) -> int:
    """The index of the first sample after the bootstrap's (measured: its slip known)."""
    return next(i for i, s in enumerate(samples)
                if i > 0 and s.reason is not Reason.BOOTSTRAPPING)


def test_frames_during_the_bootstrap_are_answered_at_once_then_measured_from(
        scene: Scene, frames: tuple[list[np.ndarray], list[int]]) -> None:
    images, times = frames
    est = _HeldBootstrap()
    aside = BootstrapAside(est)
    feats = [est.extract(im) for im in images]
    got = [aside.update(feats[0], times[0], 0)]
    assert got[0].reason is Reason.STARTING
    # frame 1 bootstraps; it and the next two come back while the bootstrap is held
    got += [aside.update(feats[i], times[i], i) for i in (1, 2, 3)]
    assert est.bootstrap_threads == ["measure-bootstrap"]
    assert aside.running
    assert [s.reason for s in got[1:]] == [Reason.BOOTSTRAPPING] * 3
    assert not any(s.valid for s in got[1:]) and all(math.isnan(s.slip) for s in got[1:])
    assert [s.frame for s in got] == [0, 1, 2, 3] and [s.t_ns for s in got] == times[:4]
    assert aside.last_quality == {} and aside.last_debug is None  # the thread owns them
    aside.prepare_next()  # skipped while the bootstrap runs (it would race it)
    est.release.set()
    assert aside.wait(20.0) and not aside.running
    for i in range(4, len(images)):
        got.append(aside.update(feats[i], times[i], i))
        aside.prepare_next()
    # measured from frame 4 on, paired with frame 3 (kept), not with the bootstrap's frame 1
    # (RATE_UNKNOWN: no earlier rate yet to show how fast the slip's rate changes)
    assert got[4].reason is Reason.RATE_UNKNOWN and math.isfinite(got[4].slip)
    assert got[4].dt_s == pytest.approx((times[4] - times[3]) * 1e-9)
    assert aside.unmeasured == 3 and aside.bootstraps == 1
    later = got[6:]
    assert sum(s.valid for s in later) >= len(later) - 2
    for s in got[4:]:
        if s.valid:
            assert abs(s.slip - scene.truth(s.frame).slip) < 0.03, s


def test_in_turn_and_aside_agree_on_the_slip(
        scene: Scene, frames: tuple[list[np.ndarray], list[int]]) -> None:
    """Unheld, as the daemon runs it: whatever frames the bootstrap took, what is measured
    after it is the slip the in-turn estimator measures (other partners, the same scene)."""
    images, times = frames
    want = _in_turn(images, times)
    est = SlipEstimator()
    aside = BootstrapAside(est)
    got = []
    for i, (im, t) in enumerate(_paced(images, times)):
        got.append(aside.update(est.extract(im), t, i))
        aside.prepare_next()
    first = _first_measured(got)
    assert all(s.reason is Reason.BOOTSTRAPPING for s in got[1:first])
    both = [(a, b) for a, b in zip(want[first:], got[first:], strict=True) if a.valid and b.valid]
    assert len(both) >= len(images) - first - 4  # (the first one or two: RATE_UNKNOWN)
    diffs = [abs(a.slip - b.slip) for a, b in both]
    assert max(diffs) < 0.02, diffs


def test_an_invalid_sample_waits_for_the_bootstrap_and_starts_afresh(
        frames: tuple[list[np.ndarray], list[int]]) -> None:
    images, times = frames
    est = _HeldBootstrap()
    aside = BootstrapAside(est)
    aside.update(est.extract(images[0]), times[0], 0)
    assert aside.update(est.extract(images[1]), times[1], 1).reason is Reason.BOOTSTRAPPING
    threading.Timer(0.2, est.release.set).start()
    s = aside.invalid(times[2], 2, Reason.CAMERA_STALLED)  # waits for the bootstrap
    assert s.reason is Reason.CAMERA_STALLED and not aside.running
    assert aside.update(est.extract(images[3]), times[3], 3).reason is Reason.STARTING


def test_a_failed_bootstrap_is_logged_and_the_measurement_starts_afresh(
        frames: tuple[list[np.ndarray], list[int]], caplog: pytest.LogCaptureFixture) -> None:
    images, times = frames
    est = _HeldBootstrap(fail=True)
    aside = BootstrapAside(est)
    aside.update(est.extract(images[0]), times[0], 0)
    aside.update(est.extract(images[1]), times[1], 1)
    aside.update(est.extract(images[2]), times[2], 2)
    est.release.set()
    with caplog.at_level(logging.ERROR, logger="rigd.measure.bootstrap_aside"):
        assert aside.wait(20.0)
    assert "injected bootstrap failure" in caplog.text
    est.fail = False
    s = aside.update(est.extract(images[3]), times[3], 3)
    assert s.reason is Reason.STARTING and not s.valid  # frame 2 was not kept as a partner


def test_the_measurement_process_bootstraps_aside_only_when_asked(
        frames: tuple[list[np.ndarray], list[int]]) -> None:
    """Through the child: frame 1 bootstraps; asked to, the child answers it (and whatever
    arrives during it) unmeasured and measures the rest; not asked, every frame is
    measured in turn, as in the daemon's process."""
    images, times = frames
    want = _in_turn(images, times)
    for aside in (True, False):
        with MeasureProcess(bootstrap_aside=aside) as mp:
            got = [mp.update(mp.extract(im), t, i)
                   for i, (im, t) in enumerate(_paced(images, times))]
        reasons = [s.reason for s in got]
        if aside:
            assert reasons[0] is Reason.STARTING and reasons[1] is Reason.BOOTSTRAPPING
            first = _first_measured(got)
            assert set(reasons[1:first]) == {Reason.BOOTSTRAPPING}
            assert reasons[first] is Reason.RATE_UNKNOWN
            assert sum(s.valid for s in got[first:]) >= len(got) - first - 4
        else:
            assert Reason.BOOTSTRAPPING not in reasons
            assert [s.slip for s in got if s.valid] == [s.slip for s in want if s.valid]


def test_a_pair_that_locates_the_contact_is_a_bootstrap_too(
        frames: tuple[list[np.ndarray], list[int]]) -> None:
    """Locating the contact (two whole frames' SIFT) takes as long as a bootstrap: such a
    pair is run aside too, whatever the tracker; none once nothing is left to locate."""
    from rigd.measure.config import MeasureConfig

    images, times = frames
    for config, expected in ((MeasureConfig(tracker="sift"), True),
                             (MeasureConfig(tracker="sift", locate_attempts=0), False),
                             (MeasureConfig(), True)):
        est = SlipEstimator(config)
        est.update(est.extract(images[0]), times[0], 0)
        assert est.bootstraps_next(times[1]) is expected, config

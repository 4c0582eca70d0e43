"""Accuracy of the slip estimator on the synthetic scenes, against their ground truth.

Each scenario is rendered once per test session (module-scoped cache) and run through
`SlipEstimator` frame by frame, as the daemon and `rigd analyze` do. The figures asserted
are the ones reached (with a little margin for the platform's floating point), so a
regression fails; the README's accuracy table comes from the same runs.

Every scene: no valid sample more than 5 slip points off the truth. The braking ramp
carries the project's targets (RMS <= 0.5 points, >= 95 % valid), reached.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.kinematics import Profile
from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from rigd.measure.config import MeasureConfig
from rigd.measure.estimator import SlipEstimator
from rigd.measure.types import Reason
from rigd.measure.undistort import Calibration
from rigd.sim_accuracy import measure_scene, scene_lens

REPO = Path(__file__).resolve().parents[1]
MAX_VALID_ERROR = 0.05  # the honesty bound: 5 slip points


@dataclass(frozen=True)
class Run:
    n: int  # samples after the first frame
    valid: int
    errors: np.ndarray  # slip - truth over valid samples
    reasons: dict[str, int]
    slips_true: np.ndarray  # truth of the valid samples
    all_errors: np.ndarray  # slip - truth over every sample with a slip, valid or not

    @property
    def valid_fraction(self) -> float:
        return self.valid / self.n

    @property
    def rms_points(self) -> float:
        return 100.0 * float(np.sqrt(np.mean(self.errors**2))) if self.valid else math.nan

    @property
    def max_points(self) -> float:
        return 100.0 * float(np.max(np.abs(self.errors))) if self.valid else 0.0


_FRAMES: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]] = {}
_RUNS: dict[tuple[str, float, str, bool], Run] = {}  # the estimator is deterministic


@pytest.fixture(scope="module")
def frames() -> dict[tuple[str, float], tuple[Scene, list[np.ndarray]]]:
    """Rendered frames per (scenario, duration), shared by the tests of this module."""
    return _FRAMES


def _scene(cache: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]], name: str,
           duration_s: float) -> tuple[Scene, list[np.ndarray]]:
    key = (name, duration_s)
    if key not in cache:
        scene = Scene(get_scenario(name, duration_s=duration_s))
        cache[key] = (scene, [scene.render(i) for i in range(scene.n_frames)])
    return cache[key]


def _run(cache: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]], name: str,
         duration_s: float, config: MeasureConfig | None = None,
         calibration: Calibration | None = None) -> Run:
    run_key = (name, duration_s, repr(config), calibration is not None)
    if run_key in _RUNS:
        return _RUNS[run_key]
    scene, images = _scene(cache, name, duration_s)
    est = SlipEstimator(config or MeasureConfig(), calibration=calibration)
    errors: list[float] = []
    truths: list[float] = []
    all_errors: list[float] = []
    reasons: dict[str, int] = {}
    n = 0
    for i, image in enumerate(images):
        truth = scene.truth(i)
        sample = est.update(est.extract(image), round(truth.t_s * 1e9), i)
        if sample.reason is Reason.STARTING:
            continue
        n += 1
        reasons[sample.reason.name] = reasons.get(sample.reason.name, 0) + 1
        if math.isfinite(sample.slip):
            all_errors.append(sample.slip - truth.slip)
        if sample.valid:
            assert math.isfinite(sample.slip)
            errors.append(sample.slip - truth.slip)
            truths.append(truth.slip)
        else:
            assert sample.reason is not Reason.OK
    run = Run(n, len(errors), np.asarray(errors), reasons, np.asarray(truths),
              np.asarray(all_errors))
    print(f"\n{name} ({duration_s} s, {(config or MeasureConfig()).tracker}): valid "
          f"{run.valid}/{run.n}, RMS {run.rms_points:.2f}, max {run.max_points:.2f} points, "
          f"reasons {run.reasons}")
    _RUNS[run_key] = run
    return run


def _scene_lens(name: str) -> Calibration:
    """The scene's own lens as a calibration (what a perfect checkerboard calibration of
    that camera gives)."""
    return scene_lens(Scene(get_scenario(name, duration_s=0.02)))


# -- per scenario: (duration s, calibration, min valid fraction, max RMS points) ------------
# Durations keep the file within ~3 minutes on the shared 2-core machine; braking-ramp and
# lockup run in full (the ramp to -30 %, the lock and the backwards-turning wheel).
CASES = {
    "constant": (0.6, None, 0.97, 0.6),
    "braking-ramp": (4.0, None, 0.98, 0.5),  # the project's targets: RMS 0.5, 95 % valid
    "lockup": (3.0, None, 0.98, 0.55),
    "slow-drive": (1.5, None, 0.97, 0.65),
    "fast-blur": (1.2, "scene", 0.97, 0.75),
    "distorted": (1.2, "file", 0.97, 0.65),
    "sine-slip": (1.5, None, 0.98, 0.65),
}


def _calibration(kind: str | None, name: str) -> Calibration | None:
    if kind == "file":
        return Calibration.load(REPO / "configs" / "calibration-example.json")
    if kind == "scene":
        return _scene_lens(name)
    return None


@pytest.mark.parametrize("name", list(CASES))
def test_scenario_accuracy(frames: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]],
                           name: str) -> None:
    duration, cal, min_valid, max_rms = CASES[name]
    run = _run(frames, name, duration, calibration=_calibration(cal, name))
    assert run.valid >= min_valid * (run.n - 2)  # (the run's first two pairs: RATE_UNKNOWN)
    assert run.rms_points <= max_rms
    # honesty: no valid sample more than 5 points off, in any scene
    assert run.max_points <= 100 * MAX_VALID_ERROR


def test_lockup_reports_the_locked_and_backwards_wheel(
        frames: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]]) -> None:
    run = _run(frames, "lockup", CASES["lockup"][0])
    locked = run.slips_true <= -0.99
    backwards = run.slips_true < -1.02
    # the lock and the backwards-turning wheel are measured, not just flagged
    assert locked.sum() >= 30 and backwards.sum() >= 20
    assert np.all(np.abs(run.errors[backwards]) < 0.03)


def test_braking_ramp_covers_the_ramp(
        frames: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]]) -> None:
    run = _run(frames, "braking-ramp", CASES["braking-ramp"][0])
    # valid samples along the whole ramp, down to -30 %
    assert run.slips_true.min() <= -0.29
    assert (run.slips_true < -0.2).sum() >= 100


def test_distorted_lens_needs_its_calibration(
        frames: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]]) -> None:
    """Without undistortion the surfaces' motions are no homographies: the estimator is
    clearly less accurate than with the lens's calibration (what the calibration is for),
    and what it calls valid stays within the honesty bound."""
    duration, cal, _, _ = CASES["distorted"]
    calibrated = _run(frames, "distorted", duration, calibration=_calibration(cal, "distorted"))
    run = _run(frames, "distorted", duration)
    assert run.rms_points > 2.0 * calibrated.rms_points  # 1.88 against 0.5 points measured
    assert run.max_points <= 100 * MAX_VALID_ERROR


def test_sift_tracker(frames: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]]) -> None:
    """The paper's SIFT tracker on the braking ramp's first second."""
    run = _run(frames, "braking-ramp", 1.0, config=MeasureConfig(tracker="sift"))
    assert run.valid_fraction >= SIFT_MIN_VALID
    if run.valid:
        assert run.max_points <= 100 * MAX_VALID_ERROR
        assert run.rms_points <= SIFT_MAX_RMS


def test_paper_variant_is_honest(
        frames: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]]) -> None:
    """The paper's choices (midpoint contact, velocity lines, global-centroid clustering)
    stay selectable; they are less accurate (on the ramp's first second samples 10-30
    points off), and flagged so: what they call valid is within bounds."""
    cfg = MeasureConfig(contact_method="midpoint", velocity_method="line", cluster_linkage_k=0)
    run = _run(frames, "braking-ramp", 1.0, config=cfg)
    assert np.max(np.abs(run.all_errors)) > 2 * MAX_VALID_ERROR  # the flagging is exercised
    assert run.max_points <= 100 * MAX_VALID_ERROR


SIFT_MIN_VALID = 0.3  # SIFT finds few distinct tyre points: often too few for its motion
SIFT_MAX_RMS = 2.0


@pytest.mark.parametrize("overrides", [
    {"side": -1},  # outboard camera: mirrored view, the road moves towards -x
    {"height_m": 0.25, "lateral_m": 0.7, "yaw_deg": -8.0, "roll_deg": 1.5},  # other mount
], ids=["outboard", "other-mount"])
def test_other_camera_placements(overrides: dict[str, float]) -> None:
    """Placements the defaults were not developed on: still honest, still accurate."""
    scene = Scene(get_scenario("braking-ramp", duration_s=1.2, **overrides))
    est = SlipEstimator()
    errors = []
    for i in range(scene.n_frames):
        truth = scene.truth(i)
        sample = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        if sample.valid:
            errors.append(sample.slip - truth.slip)
    e = np.asarray(errors)
    print(f"\nbraking-ramp {overrides}: valid {e.size}/{scene.n_frames - 1}, RMS "
          f"{100 * np.sqrt(np.mean(e**2)):.2f}, max {100 * np.abs(e).max():.2f} points")
    assert e.size >= 0.5 * (scene.n_frames - 1)
    assert np.abs(e).max() <= MAX_VALID_ERROR
    assert 100 * np.sqrt(np.mean(e**2)) <= 0.7


def test_corrupt_frames_are_never_valid_and_the_estimator_recovers() -> None:
    scene = Scene(get_scenario("braking-ramp", duration_s=0.6))
    est = SlipEstimator()
    rng = np.random.default_rng(0)
    corrupt = set(range(20, 25)) | set(range(30, 33)) | {40, 41}
    recovered = 0
    for i in range(scene.n_frames):
        image = scene.render(i)
        if 20 <= i < 25:
            image = np.zeros_like(image)  # black frames
        elif 30 <= i < 33:
            image = rng.integers(0, 255, image.shape, dtype=np.uint8)  # noise
        elif i in (40, 41):
            image = np.full_like(image, 255)  # saturated
        truth = scene.truth(i)
        sample = est.update(est.extract(image), round(truth.t_s * 1e9), i)
        if i in corrupt or i - 1 in corrupt:  # the corrupt frame or its partner
            assert not sample.valid
        elif sample.valid:
            assert abs(sample.slip - truth.slip) <= MAX_VALID_ERROR
            recovered += i > 42
    assert recovered >= 10


def test_dropped_frames_are_bridged_by_real_timestamps(
        frames: dict[tuple[str, float], tuple[Scene, list[np.ndarray]]]) -> None:
    """Half the frames dropped at random (as the daemon's queue does when it falls behind):
    pairs span 2-5 frame intervals, measured over the true time between their frames."""
    scene, images = _scene(frames, "braking-ramp", 4.0)
    rng = np.random.default_rng(7)
    keep = [i for i in range(len(images)) if i < 3 or rng.random() > 0.5]
    est = SlipEstimator(MeasureConfig())
    errors: list[float] = []
    long_valid = 0
    n = 0
    for i in keep:
        truth = scene.truth(i)
        sample = est.update(est.extract(images[i]), round(truth.t_s * 1e9), i)
        if sample.reason is Reason.STARTING:
            continue
        n += 1
        if sample.valid:
            errors.append(sample.slip - truth.slip)
            long_valid += sample.dt_s > 0.015
    e = np.asarray(errors)
    assert len(e) >= 0.85 * n
    assert long_valid >= 0.3 * n  # the bridged pairs are measured, not just skipped
    assert 100 * float(np.sqrt(np.mean(e**2))) <= 0.6
    assert 100 * float(np.max(np.abs(e))) <= 100 * MAX_VALID_ERROR


@pytest.mark.parametrize("seed", [3, 7, 11, 18, 31, 34])
def test_random_scenes_are_honest(seed: int) -> None:
    """Scenes drawn at random within the rig's envelope (lens, placement, speed, slip
    profile, textures, exposure, compression; drivers/sim/scenarios.py "random"), measured
    with their own lens as calibration: no valid sample more than 5 points off, at least half
    valid. Seeds 7, 11, 31 and 34 are recorded failures: a dip of the edge beside the contact
    patch took the contact column 100 px off (valid samples 8.5 and 5.5 points off); a
    wheel locking faster than the prediction left a "tyre" cluster on the road (valid
    samples of no slip at -100 %); and (31, fast and blurred) the corners of the static
    contact shadow passed for a locked tyre (valid samples 80 points off)."""
    result = measure_scene(Scene(get_scenario("random", seed=seed)))
    e = np.abs(result.errors)
    n = result.n
    print(f"\nrandom seed {seed}: valid {e.size}/{n}, RMS {100 * np.sqrt(np.mean(e**2)):.2f},"
          f" max {100 * e.max():.2f} points")
    assert e.size >= 0.5 * n  # 59-100 % measured
    assert e.max() <= MAX_VALID_ERROR
    assert np.sqrt(np.mean(e**2)) <= 0.012  # RMS 1.2 points (0.5-1.0 measured)


@pytest.mark.parametrize("seed", [10, 16])
def test_a_tyre_with_few_sift_matches_bootstraps_at_once(seed: int) -> None:
    """Random scenes whose tyre gives SIFT only a dozen matches at the start (fast, blurred
    or compressed): the motion those matches agree on predicts the tracking of all the
    tyre's corners, so the first pair measures. Recorded failure: SIFT's matches alone stood
    for the tyre, and the first 40 (seed 16) and 85 (seed 10) frames were invalid."""
    scene = Scene(get_scenario("random", seed=seed))
    est = SlipEstimator(calibration=scene_lens(scene))
    valid: list[int] = []
    measured: list[int] = []
    errors: list[float] = []
    for i in range(scene.n_frames):
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        if s.reason in (Reason.OK, Reason.RATE_UNKNOWN):
            measured.append(i)
        if s.valid:
            valid.append(i)
            errors.append(abs(s.slip - truth.slip))
    # the first pair (frames 0-1) or the next measures (sent RATE_UNKNOWN, as a run's
    # first pairs are: no rate yet to carry its slip to its frame); valid two pairs on
    assert measured and measured[0] <= 2 and valid and valid[0] <= measured[0] + 2
    assert len(valid) >= 0.95 * (scene.n_frames - 1)
    assert max(errors) <= MAX_VALID_ERROR


def test_a_tilted_contact_line_gives_the_column_below_the_hub() -> None:
    """A random scene (seed 52: yaw 8.5 deg, roll -2.1 deg) whose contact line is tilted in
    the image: its lowest blocks lie 80 px beside the point below the hub, where the
    tyre's and the road's velocities are parallel. The root is then found along the
    measured edge. Recorded failure: the column stayed at the lowest blocks, and every
    sample was flagged INCONSISTENT for its uncertainty (its error was 3-4 points)."""
    scene = Scene(get_scenario("random", seed=52))
    est = SlipEstimator(calibration=scene_lens(scene))
    valid, column_errors = 0, []
    for i in range(scene.n_frames):
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        if s.valid:
            valid += 1
            assert abs(s.slip - truth.slip) <= 0.02
            assert est.contact_x_px is not None
            column_errors.append(abs(est.contact_x_px - truth.contact_x_px))
    assert valid >= 0.95 * (scene.n_frames - 1)
    assert float(np.median(column_errors)) <= 5.0


def test_a_fast_pass_through_a_wide_lens_bootstraps() -> None:
    """A random scene at the top of the envelope (seed 100: 14.8 m/s, fx 309 px, the road
    81 px a frame at the contact and more below): the first pair's motions (a shear from
    phase correlation, SIFT's matches) are coarse there, and the warped frame is tracked
    with a pyramid. Recorded failure: one level after the warp lost the road's points, and
    no sample of the run was measured (NO_ROAD_PLANE every pair)."""
    result = measure_scene(Scene(get_scenario("random", seed=100)))
    e = np.abs(result.errors)
    assert e.size >= 0.9 * result.n  # (every pair after the first frame's STARTING)
    assert e.max() <= MAX_VALID_ERROR


def test_a_dark_tyre_beside_a_rich_road_keeps_its_corners() -> None:
    """A random scene (seed 153: 10.5 m/s, the camera yawed 9 degrees, the contact 84 px
    left of the image's centre, a dark tyre on coarse stones): corners are ranked above and
    below the contact row apart. Recorded failure: ranked over the whole window, the road's
    corners took the quota (102 of 114 tracked points), the tyre's cluster had 1-10 points
    and four pairs in five were TOO_FEW_TYRE (19.6 % valid)."""
    result = measure_scene(Scene(get_scenario("random", seed=153)))
    e = np.abs(result.errors)
    assert e.size >= 0.9 * result.n  # (every pair after the first frame's STARTING)
    assert e.max() <= MAX_VALID_ERROR


@pytest.mark.parametrize(("seed", "px_per_frame", "sift_too"),
                         [(100, None, True), (11, 150.0, False)])
def test_the_first_pairs_road_motion_at_speed_is_found_by_blocks_or_sift(
        seed: int, px_per_frame: float | None, sift_too: bool) -> None:
    """The first pair's road motion where phase correlation of strips finds too little
    overlap: the road's blocks matched by correlation (`road_block_motion`), or else its
    SIFT matches (`road_sift_motion`), give the road's shift at the contact within 10 %
    in each of the first 11 pairs. Seed 100: 14.8 m/s through a wide lens, 81 px a frame
    (recorded failure: with no fallback, no pair found the road for the first 48 frames).
    Seed 11 scaled to 150 px a frame at 15 m/s (a longer lens, the camera yawed 7 deg):
    the SIFT fallback (then searching +-8 rows) found too few matches of its many alike
    stones to pass Lowe's ratio test: 0 of 200 samples valid."""
    import cv2

    from drivers.sim.scenarios import at_road_displacement
    from rigd.measure.bootstrap import road_block_motion, road_sift_motion
    from rigd.measure.homography import transfer

    cfg = get_scenario("random", seed=seed)
    if px_per_frame is not None:
        cfg = at_road_displacement(cfg, px_per_frame)
    scene = Scene(cfg)
    est = SlipEstimator(calibration=scene_lens(scene))
    images = [est.extract(scene.render(i)).image for i in range(12)]
    sift = cv2.SIFT_create(nfeatures=1500)
    for i in range(len(images) - 1):
        truth = scene.truth(i + 1)
        cy = truth.contact_y_px
        want_px = truth.v_road_contact_px_s * (truth.t_s - scene.truth(i).t_s)
        at = np.array([[truth.contact_x_px, cy]])
        found = [road_block_motion(images[i], images[i + 1], (int(cy), int(cy) + 102), 0.35)]
        if sift_too:
            found.append(road_sift_motion(sift, images[i], images[i + 1],
                                          (110, int(cy), 530, int(cy) + 102), 0.75, 0.35))
        for road_h in found:
            assert road_h is not None
            shift_px = float((transfer(road_h, at) - at)[0, 0])
            assert abs(shift_px - want_px) <= 0.1 * abs(want_px)


@pytest.mark.parametrize("seed", [11, 14])
def test_a_road_moving_150_px_a_frame_is_measured(seed: int) -> None:
    """The envelope's fast end: random scenes scaled to 150 px a frame at the contact
    (15 m/s, a longer lens). Recorded failure: seeds 11 and 14 were never valid
    (NO_ROAD_PLANE: no first-pair road motion, above); now the first pair's blocks."""
    from drivers.sim.scenarios import at_road_displacement

    scene = Scene(at_road_displacement(get_scenario("random", seed=seed), 150.0))
    result = measure_scene(scene)
    e = np.abs(result.errors)
    assert e.size >= 0.9 * result.n
    assert e.max() <= MAX_VALID_ERROR


def test_a_blurred_sidewall_turning_29_degrees_a_frame_is_bootstrapped_at_once() -> None:
    """Seed 10 at 150 px a frame (the tyre turning 29 degrees a frame, 7 px of motion
    blur, a plain sidewall near the tread): SIFT matched 0-5 points in the window's rows,
    too few to agree on a motion. Recorded failure: TOO_FEW_TYRE for the first 42 frames;
    now the sidewall higher up (lettering, rim) predicts the tyre from the first pair."""
    from drivers.sim.scenarios import at_road_displacement

    scene = Scene(at_road_displacement(get_scenario("random", seed=10), 150.0))
    n = 20
    _, e = _first_frames(scene, n)
    assert e.size >= 15  # of the 19 pairs
    assert e.max() <= MAX_VALID_ERROR


def test_a_blurred_plain_sidewall_at_200_px_a_frame_is_measured_higher_up() -> None:
    """Seed 10 at 200 px a frame (15 m/s, 10 px of motion blur at the tread, a plain
    sidewall near it): 70-80 % of the window's tyre corners failed the forward-backward
    check, 8-15 tyre inliers where a homography needs 16. Recorded failure: 2 of the first
    59 pairs valid (TOO_FEW_TYRE); now a thin tyre's keypoints are also taken higher up
    the sidewall, where it blurs less."""
    from drivers.sim.scenarios import at_road_displacement

    scene = Scene(at_road_displacement(get_scenario("random", seed=10), 200.0))
    n = 60
    _, e = _first_frames(scene, n)
    assert e.size >= 0.6 * (n - 1)
    assert e.max() <= MAX_VALID_ERROR


def test_a_road_leaving_the_image_a_frame_does_not_misplace_the_contact() -> None:
    """Seed 34 at 200 px a frame (15 m/s; the near road moves 280 px, the tyre turns 27
    degrees a frame): the dense search compared blocks whose road prediction fell beyond
    the image's side with the warp's replicated border. Recorded failure: the first pair
    located the chord 137 px below the contact, on the road, and no pair of the run was
    valid (TOO_FEW_TYRE); those blocks now carry no evidence."""
    from drivers.sim.scenarios import at_road_displacement

    scene = Scene(at_road_displacement(get_scenario("random", seed=34), 200.0))
    n = 30
    est, e = _first_frames(scene, n)
    assert est.contact is not None
    assert abs(est.contact.y_px - scene.truth(n - 1).contact_y_px) < 5.0
    assert e.size >= 0.8 * (n - 1)
    assert e.max() <= MAX_VALID_ERROR


def test_a_locked_wheel_at_speed_is_valid_though_its_contact_row_wanders() -> None:
    """Seed 12 at 200 px a frame brakes to a locked wheel (slip -1) from frame ~80: a still
    tyre on a road moving 200 px a frame, where the contact row is hard to pin down (its
    estimate jumps 20-30 px a pair) and does not matter (the slip is -1 on every row).
    Recorded failure: every other pair of the lock INCONSISTENT (the row's innovation over
    its limit), though within 0.01 points; now the limit holds only where the row changes
    the slip."""
    from drivers.sim.scenarios import at_road_displacement

    scene = Scene(at_road_displacement(get_scenario("random", seed=12), 200.0))
    n = 110
    assert scene.truth(85).slip == pytest.approx(-1.0, abs=1e-3)  # locked by then
    _, e = _first_frames(scene, n)
    assert e.size >= 0.97 * (n - 1)
    assert e.max() <= MAX_VALID_ERROR


def test_a_sidewall_turning_29_degrees_a_frame_through_a_long_lens_keeps_its_points() -> None:
    """Seed 21 at 200 px a frame (15 m/s, a 915 px lens): the sidewall's points beside the
    contact move over half as much vertically as horizontally. Recorded failure: step 3
    took 40 % of the matches for mismatches (allowing a vertical motion of a third of the
    horizontal), TOO_FEW_TYRE for two pairs in three; now judged against the motion
    predicted for each point's surface."""
    from drivers.sim.scenarios import at_road_displacement

    scene = Scene(at_road_displacement(get_scenario("random", seed=21), 200.0))
    n = 60
    _, e = _first_frames(scene, n)
    assert e.size >= 0.9 * (n - 1)
    assert e.max() <= MAX_VALID_ERROR


def test_a_slowly_turning_sidewall_keeps_its_matches_near_the_hubs_vertical() -> None:
    """Seed 206 (2.2 m/s, the tyre turning 4 degrees a frame): step 3's cone about the
    horizontal keeps the tyre's matches near the hub's vertical, where one plane's motion
    fits the sidewall best. Recorded failure of judging every pair's matches against the
    predicted motion (as the fast-turning tyre above needs): the far ones joined the fit,
    the tyre's inliers swung between 40 and 140 and 9 of the first 59 pairs were
    INCONSISTENT."""
    scene = Scene(get_scenario("random", seed=206))
    n = 60
    _, e = _first_frames(scene, n)
    assert e.size >= 0.93 * (n - 1)  # all but the two start pairs (RATE_UNKNOWN)
    assert e.max() <= MAX_VALID_ERROR


def test_a_larger_sensor_is_measured_as_a_vga_one() -> None:
    """Seed 2 through a 1280 x 960 sensor (the same field of view, twice the px a metre).
    Recorded failure: its windows (fixed in px) got a quarter of a VGA frame's corners,
    TOO_FEW_TYRE from the second pair on (3 of seeds 1-6 1-32 % valid); now 96-99 %."""
    scene = Scene(get_scenario("random", seed=2, width_px=1280, height_px=960))
    n = 40
    _, e = _first_frames(scene, n)
    assert e.size >= 0.9 * (n - 1)
    assert e.max() <= MAX_VALID_ERROR


def test_a_plain_sidewalls_outline_is_not_taken_for_the_tyre() -> None:
    """Seed 4 with a plain sidewall (no lettering, a tenth of the dust: outside the drawn
    textures). The bootstrap's SIFT prediction of the tyre's turn was the road's shift
    (the road beside the tyre in the region's rows won its consensus: 0.07 degrees for
    7.1), the sidewall's few corners near the contact went with the road, and the corners
    of the tyre's outline (its tread seen edge-on, sliding along the silhouette at a
    quarter of the turn) were taken for the tyre. Recorded failure: every valid sample
    64-72 points off (slip -0.7 for -0.06), with standard errors under a point. Now the
    prediction leaves out the matches the road's first motion explains. Later (frame 47)
    the tyre's few weakly textured corners near the contact erred by half a pixel
    together, under the crisp ones of the rim's edge that set the RMS: recorded failure,
    6.4 points off with a parametric standard error of 0.8; the sandwich standard error
    (each point's own residual) flags it."""
    cfg = get_scenario("random", seed=4)
    cfg = dataclasses.replace(cfg, texture=dataclasses.replace(
        cfg.texture, tyre_lettering=0.0, tyre_dust=0.1))
    n = 60
    _, e = _first_frames(Scene(cfg), n)
    assert e.size >= 0.9 * (n - 1) - 2  # (the run's first two pairs: RATE_UNKNOWN)
    assert e.max() <= MAX_VALID_ERROR


def test_a_pair_behind_a_fast_changing_slip_is_carried_to_its_frame() -> None:
    """Seed 120 (0.6 m/s, so pairs three frames long; the slip ramps from -45 to -87 % in
    0.35 s): a pair's slip is its interval's mean, 15 ms behind the later frame it is sent
    for; it is carried forward by the slip's rate over the last valid pairs. Recorded
    failure: with more tyre corners (ranked apart) the standard errors shrank below the
    limit, and samples 5.4-6.0 points off (1.8 of it the lag) went out valid."""
    result = measure_scene(Scene(get_scenario("random", seed=120)))
    e = np.abs(result.errors)
    assert e.size >= 0.8 * result.n
    assert e.max() <= MAX_VALID_ERROR


def _with_slip(seed: int, slip: Profile) -> Scene:
    """Seed's scene with its slip following `slip`."""
    cfg = get_scenario("random", seed=seed)
    return Scene(dataclasses.replace(cfg, kinematics=dataclasses.replace(cfg.kinematics,
                                                                         slip=slip)))


def _cycling(seed: int, freq_hz: float, amplitude: float, mean: float) -> Scene:
    """Seed's scene with its slip cycling as under an ABS-like controller."""
    return _with_slip(seed, Profile(((0.0, mean),), sine_amplitude=amplitude,
                                    sine_freq_hz=freq_hz))


def test_a_slip_cycling_at_8_hz_is_carried_to_its_frame_by_the_rate_of_now() -> None:
    """Seed 12 (10.9 m/s, pairs one frame long) with the slip cycling at 8 Hz by +-0.15
    about -0.2 (up to 7.5 slip per second: half a 10 ms pair is 3.7 points). Recorded
    failure: the rate came from a line over the last 100 ms, the rate of 50 ms ago, and
    carried the pairs' means the wrong way at every turn: RMS 3.5, max 5.3 points, every
    sample valid. The ICI rule takes the short lines there."""
    scene = _cycling(12, 8.0, 0.15, -0.2)
    n = 120
    _, e = _first_frames(scene, n)
    assert e.size >= 0.95 * (n - 1)
    assert _rms(e) < 0.015
    assert e.max() <= MAX_VALID_ERROR


def test_a_slip_cycling_faster_than_long_pairs_resolve_is_flagged() -> None:
    """Seed 1 at 0.79 m/s (pairs three frames long, 30 ms) with the slip cycling at 8 Hz by
    +-0.15: a line cannot carry a pair's mean over 15 ms of such a cycle. Recorded
    failures: RMS 10, max 16 slip points, all valid; then, with the curvature's part of
    the lag's error only where the rate's change was beyond its noise, the run's first
    pairs (frames 2, 4, 5: 5.2, 6.6 and 10.7 points off), sent before the rate, or how
    fast it changes, was known. Those are RATE_UNKNOWN now, and a rate too noisy to show
    the curve leaves it unknown (its error joins the sample's): none is valid."""
    scene = _cycling(1, 8.0, 0.15, -0.2)
    est = SlipEstimator(calibration=scene_lens(scene))
    n, valid, wrong = 80, 0, []
    for i in range(n):
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        if s.valid:
            valid += 1
            if abs(s.slip - truth.slip) > MAX_VALID_ERROR:
                wrong.append(i)
    assert valid <= 0.1 * (n - 1)
    assert wrong == []


def test_a_slip_that_stops_turning_is_not_carried_past_where_it_stopped() -> None:
    """Seed 1 (0.79 m/s, pairs 30 ms long) locking in 0.15 s and released as fast (6 slip
    a second): the pairs ending just after the wheel locked, or the release ended, were
    carried 9 points on by the rate of before, which had stopped (recorded failure: 4.8
    and 5.5 points off, valid). A falling slip is not carried past the lock (-1), and a
    sample more than max_slip_carry (4 points) of which is forecast is not valid. (The
    onsets stay hard: a 30 ms pair cannot see a turn in its last 10 ms.)"""
    scene = _with_slip(1, Profile(((0.0, -0.05), (0.6, -0.05), (0.75, -1.0), (1.2, -1.0),
                                   (1.35, -0.1))))
    est = SlipEstimator(calibration=scene_lens(scene))
    n, valid, after_stop = 140, 0, []
    for i in range(n):
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        valid += s.valid
        if s.valid and any(0.0 < truth.t_s - end <= 0.05 for end in (0.75, 1.35)):
            after_stop.append(abs(s.slip - truth.slip))
    print(f"\nvalid {valid}/{n - 1}; within 50 ms of the turns' ends {len(after_stop)}, "
          f"errors {[round(100 * e, 2) for e in after_stop]} points")
    assert all(e <= 0.03 for e in after_stop)
    assert valid >= 0.6 * (n - 1)  # the rest of the run is measured


def test_a_runs_first_pairs_wait_for_the_slips_rate() -> None:
    """A pair's slip is its interval's mean; carried to its later frame by the slip's rate
    over the last pairs. The run's first pair has no rate to go by, the second no earlier
    rate to show how fast the rate changes: both go out RATE_UNKNOWN (not valid); from the
    third the slip is measured (seed 12, 10.9 m/s, a steady braking ramp). And after a
    gap longer than the rate's window (200 ms) the run starts again, the surfaces' motions
    and the row's rate bootstrapped afresh. Recorded failure: they were carried over the
    gap, and the 4 pairs after it were TOO_FEW_TYRE (the row 4 px off, the tyre's motion
    stale) before a bootstrap recovered."""
    scene = Scene(get_scenario("random", seed=12))
    est = SlipEstimator(calibration=scene_lens(scene))
    frames = [*range(12), *range(40, 52)]  # 280 ms unseen between frames 11 and 40
    reasons = []
    for i in frames:
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        reasons.append(s.reason)
        if s.valid:
            assert abs(s.slip - truth.slip) <= MAX_VALID_ERROR
    assert reasons[:3] == [Reason.STARTING, Reason.RATE_UNKNOWN, Reason.RATE_UNKNOWN]
    assert reasons[3:12].count(Reason.OK) >= 8
    resumed = reasons[12:]
    assert resumed[:3] == [Reason.FRAME_GAP, Reason.RATE_UNKNOWN, Reason.RATE_UNKNOWN], resumed
    assert resumed[3:].count(Reason.OK) >= 8, resumed


def _rms(values: list[float] | np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def test_a_bouncing_wheel_is_measured_at_the_row_of_the_pairs_middle() -> None:
    """Seed 89 (1.17 m/s, pairs two frames long; the rig bounces 5.7 mm at 4.8 Hz, so the
    contact row moves by +-6 px, up to 2 px a frame): the velocities, the interval's means,
    are taken at the row of the interval's middle, the dense search's row moved at the rate
    the road's image motion across the contact line shows, and each pair starts from the
    row carried to its first frame. Recorded failure: the row of the pair's first frame
    (and eq. 7's lag behind it): errors of +-2.5 points in phase with the bounce, RMS 1.22,
    max 4.51 points."""
    scene = Scene(get_scenario("random", seed=89))
    est = SlipEstimator(calibration=scene_lens(scene))
    errors: list[float] = []
    rate_errors: list[float] = []
    true_rates: list[float] = []
    for i in range(scene.n_frames):
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        if not s.valid:
            continue
        errors.append(s.slip - truth.slip)
        assert est.contact is not None
        if est.contact.rate_px_s is not None:
            first = scene.truth(i - round(s.dt_s * scene.fps))
            true_rate = (truth.contact_y_px - first.contact_y_px) / s.dt_s
            rate_errors.append(est.contact.rate_px_s - true_rate)
            true_rates.append(true_rate)
    e = np.abs(errors)
    print(f"\nseed 89: valid {e.size}, RMS {100 * _rms(e):.2f}, max {100 * e.max():.2f} points;"
          f" row rate error {_rms(rate_errors):.0f} of {_rms(true_rates):.0f} px/s RMS")
    assert len(rate_errors) >= 0.8 * (scene.n_frames - 1)
    assert _rms(rate_errors) <= 0.3 * _rms(true_rates)  # 14 of 88 px/s measured
    assert e.size >= 0.9 * (scene.n_frames - 1)
    assert _rms(e) <= 0.011 and e.max() <= 0.035  # 0.95 and 2.87 points measured


def test_an_oscillating_slip_at_low_speed_is_carried_by_a_recent_rate() -> None:
    """Seed 222 (0.73 m/s, pairs three or four frames long; the slip oscillates by 9 points
    at 2.5 Hz): a pair's slip, its interval's mean, is carried to its later frame by the
    slip's rate over the last three intervals' pairs (at least 100 ms). Recorded failure:
    the rate over a fixed 200 ms, half the period, was late or not significant, and a
    valid sample was 5.06 points off (RMS 2.22)."""
    result = measure_scene(Scene(get_scenario("random", seed=222)))
    e = np.abs(result.errors)
    print(f"\nseed 222: valid {e.size}/{result.n}, RMS {100 * _rms(e):.2f},"
          f" max {100 * e.max():.2f} points")
    assert e.size >= 0.95 * result.n
    assert e.max() <= 0.045  # 3.91 points measured
    assert _rms(e) <= 0.02  # 1.70


def test_the_tyre_edge_is_measured_on_the_tyre_that_stays_above_the_road() -> None:
    """Seed 175 (5 m/s, 21 px a frame): the tyre's speed at the contact, its homography's
    corrected by the rows just above the edge, counts only the pixels still above the
    contact row in the later frame. The chord ahead of the contact turns down into the
    patch, where the road hides it; compared with that road, those pixels pulled the
    correction towards the road's motion. Recorded failure: the tyre's speed +2.7 % off
    (std 1.2 %), the slip 2.2 points RMS, 77 % valid."""
    scene = Scene(get_scenario("random", seed=175))
    est = SlipEstimator(calibration=scene_lens(scene))
    speed_errors: list[float] = []
    errors: list[float] = []
    n = 120
    for i in range(n):
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        if math.isfinite(s.v_tyre_px_s) and i > 0:
            speed_errors.append(s.v_tyre_px_s / truth.v_tyre_contact_px_s - 1.0)
        if s.valid:
            errors.append(s.slip - truth.slip)
    d = np.array(speed_errors)
    e = np.abs(errors)
    print(f"\nseed 175: tyre speed {100 * d.mean():+.2f} % (std {100 * d.std():.2f}); valid "
          f"{e.size}/{n - 1}, RMS {100 * _rms(e):.2f}, max {100 * e.max():.2f} points")
    assert d.size >= 0.95 * (n - 1)
    assert abs(d.mean()) <= 0.005 and d.std() <= 0.008
    assert e.size >= 0.9 * (n - 1)
    assert _rms(e) <= 0.01


def test_a_strongly_bulged_sidewall_is_corrected_by_the_averaged_edge_rows() -> None:
    """Seed 5 with a 22 mm bulge (the random scenes draw 10 mm): the sidewall's homography
    is 1.7 % off at the contact, and one pair's edge-row correction of it scatters by 0.8 %
    of the speed. Averaged over the pairs (a fraction of the speed: geometry, slow), the
    correction keeps the samples valid. Recorded failure: per pair, 88 % valid (its own
    scatter flagged the rest), RMS 0.90 points."""
    cfg = get_scenario("random", seed=5)
    cfg = dataclasses.replace(cfg, tyre=dataclasses.replace(cfg.tyre, bulge_m=0.022))
    result = measure_scene(Scene(cfg))
    e = np.abs(result.errors)
    print(f"\nseed 5, bulge 22 mm: valid {e.size}/{result.n}, RMS {100 * _rms(e):.2f},"
          f" max {100 * e.max():.2f} points")
    assert e.size >= 0.97 * result.n  # 99.5 % measured
    assert _rms(e) <= 0.011 and e.max() <= 0.03  # 0.90 and 2.26 points measured


def _first_frames(scene: Scene, n: int) -> tuple[SlipEstimator, np.ndarray]:
    """The estimator after the first n frames of `scene`, and its valid samples' |error|."""
    est = SlipEstimator(calibration=scene_lens(scene))
    errors: list[float] = []
    for i in range(n):
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        if s.valid:
            errors.append(s.slip - truth.slip)
    return est, np.abs(errors)


def _located_and_measured(scene: Scene, min_valid: float, max_rms: float | None = None,
                          n: int = 100) -> None:
    """The first `n` frames of `scene`: the contact located within 4 px of the truth, at
    least `min_valid` of the samples valid (and their RMS error at most `max_rms`), none
    past the honesty bound."""
    est, e = _first_frames(scene, n)
    assert est.located is not None
    truth_y = scene.truth(0).contact_y_px  # (undistorted, a few tenths from it mid-image)
    print(f"\nlocated at row {est.located.y_px:.1f} (truth {truth_y:.1f}, road shift "
          f"{est.located.road_shift_px:.1f} px), valid {e.size}/{n - 1}, "
          f"RMS {100 * _rms(e):.2f}, max {100 * e.max():.2f} points")
    assert est.located.y_px == pytest.approx(truth_y, abs=4.0)
    assert e.size >= min_valid * (n - 1)
    if max_rms is not None:
        assert _rms(e) <= max_rms
    assert e.max() <= MAX_VALID_ERROR


@pytest.mark.parametrize(("seed", "cy_px"), [(2, 170.0), (19, 320.0)],
                         ids=["contact-high-in-the-image", "contact-low-in-the-image"])
def test_a_contact_far_from_the_image_middle_is_located(seed: int, cy_px: float) -> None:
    """A camera aimed lower or higher than the contact (its principal point moved: the
    contact 70-80 px from the middle row, where the windows start). The first moving
    pair locates the contact over the whole image (rigd.measure.locate). Recorded failure
    before: seed 2 with the contact at row 170 never valid (TOO_FEW_TYRE: the tyre window
    held road), seed 19 at row 320 never valid (NO_ROAD_PLANE)."""
    _located_and_measured(Scene(get_scenario("random", seed=seed, cy_px=cy_px)), 0.9, 0.01)


@pytest.mark.parametrize("seed", [23, 20], ids=["14-m-s", "1-m-s"])
def test_a_contact_high_in_the_image_is_located(seed: int) -> None:
    """The camera pitched 8 degrees further down: the contact ~45-55 px above the middle
    row. Seed 23 (14 m/s, the road 75 px a frame at the contact): SIFT's ratio test lost
    the near road's alike stones (16 matches of 660 keypoints, moving 150-200 px), the
    lowest matches left were the tyre's, and its motion was taken for the road's: the
    contact not located, the windows at the middle row, 24 % valid (recorded failure).
    The image's lower half is now matched as blocks by correlation too, for the road
    only: seed 20 (1 m/s), whose tyre and road move alike, had some of those blocks in
    its tyre's motion, the tyre's lowest row 180 px low, and was located only by the
    retry half a second later (73 % valid)."""
    cam = get_scenario("random", seed=seed).camera
    _located_and_measured(
        Scene(get_scenario("random", seed=seed, pitch_deg=cam.resolved_pitch_deg() + 8.0)), 0.9)


def test_a_pair_too_slow_to_tell_tyre_from_road_locates_nothing_wrong() -> None:
    """Seed 162 (0.51 m/s, 3.6 px a frame): one homography explains the tyre's first
    cluster and the road. Taken into the road, the tyre was looked for again, 19 stray
    matches at the image's edge were taken for it and the chord put 35 px low: the first
    13 pairs INCONSISTENT while the contact filter walked back (recorded failure). Now
    such a pair locates nothing (the windows keep their start; a later pair may try)."""
    _located_right_or_not_at_all(Scene(get_scenario("random", seed=162)))


def _located_right_or_not_at_all(scene: Scene, n: int = 100) -> None:
    """The first `n` frames: the contact located within 8 px of the truth, or not at all
    (the windows kept their start), and nine in ten samples valid, none far off."""
    est, e = _first_frames(scene, n)
    if est.located is not None:
        # (seed 28's chord at 150 px, found with the road's blocks, lies 6.3 px below the
        # truth: the windows' 70 px and the contact filter take that in; the failures
        # were 35-72 px)
        assert est.located.y_px == pytest.approx(scene.truth(0).contact_y_px, abs=8.0)
    assert e.size >= 0.9 * (n - 1)
    assert e.max() <= MAX_VALID_ERROR


def test_a_pair_too_short_to_locate_the_contact_says_so() -> None:
    """Seed 13 slowed to 2 px a frame at the contact: its first pair's chord came out
    125 px above the contact (the road moving 0.45 px there, the tyre 0.34 px less than
    the road at the true contact), and no sample of the run was valid (recorded failure).
    A chord the road moves less than MIN_CHORD_SHIFT_PX is returned too short; six
    frames apart the same scene's chord is found where it is."""
    import cv2

    from drivers.sim.scenarios import at_road_displacement
    from rigd.measure.locate import MIN_CHORD_SHIFT_PX, locate_contact
    from rigd.measure.undistort import Undistorter

    scene = Scene(at_road_displacement(get_scenario("random", seed=13), 2.0))
    lens = Undistorter(scene_lens(scene))
    images = [lens.undistort(scene.render(i)) for i in (0, 1, 6)]
    short = locate_contact(images[0], images[1], cv2.SIFT_create(nfeatures=3000))
    assert short is not None and short.too_short and short.road_shift_px < MIN_CHORD_SHIFT_PX
    found = locate_contact(images[0], images[2], cv2.SIFT_create(nfeatures=3000))
    assert found is not None and not found.too_short
    print(f"\n1 frame: {short}\n6 frames: {found}")
    assert found.y_px == pytest.approx(scene.truth(0).contact_y_px, abs=4.0)
    assert found.road_shift_px == pytest.approx(6 * 2.0, rel=0.1)


@pytest.mark.parametrize("seed", [13, 17])
def test_a_slow_road_is_located_from_a_longer_pair(seed: int) -> None:
    """At 2 px a frame the first pair is too short to locate the contact (seeds 13 and
    17: the chord 125 and 65 px above it, never valid: recorded failures); the next
    attempt pairs frames far enough apart for the road to move MIN_CHORD_SHIFT_PX there,
    as soon as they are kept (0.2 s at most)."""
    from drivers.sim.scenarios import at_road_displacement

    _located_and_measured(Scene(at_road_displacement(get_scenario("random", seed=seed), 2.0)),
                          0.75)


def test_a_pair_that_locates_nothing_is_followed_by_a_try_on_the_next() -> None:
    """Seed 18 (2 m/s): its first pair locates nothing (the dense search's chord too
    narrow), its second finds the contact where it is. Recorded failure: the next try
    came half a second later (locate_retry_s), and the windows stayed at their start
    meanwhile."""
    scene = Scene(get_scenario("random", seed=18))
    est, _ = _first_frames(scene, 3)
    assert est.located is not None
    assert est.located.y_px == pytest.approx(scene.truth(2).contact_y_px, abs=4.0)


def test_a_wrong_chord_is_located_again_while_no_sample_is_valid(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A located chord used to be final; 2 of 360 first pairs (60 drawn scenes, 30
    pitched down) put it 49 and 100 px below the contact, and the windows there see road
    only. Here the first chord found is moved 100 px down (the estimator's policy is
    under test, not locate_contact's): when none of the 20 pairs after a chord is well
    measured, the contact is located again, and the run is measured."""
    import rigd.measure.estimator as estimator_module

    found: list[float] = []
    real = estimator_module.locate_contact

    def first_one_wrong(*args: object, **kwargs: object) -> object:
        chord = real(*args, **kwargs)  # type: ignore[arg-type]
        if chord is not None and not chord.too_short:
            if not found:
                chord = dataclasses.replace(chord, y_px=chord.y_px + 100.0)
            found.append(chord.y_px)
        return chord

    monkeypatch.setattr(estimator_module, "locate_contact", first_one_wrong)
    scene = Scene(get_scenario("random", seed=3))
    n = 100
    est, e = _first_frames(scene, n)
    print(f"\nchords located at rows {[round(y, 1) for y in found]} "
          f"(truth {scene.truth(0).contact_y_px:.1f}); valid {e.size}/{n - 1}")
    assert len(found) >= 2
    rows = [scene.truth(i).contact_y_px for i in range(n)]  # the bounce moves it
    assert min(rows) - 4.0 <= found[-1] <= max(rows) + 4.0
    assert est.contact is not None
    assert est.contact.y_px == pytest.approx(rows[-1], abs=4.0)
    assert e.size >= 0.6 * (n - 1)  # tried again 20 pairs after the wrong chord
    assert e.max() <= MAX_VALID_ERROR


def test_the_contact_is_not_located_on_a_still_pair() -> None:
    """Nothing moves: the surfaces cannot be told apart, nothing is claimed (the
    windows keep their start, a later pair tries again)."""
    import cv2

    from rigd.measure.locate import locate_contact

    scene = Scene(get_scenario("random", seed=2))
    image = scene.render(0)
    assert locate_contact(image, image.copy(), cv2.SIFT_create(nfeatures=3000)) is None


@pytest.mark.parametrize(("seed", "px_per_frame"), [(28, 150.0), (11, 200.0), (29, 150.0)])
def test_the_contact_is_not_located_on_the_road_at_speed(seed: int,
                                                         px_per_frame: float) -> None:
    """At the envelope's fast end SIFT loses most of the near road's matches (alike stones
    a third of the image apart). Recorded failures: seed 28 at 150 px a frame located the
    contact 70 px low (the road beside the tyre taken for the road, the tyre for the
    tyre, the chord found under both); seed 11 at 200 px 72 px low (the near road's upper
    rows, which the lowest matches' homography did not explain, taken for the tyre). Both
    were never valid (TOO_FEW_TYRE: the windows held road). Refused (no road seen below
    the chord; one motion for both), the windows start mid-image, where these cameras see
    the contact; with the lower half's road blocks matched too, both are located (seed 28
    6.3 px low). Seed 29 at 150 px: with road blocks of the image's lowest third only,
    their motion did not explain the road up at the contact, and the chord was found
    60 px low (0 % valid)."""
    from drivers.sim.scenarios import at_road_displacement

    _located_right_or_not_at_all(
        Scene(at_road_displacement(get_scenario("random", seed=seed), px_per_frame)))


def test_the_road_beside_the_tyre_is_not_taken_for_the_tyre_at_the_start() -> None:
    """Seed 64 (3.8 m/s, no slip for 0.3 s) started 3 px below its contact row: the
    first pair's tyre cluster is thin, and the fallback (the dominant motion of the
    matches above the row that the road's motion does not explain) took the road seen
    beside the tyre, which the road's fit below the row had not counted: it moved like
    the road, TOO_FEW_TYRE, for the first 57 pairs (recorded failure)."""
    scene = Scene(get_scenario("random", seed=64))
    row = scene.truth(0).contact_y_px + 2.5
    est = SlipEstimator(MeasureConfig(locate_attempts=0, initial_contact_y_px=row),
                        calibration=scene_lens(scene))
    reasons = []
    for i in range(40):
        truth = scene.truth(i)
        reasons.append(est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
                       .reason)
    assert reasons[1:3] == [Reason.RATE_UNKNOWN] * 2, reasons  # the run's first pairs
    assert reasons.count(Reason.OK) >= 36, reasons

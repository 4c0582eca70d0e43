"""Unit tests of the measurement steps on data where the right answer is known."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rigd.measure.clustering import Label, cluster, normalise
from rigd.measure.config import MeasureConfig
from rigd.measure.contact import ContactPoint, boundary_row, midpoint_row
from rigd.measure.homography import fit_road_plane, transfer
from rigd.measure.linefit import fit_line
from rigd.measure.matches import Matches
from rigd.measure.outliers import vertical_inliers
from rigd.measure.slip import interval_frames, slip_ratio, slip_sigma
from rigd.measure.tracker import LkTracker, SiftTracker, Tracker
from rigd.measure.velocity import road_velocity, tyre_velocity
from rigd.measure.windows import select_keypoints


def texture(h: int = 240, w: int = 320, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for scale in (2, 5, 11, 23):
        noise = rng.random((h // scale + 2, w // scale + 2)).astype(np.float32)
        img += cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)[:h, :w] * scale
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


# -- step 2: trackers ------------------------------------------------------------------------

@pytest.mark.parametrize("tracker_cls", [LkTracker, SiftTracker])
def test_tracker_recovers_a_known_shift(tracker_cls: type[Tracker]) -> None:
    big = texture(300, 420)
    shift_x, shift_y = 17.25, 1.5
    a = big[30:270, 40:360]
    m = np.array([[1, 0, shift_x], [0, 1, shift_y]], np.float32)
    b = cv2.warpAffine(big, m, (big.shape[1], big.shape[0]), flags=cv2.INTER_CUBIC)[30:270, 40:360]
    cfg = MeasureConfig(tracker=tracker_cls.name)
    tr = tracker_cls(cfg)
    _, f0 = tr.detect(a)
    _, f1 = tr.detect(b)
    assert f0 is not None and f1 is not None
    inner = np.flatnonzero((f0.points_raw[:, 0] > 30) & (f0.points_raw[:, 0] < 280)
                           & (f0.points_raw[:, 1] > 20) & (f0.points_raw[:, 1] < 220))
    assert inner.size > 40
    guess = np.tile([15.0, 0.0], (inner.size, 1))
    res = tr.match(f0, f1, inner, guess, max_dy_px=5.0)
    d = res.p1_raw - f0.points_raw[res.index0]
    assert res.index0.size > 0.5 * inner.size
    assert np.median(d[:, 0]) == pytest.approx(shift_x, abs=0.1)
    assert np.median(d[:, 1]) == pytest.approx(shift_y, abs=0.1)


def test_corners_above_and_below_the_contact_row_are_ranked_apart() -> None:
    """A faint tyre above a contrasty road: ranked together, the road's corners outrank the
    tyre's and fill the quota; split at the contact row, the tyre gets its area's share."""
    faint = (texture(120, 320, seed=2).astype(np.float32) * 0.08 + 60).astype(np.uint8)
    image = np.vstack([faint, texture(120, 320, seed=3)])
    tr = LkTracker(MeasureConfig())
    together, _ = tr.detect(image)
    apart, _ = tr.detect(image, split_y=120.0)
    def n_above(p: np.ndarray) -> int:
        return int((p[:, 1] < 120).sum())
    assert n_above(together) < 0.1 * len(together)
    assert n_above(apart) >= 0.3 * len(apart)
    assert len(apart) - n_above(apart) >= 0.5 * (len(together) - n_above(together))


def test_a_larger_sensors_window_gets_the_corners_of_a_vga_ones() -> None:
    """The corner quota is a share of `max_keypoints` by area: of a VGA frame's, for a
    larger frame too (its windows are as many px), not a quarter of it at 1280 x 960."""
    tr = LkTracker(MeasureConfig())
    patch = texture(140, 440, seed=4)
    small = np.zeros((480, 640), np.uint8)
    large = np.zeros((960, 1280), np.uint8)
    small[170:310, 100:540] = patch
    large[410:550, 420:860] = patch
    n_small = len(tr.detect(small, region=(100, 170, 540, 310))[0])
    n_large = len(tr.detect(large, region=(420, 410, 860, 550))[0])
    assert n_small > 100
    assert n_large == n_small


def test_the_road_quota_goes_to_points_that_stay_in_view() -> None:
    """At the fast end the road moves up to a third of the image a frame: of the road's
    keypoints, only those predicted to stay in the image fill its quota."""
    xs, ys = np.meshgrid(np.arange(110.0, 530.0, 10.0), np.arange(250.0, 400.0, 10.0))
    tyre = np.column_stack([np.arange(120.0, 520.0, 20.0), np.full(20, 200.0)])
    points = np.vstack([tyre, np.column_stack([xs.ravel(), ys.ravel()])])
    lands = points[:, 0] >= 320.0  # the rest leave the image on the left
    c = MeasureConfig(max_road_points=100)
    plain = select_keypoints(points, 240.0, (480, 640), c).select
    kept = select_keypoints(points, 240.0, (480, 640), c, lands=lands).select
    road = points[:, 1] > 240.0
    assert road[plain].sum() == road[kept].sum() == 100
    assert lands[plain][road[plain]].mean() < 0.6  # unfiltered: half would be lost
    assert lands[kept].all()
    assert (~road[kept]).sum() == (lands & ~road).sum()  # the tyre's: all that stay


# -- step 3: vertical outliers ---------------------------------------------------------------

def test_vertical_outliers_allow_rotation_and_reject_jumps() -> None:
    p0 = np.array([[100.0, 100], [100, 100], [100, 100], [100, 100]])
    d = np.array([[20.0, 1.0], [20.0, 6.0], [20.0, 12.0], [0.0, 4.0]])
    m = Matches(p0, p0 + d)
    keep = vertical_inliers(m, max_dy_px=3.0, max_dy_ratio=0.35)
    assert keep.tolist() == [True, True, False, False]
    # over two frame intervals the fixed allowance doubles
    assert vertical_inliers(m, max_dy_px=3.0, max_dy_ratio=0.35, frames=2)[3]


def test_vertical_outliers_follow_a_fast_turning_sidewalls_predicted_motion() -> None:
    """A sidewall turning 30 degrees a frame about a hub 500 px above the contact: points
    beside it move over half as much vertically as horizontally. Judged against the motion
    predicted for them, they stay and a jump away from it still goes."""
    hub = np.array([320.0, -260.0])
    turn = math.radians(30.0)
    rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    p0 = np.array([[320.0, 240.0], [220.0, 210.0], [180.0, 230.0], [320.0, 240.0]])
    p1 = (p0 - hub) @ rot.T + hub
    p1[3, 1] += 120.0  # a mismatch: 120 px below where the turn puts it
    m = Matches(p0, p1)
    plain = vertical_inliers(m, max_dy_px=3.0, max_dy_ratio=0.35)
    expected_dy = ((p0 - hub) @ rot.T + hub - p0)[:, 1]
    judged = vertical_inliers(m, max_dy_px=3.0, max_dy_ratio=0.35, expected_dy_px=expected_dy)
    # about the horizontal, the turn's own points beside the contact go, the mismatch stays
    assert plain.tolist() == [True, False, False, True]
    assert judged.tolist() == [True, True, True, False]


# -- step 4: homography ----------------------------------------------------------------------

def test_road_plane_homography_and_errors() -> None:
    rng = np.random.default_rng(3)
    H = np.array([[1.05, 0.02, 12.0], [0.001, 1.01, 0.5], [1e-5, 2e-4, 1.0]])
    p0 = rng.uniform([0, 200], [640, 480], size=(120, 2))
    p1 = transfer(H, p0) + rng.normal(0, 0.05, size=p0.shape)
    # a quarter of the region is mismatched
    p1[:30] += rng.uniform(5, 30, size=(30, 2))
    region = np.ones(len(p0), bool)
    plane = fit_road_plane(Matches(p0, p1), region, ransac_px=1.0)
    assert plane is not None
    assert plane.n_inliers >= 85
    assert np.all(plane.errors_px[30:] < 0.5)
    assert np.all(plane.errors_px[:30] > 3)
    grid = np.array([[x, y] for x in range(0, 640, 80) for y in range(200, 480, 40)], float)
    np.testing.assert_allclose(plane.transfer(grid), transfer(H, grid), atol=0.1)


def test_road_plane_needs_enough_points() -> None:
    p = np.zeros((3, 2))
    assert fit_road_plane(Matches(p, p), np.ones(3, bool), ransac_px=1.0) is None


# -- step 5: clustering ----------------------------------------------------------------------

def test_clustering_separates_tyre_road_and_outliers() -> None:
    rng = np.random.default_rng(5)
    road = np.column_stack([rng.normal(-800, 15, 60), rng.uniform(250, 330, 60),
                            np.abs(rng.normal(0, 0.1, 60))])
    tyre = np.column_stack([rng.normal(-560, 10, 50), rng.uniform(170, 240, 50),
                            rng.normal(4, 0.3, 50)])
    outliers = np.array([[300.0, 200, 12], [-2000, 300, 12], [-100, 100, 9]])
    feats = np.vstack([road, tyre, outliers])
    road_seed = np.zeros(len(feats), bool)
    road_seed[:20] = True
    tyre_seed = tyre[:5] + np.array([5.0, -2.0, 0.1])  # "previous frame" points
    c = cluster(feats, road_seed, tyre_seed, threshold=1.2)
    assert np.all(c.labels[:60] == Label.ROAD)
    assert np.mean(c.labels[60:110] == Label.TYRE) > 0.95
    assert np.all(c.labels[110:] == Label.OUTLIER)
    assert c.n_joined_tyre >= 45


def test_clustering_without_tyre_seed_leaves_tyre_out() -> None:
    feats = np.array([[0.0, 0, 0], [0.1, 0, 0], [5, 5, 5]])
    c = cluster(feats, np.array([True, False, False]), np.zeros((0, 3)), threshold=1.0)
    assert c.labels.tolist() == [Label.ROAD, Label.ROAD, Label.OUTLIER]
    assert c.n_joined_tyre == 0


def test_normalise_is_zero_mean_unit_variance() -> None:
    x = np.random.default_rng(0).normal([5, -3, 100], [2, 7, 0.5], size=(500, 3))
    n, _ = normalise(x)
    np.testing.assert_allclose(n.mean(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(n.std(axis=0), 1, atol=1e-12)


# -- step 6: contact point -------------------------------------------------------------------

def test_contact_estimates_and_eq7() -> None:
    y_tyre = np.linspace(180, 239, 60)
    y_road = np.linspace(241, 320, 40)
    assert boundary_row(y_tyre, y_road) == pytest.approx(240, abs=1.0)
    assert midpoint_row(y_tyre, y_road) == pytest.approx((209.5 + 280.5) / 2)
    # one misclassified point does not move the boundary much
    assert boundary_row(np.append(y_tyre, 300.0), y_road) == pytest.approx(240, abs=1.5)
    cp = ContactPoint(200.0, gain=0.25, method="boundary")
    cp.update(y_tyre, y_road)
    assert cp.y_px == pytest.approx(200 + 0.25 * (boundary_row(y_tyre, y_road) - 200))
    for _ in range(40):
        cp.update(y_tyre, y_road)
    assert cp.y_px == pytest.approx(240, abs=1.0)


def test_contact_row_is_carried_at_its_measured_rate_once() -> None:
    """The bounce moves the row by px per frame: `predict` carries it to the next pair's
    frame at the last measured rate, once (a pair that measured none leaves it), and by
    at most `max_step_px`."""
    cp = ContactPoint(240.0, gain=0.6, method="dense", max_step_px=3.0)
    assert cp.predict(0) == 240.0  # no rate yet
    cp.rate_px_s = 150.0
    assert cp.predict(10_000_000) == pytest.approx(241.5)  # 150 px/s for 10 ms
    assert cp.predict(20_000_000) == pytest.approx(241.5)  # the rate was used
    cp.rate_px_s = -1000.0
    assert cp.predict(30_000_000) == pytest.approx(238.5)  # -10 px, clamped to -3
    cp.rate_px_s = math.nan
    assert cp.predict(40_000_000) == pytest.approx(238.5)
    # eq. 7 then corrects the predicted row as before
    cp.apply(240.0)
    assert cp.y_px == pytest.approx(238.5 + 0.6 * 1.5)


# -- steps 7, 8: velocities ------------------------------------------------------------------

def test_road_line_with_outliers_and_previous_model() -> None:
    rng = np.random.default_rng(7)
    y = rng.uniform(240, 400, 80)
    v = -900 - 4.0 * (y - 240) + rng.normal(0, 2, 80)
    v[:8] = rng.uniform(-300, 0, 8)  # tyre points wrongly in the road cluster
    res = road_velocity(y, v, 240.0, rel_tol=0.02, floor_px_s=8, iterations=60, rng=rng,
                        previous=None, min_points=10)
    assert res is not None
    assert res.v_px_s == pytest.approx(-900, abs=3)
    assert res.gradient_px_s_per_px == pytest.approx(-4.0, abs=0.05)
    again = road_velocity(y, v, 240.0, rel_tol=0.02, floor_px_s=8, iterations=0, rng=rng,
                          previous=res.line, min_points=10)
    assert again is not None and again.v_px_s == pytest.approx(res.v_px_s, abs=1e-6)


def test_tyre_velocity_uses_a_gradient_only_when_significant() -> None:
    rng = np.random.default_rng(9)
    y = rng.uniform(150, 238, 60)
    flat = -700 + rng.normal(0, 3, 60)
    res = tyre_velocity(y, flat, 240.0, rel_tol=0.02, floor_px_s=8, iterations=60, rng=rng,
                        previous=None, min_points=8, gradient_t_min=4.0)
    assert res is not None and res.gradient_px_s_per_px == 0.0
    assert res.v_px_s == pytest.approx(-700, abs=2)
    sloped = -700 + 2.0 * (240 - y) + rng.normal(0, 1, 60)  # higher up moves slower
    res = tyre_velocity(y, sloped, 240.0, rel_tol=0.02, floor_px_s=8, iterations=60, rng=rng,
                        previous=None, min_points=8, gradient_t_min=4.0)
    assert res is not None and res.gradient_px_s_per_px == pytest.approx(-2.0, abs=0.05)
    assert res.v_px_s == pytest.approx(-700, abs=1.5)


def test_line_fit_gives_none_without_consensus() -> None:
    rng = np.random.default_rng(1)
    assert fit_line(np.array([1.0, 2.0]), np.array([1.0, 2.0]), tol=1, iterations=5,
                    rng=rng) is None


# -- step 9: slip ------------------------------------------------------------------------------

def test_slip_sign_convention() -> None:
    assert slip_ratio(-700.0, -1000.0) == pytest.approx(-0.3)  # braking: negative
    assert slip_ratio(0.0, -1000.0) == pytest.approx(-1.0)  # locked wheel
    assert slip_ratio(100.0, -1000.0) == pytest.approx(-1.1)  # turning backwards
    assert slip_ratio(-1200.0, -1000.0) == pytest.approx(0.2)  # driving
    assert math.isnan(slip_ratio(1.0, 0.0))
    assert slip_sigma(-700, 0, -1000, 0) == 0
    assert slip_sigma(-700, 10, -1000, 0) == pytest.approx(0.01)


def test_variable_interval_grows_at_low_speed() -> None:
    assert interval_frames(-1000.0, 0.01, min_displacement_px=6, max_frames=8) == 1
    assert interval_frames(-200.0, 0.01, min_displacement_px=6, max_frames=8) == 3
    assert interval_frames(-10.0, 0.01, min_displacement_px=6, max_frames=8) == 8
    assert interval_frames(None, 0.01, min_displacement_px=6, max_frames=8) == 1


def test_config_from_mapping_names_the_key() -> None:
    from rigd.errors import ConfigError

    cfg = MeasureConfig.from_mapping({"tracker": "sift", "contact_gain": 1})
    assert cfg.tracker == "sift" and cfg.contact_gain == 1.0
    with pytest.raises(ConfigError, match=r"x.toml: measure.bogus"):
        MeasureConfig.from_mapping({"bogus": 1}, file="x.toml")
    with pytest.raises(ConfigError, match=r"measure.min_road: expected int"):
        MeasureConfig.from_mapping({"min_road": "ten"}, file="x.toml")
    with pytest.raises(ConfigError, match="tracker"):
        MeasureConfig.from_mapping({"tracker": "orb"}, file="x.toml")
    with pytest.raises(ConfigError, match="slip_rate_window_s"):
        MeasureConfig.from_mapping({"slip_rate_window_s": 0.8}, file="x.toml")
    for gain in (0.0, 1.5):
        with pytest.raises(ConfigError, match="edge_correction_gain"):
            MeasureConfig.from_mapping({"edge_correction_gain": gain}, file="x.toml")
    with pytest.raises(ConfigError, match="locate_attempts"):
        MeasureConfig.from_mapping({"locate_attempts": -1}, file="x.toml")
    with pytest.raises(ConfigError, match=r"x.toml: measure.max_slip_carry"):
        MeasureConfig.from_mapping({"max_slip_carry": 0.0}, file="x.toml")


def test_the_edge_correction_is_averaged_over_the_pairs() -> None:
    """Noisy per-pair fractions around a steady correction: the average keeps about
    sqrt(g / (2 - g)) of their scatter, its standard error says so (from the first
    pair's own), a non-finite pair changes nothing, and gain 1 is each pair's own value."""
    from rigd.measure.quality import EdgeCorrectionFilter

    rng = np.random.default_rng(4)
    f = EdgeCorrectionFilter(0.2)
    assert f.fraction is None
    f.update(0.03, 0.008)
    assert f.fraction == 0.03 and f.se == pytest.approx(0.008)  # one pair: its own error
    out = []
    for x in 0.01 + 0.008 * rng.standard_normal(2000):
        f.update(float(x), 0.008)
        assert f.fraction is not None
        out.append(f.fraction)
    kept = float(np.std(out[100:]))
    assert abs(float(np.mean(out[100:])) - 0.01) < 0.001
    assert 0.8 * 0.008 / 3 < kept < 1.25 * 0.008 / 3  # sqrt(0.2 / 1.8) = 1/3
    assert f.se == pytest.approx(0.008 / 3)
    before = f.fraction
    f.update(math.nan, 0.008)
    f.update(0.5, math.inf)
    assert f.fraction == before
    one = EdgeCorrectionFilter(1.0)
    one.update(0.02, 0.01)
    one.update(-0.01, 0.01)
    assert one.fraction == pytest.approx(-0.01) and one.se == pytest.approx(0.01)


# -- surface motions, dense contact edge ------------------------------------------------------

@pytest.mark.parametrize(("a", "radius_px"), [(0.43, 200.0), (0.51, 500.0), (1.2, 150.0)])
def test_motion_velocity_is_the_instantaneous_one(a: float, radius_px: float) -> None:
    """A wheel turning `a` rad per frame about a hub `radius_px` above (300, 300): the
    generator's velocity there is omega * radius; the centred chord overestimates it by
    tan(a/2)/(a/2). Recorded failure: at 0.51 rad (29 degrees, 15 m/s) 500 px from the
    hub the generator was refused (an entry of X over 0.8) and the chord's 2.2 % read
    instead (seed 18 scaled to 190 px a frame: 2.4 slip points off on every fourth pair)."""
    from rigd.measure.motion import SurfaceMotion

    dt = 0.01
    rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    t = np.array([[1.0, 0, 300], [0, 1.0, 300 - radius_px], [0, 0, 1.0]])
    h = t @ rot @ np.linalg.inv(t)
    m = SurfaceMotion(h, np.ones(1, bool), 0.0, np.zeros((1, 2)), np.zeros((1, 2)))
    vx, vy = m.velocity_at((300.0, 300.0), dt)
    assert vx == pytest.approx(-a / dt * radius_px, rel=1e-9)
    assert vy == pytest.approx(0.0, abs=1e-6)
    chord = m.displacement_at((300.0, 300.0))[0] / dt
    assert chord / vx == pytest.approx(math.tan(a / 2) / (a / 2), rel=1e-6)


def test_fit_motion_recovers_a_plane_motion_among_outliers() -> None:
    from rigd.measure.motion import SurfaceMotion, fit_motion

    rng = np.random.default_rng(5)
    h = np.array([[1.02, 0.15, 20.0], [0.0, 1.0, 0.3], [0.0, 2e-4, 1.0]])
    p0 = rng.uniform([100, 250], [540, 400], size=(150, 2))
    p1 = transfer(h, p0) + rng.normal(0, 0.05, size=p0.shape)
    p1[:30] += rng.uniform(3, 10, size=(30, 2))
    m = fit_motion(p0, p1, threshold_px=0.5)
    assert m is not None
    assert not m.inliers[:30].any() and m.inliers[30:].mean() > 0.95
    c = (320.0, 260.0)
    exact = SurfaceMotion(h, m.inliers, 0.0, m.p0, m.d)
    got, want = m.displacement_at(c), exact.displacement_at(c)
    assert got[0] == pytest.approx(want[0], abs=0.05)
    assert got[1] == pytest.approx(want[1], abs=0.05)
    assert m.displacement_se_px(c) < 0.05


def _two_surfaces(edge_row: int, d_top: float, d_bottom: float) -> tuple[np.ndarray, ...]:
    """Frame pair: texture above `edge_row` shifted by d_top, below by d_bottom."""
    big = texture(300, 520, seed=4)
    other = texture(300, 520, seed=9)

    def shifted(img: np.ndarray, d: float) -> np.ndarray:
        m = np.array([[1, 0, d], [0, 1, 0]], np.float32)
        return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC)

    a = np.where(np.arange(300)[:, None] < edge_row, big, other).astype(np.uint8)
    b = np.where(np.arange(300)[:, None] < edge_row, shifted(big, d_top),
                 shifted(other, d_bottom)).astype(np.uint8)
    return a, b


def test_dense_contact_finds_the_edge_between_two_motions() -> None:
    from rigd.measure.contact import dense_contact

    a, b = _two_surfaces(150, 10.0, 13.0)
    shift = np.eye(3)
    h_tyre, h_road = shift.copy(), shift.copy()
    h_tyre[0, 2], h_road[0, 2] = 10.0, 13.0
    dc = dense_contact(a, b, h_road, h_tyre, rows=(120, 185), cols=(60, 460))
    assert dc is not None
    assert dc.y_px == pytest.approx(149.5, abs=1.0)
    assert dc.n_blocks >= 10
    # the same surfaces moving alike: no edge to find, nothing claimed
    same = dense_contact(a, a, shift, shift, rows=(120, 185), cols=(60, 460))
    assert same is None or same.n_blocks < 10


def test_edge_shift_profile_measures_what_the_model_misses() -> None:
    from rigd.measure.quality import edge_shift_profile

    a, b = _two_surfaces(150, 5.3, 9.0)
    h = np.eye(3)
    h[0, 2] = 5.0  # the model is 0.3 px short above the edge
    rows = np.arange(120, 140)
    shift, weight = edge_shift_profile(a, b, h, rows, (80, 440))
    assert np.all(weight > 0)
    # (linear interpolation of the warp biases sub-pixel shifts by a few hundredths)
    assert np.median(shift) == pytest.approx(0.3, abs=0.06)


def test_compiled_clustering_is_the_plain_rule() -> None:
    """The numba kernel joins the same points in the same order as its plain-Python
    execution (random clouds with ties broken the same way), for several k."""
    from rigd.measure._agglomerate import agglomerate_k_nearest

    rng = np.random.default_rng(11)
    for trial in range(6):
        n = int(rng.integers(20, 120))
        fn = rng.normal(size=(n, 3))
        fn[: n // 4] = np.round(fn[: n // 4], 1)  # exact ties
        road = rng.random(n) < 0.2
        seeds = rng.normal(size=(int(rng.integers(0, 6)), 3))
        k = 1 + trial % 3
        compiled, plain = np.zeros(n, np.int8), np.zeros(n, np.int8)
        j1 = agglomerate_k_nearest(fn, seeds, road, k, 0.8, compiled)
        j2 = agglomerate_k_nearest.py_func(fn, seeds, road, k, 0.8, plain)
        assert compiled.tolist() == plain.tolist()
        assert j1 == j2
        assert set(compiled[road].tolist()) == {Label.ROAD}
    # non-finite features take the vectorised path; a NaN spoils the normalisation of
    # its column, so nothing joins (outliers, never a wrong cluster)
    feats = np.array([[0.0, 0, 0], [0.1, 0, 0], [np.nan, 0, 0], [0.2, 0, 0]])
    c = cluster(feats, np.array([True, False, False, False]), np.zeros((0, 3)), threshold=1.0)
    assert c.labels.tolist() == [Label.ROAD, Label.OUTLIER, Label.OUTLIER, Label.OUTLIER]


def test_compiled_homography_refit_is_opencvs_least_squares() -> None:
    """The compiled least-squares homography (normalised linear solution + Gauss-Newton on
    the transfer error) is OpenCV's findHomography(method=0): the same model within
    1e-3 px over the image, a residual no larger; degenerate points give NaN."""
    import cv2

    from rigd.measure._homography_lsq import fit_homography_lsq

    rng = np.random.default_rng(3)
    for _ in range(40):
        n = int(rng.integers(8, 200))
        h = np.eye(3) + rng.normal(0, [[0.05, 0.2, 0], [0.01, 0.05, 0], [1e-4, 2e-4, 0]])
        h[0, 2], h[1, 2] = rng.normal(0, 30), rng.normal(0, 5)
        p0 = np.column_stack([rng.uniform(100, 540, n), rng.uniform(150, 350, n)])
        p1 = transfer(h, p0) + rng.normal(0, 0.1, (n, 2))
        ours = fit_homography_lsq(p0, p1)
        theirs, _ = cv2.findHomography(p0.reshape(-1, 1, 2), p1.reshape(-1, 1, 2), 0)
        grid = np.column_stack([rng.uniform(0, 640, 50), rng.uniform(0, 480, 50)])
        assert np.abs(transfer(ours, grid) - transfer(theirs, grid)).max() < 1e-3
        res_ours = float(((transfer(ours, p0) - p1) ** 2).sum())
        res_theirs = float(((transfer(theirs, p0) - p1) ** 2).sum())
        assert res_ours <= res_theirs * (1 + 1e-9)
    assert np.isnan(fit_homography_lsq(np.zeros((5, 2)), np.zeros((5, 2)))).all()
    assert np.isnan(fit_homography_lsq(np.zeros((3, 2)), np.zeros((3, 2)))).all()

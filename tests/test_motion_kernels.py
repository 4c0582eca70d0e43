"""The compiled surface-motion arithmetic against the numpy expressions it replaced."""

from __future__ import annotations

import math

import numpy as np

from rigd.measure import _motion_kernels as k
from rigd.measure.homography import transfer
from rigd.measure.motion import fit_motion


def _points(seed: int = 3, n: int = 150) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p0 = rng.uniform([40, 200], [600, 460], (n, 2))
    h = np.array([[1.02, 0.03, 18.0], [0.002, 0.995, 0.7], [2e-5, 6e-5, 1.0]])
    p1 = transfer(h, p0) + rng.normal(0.0, 0.15, p0.shape)
    p1[: n // 8] += rng.uniform(-6, 6, (n // 8, 2))  # outliers
    return p0, p1, h


def _se_reference(h: np.ndarray, p0: np.ndarray, rms_px: float, c: tuple[float, float]
                  ) -> float:
    """The numpy implementation the kernel replaced (forward differences, inverse)."""
    n = p0.shape[0]
    centre = p0.mean(axis=0)
    scale = max(float(np.abs(p0 - centre).max()), 1.0)
    t = np.array([[1 / scale, 0, -centre[0] / scale], [0, 1 / scale, -centre[1] / scale],
                  [0, 0, 1.0]])
    hn = t @ h @ np.linalg.inv(t)
    hn = hn / hn[2, 2]
    pts = np.concatenate([(p0 - centre) / scale, (np.array([c]) - centre) / scale])
    eps = 1e-6
    base = transfer(hn, pts)
    cols = []
    for j in range(8):
        hp = hn.copy()
        hp.flat[j] += eps
        cols.append((transfer(hp, pts) - base) / eps)
    diff = np.stack(cols)  # (8, n + 1, 2)
    jac = diff[:, :n].reshape(8, 2 * n).T
    grad = diff[:, n, 0]
    var = (rms_px / scale) ** 2 * n / (2 * n - 8) * float(grad @ np.linalg.inv(jac.T @ jac)
                                                            @ grad)
    return math.sqrt(var) * scale


def test_transfer_errors_are_numpys() -> None:
    p0, p1, h = _points()
    ref = np.linalg.norm(transfer(h, p0) - p1, axis=1)
    np.testing.assert_allclose(k.transfer_errors(h, p0, p1), ref, rtol=0, atol=1e-12)
    # a point at infinity under H is clamped as `transfer` does, not a division by zero
    h_inf = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0.0]])
    assert np.isfinite(k.transfer_errors(h_inf, np.zeros((1, 2)), np.zeros((1, 2)))).all()


def test_refine_motion_keeps_the_inliers_and_drops_the_outliers() -> None:
    p0, p1, h = _points()
    m = fit_motion(p0, p1, threshold_px=1.0, guess=h)
    assert m is not None
    n_out = p0.shape[0] // 8
    # the outliers moved by up to 6 px: those moved by more than ~1 px are out, no inlier is
    moved = np.linalg.norm(p1 - transfer(h, p0), axis=1)
    assert not m.inliers[:n_out][moved[:n_out] > 1.5].any()
    assert m.inliers[n_out:].mean() > 0.99
    grid = np.stack(np.meshgrid(np.linspace(40, 600, 8), np.linspace(200, 460, 5)),
                    -1).reshape(-1, 2)
    assert np.abs(transfer(m.H, grid) - transfer(h, grid)).max() < 0.2  # px: the noise level
    ref_rms = float(np.sqrt(np.mean(np.linalg.norm(transfer(m.H, p0[m.inliers])
                                                   - p1[m.inliers], axis=1) ** 2)))
    assert abs(m.rms_px - ref_rms) < 1e-12
    assert 0.1 < m.rms_px < 0.3  # the noise: 0.15 px per coordinate


def test_displacement_se_is_the_numpy_covariance() -> None:
    p0, p1, h = _points(seed=5)
    m = fit_motion(p0, p1, threshold_px=1.0, guess=h)
    assert m is not None
    for c in ((320.0, 300.0), (100.0, 470.0), (600.0, 150.0)):
        got = m.displacement_se_px(c)
        ref = _se_reference(m.H, m.p0, m.rms_px, c)
        assert abs(got / ref - 1.0) < 1e-6
    # far from the points the perspective terms extrapolate: a larger error
    assert m.displacement_se_px((320.0, -400.0)) > 3 * m.displacement_se_px((320.0, 330.0))
    few = fit_motion(p0[:4], p1[:4], threshold_px=1.0, min_points=4, guess=h)
    assert few is None or math.isinf(few.displacement_se_px((320.0, 300.0)))


def test_road_plane_from_a_good_guess_is_ransacs_and_a_bad_guess_is_ignored() -> None:
    from rigd.measure.homography import fit_road_plane
    from rigd.measure.matches import Matches

    p0, p1, h = _points(seed=7, n=200)
    m = Matches(p0, p1)
    region = p0[:, 1] > 300
    ransac = fit_road_plane(m, region, ransac_px=1.0)
    # the previous pair's motion: close to the truth, not equal
    near = h @ np.array([[1.0, 0.0, 0.3], [0.0, 1.0, -0.2], [0.0, 0.0, 1.0]])
    guessed = fit_road_plane(m, region, ransac_px=1.0, guess=near)
    assert ransac is not None and guessed is not None
    # the same consensus set, and errors that tell the same points apart
    assert abs(guessed.n_inliers - ransac.n_inliers) <= 2
    same = (guessed.errors_px < 1.0) == (ransac.errors_px < 1.0)
    assert same.mean() > 0.98
    assert np.median(guessed.errors_px[guessed.errors_px < 1.0]) < 0.3  # the noise
    # a guess far off explains nothing: RANSAC decides
    far = h @ np.array([[1.0, 0.0, 9.0], [0.0, 1.0, 4.0], [0.0, 0.0, 1.0]])
    fallback = fit_road_plane(m, region, ransac_px=1.0, guess=far)
    assert fallback is not None
    assert abs(fallback.n_inliers - ransac.n_inliers) <= 2

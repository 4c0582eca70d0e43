"""The compiled surface-motion arithmetic against the numpy expressions it replaced."""

from __future__ import annotations

import math

import numpy as np

from rigd.measure import _motion_kernels as k
from rigd.measure.homography import transfer
from rigd.measure.motion import SurfaceMotion, fit_motion


def _points(seed: int = 3, n: int = 150) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p0 = rng.uniform([40, 200], [600, 460], (n, 2))
    h = np.array([[1.02, 0.03, 18.0], [0.002, 0.995, 0.7], [2e-5, 6e-5, 1.0]])
    p1 = transfer(h, p0) + rng.normal(0.0, 0.15, p0.shape)
    p1[: n // 8] += rng.uniform(-6, 6, (n // 8, 2))  # outliers
    return p0, p1, h


def _centred_jacobian(h: np.ndarray, p0: np.ndarray, c: tuple[float, float]
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """In coordinates centred on the points and scaled to O(1): the forward-difference
    derivatives (8, n + 1, 2) of the points' and c's transfers by the 8 parameters, the
    transfers, the centre and the scale."""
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
    return np.stack(cols), base, centre, scale


def _se_reference(h: np.ndarray, p0: np.ndarray, rms_px: float, c: tuple[float, float]
                  ) -> float:
    """The numpy implementation the kernel replaced (forward differences, inverse)."""
    n = p0.shape[0]
    diff, _, _, scale = _centred_jacobian(h, p0, c)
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


_AT = ((320.0, 300.0), (100.0, 470.0), (600.0, 150.0))  # inside, below, beyond the points


def _fitted(seed: int = 5) -> tuple[SurfaceMotion, np.ndarray, np.ndarray, np.ndarray]:
    p0, p1, h = _points(seed=seed)
    m = fit_motion(p0, p1, threshold_px=1.0, guess=h)
    assert m is not None
    return m, p0, p1, h


def test_displacement_se_is_the_numpy_covariance() -> None:
    m, p0, p1, h = _fitted()
    for c in _AT:
        got = k.displacement_se_px(m.H, m.p0, m.rms_px, *c)
        ref = _se_reference(m.H, m.p0, m.rms_px, c)
        assert abs(got / ref - 1.0) < 1e-6
        # the motion's figure is the larger of this and the sandwich estimate
        assert m.displacement_se_px(c) == max(got, k.displacement_se_sandwich_px(
            m.H, m.p0, m.d, *c))
    # far from the points the perspective terms extrapolate: a larger error
    assert m.displacement_se_px((320.0, -400.0)) > 3 * m.displacement_se_px((320.0, 330.0))
    few = fit_motion(p0[:4], p1[:4], threshold_px=1.0, min_points=4, guess=h)
    assert few is None or math.isinf(few.displacement_se_px((320.0, 300.0)))


def _sandwich_reference(h: np.ndarray, p0: np.ndarray, d: np.ndarray,
                        c: tuple[float, float]) -> float:
    """Each point's influence on the displacement at c, g (J^T J)^-1 J_i^T (I - H_ii)^-1
    e_i, in numpy (the leverage blocks from the full hat matrix)."""
    n = p0.shape[0]
    diff, base, centre, scale = _centred_jacobian(h, p0, c)
    jac = diff[:, :n].transpose(1, 2, 0)  # (n, 2, 8)
    grad = diff[:, n, 0]
    res = base[:n] - (p0 + d - centre) / scale
    inv = np.linalg.inv(np.einsum("nij,nik->jk", jac, jac))
    hat = np.einsum("nij,jk,nlk->nil", jac, inv, jac)  # (n, 2, 2) leverage blocks
    fixed = np.linalg.solve(np.eye(2) - hat, res[..., None])[..., 0]
    influence = np.einsum("j,jk,nik,ni->n", grad, inv, jac, fixed)
    return float(np.sqrt(np.sum(influence**2))) * scale


def test_the_sandwich_se_is_the_numpy_influence_sum() -> None:
    m = _fitted()[0]
    errors = [k.displacement_se_sandwich_px(m.H, m.p0, m.d, *c)
              / _sandwich_reference(m.H, m.p0, m.d, c) - 1.0 for c in _AT]
    assert max(abs(e) for e in errors) < 1e-6
    assert math.isinf(k.displacement_se_sandwich_px(m.H, m.p0[:8], m.d[:8], 320.0, 300.0))


def _turning_sidewall_draws(noise_px: np.ndarray, p0: np.ndarray, draws: int
                            ) -> tuple[np.ndarray, np.ndarray]:
    """A sidewall turning 6 degrees about a hub above the image's top (a little
    perspective), its points tracked with per-point noise, the motion fitted each draw:
    |error| / SE of the displacement 15-80 px below the points, for the parametric SE and
    the motion's own (the larger of it and the sandwich)."""
    a = math.radians(6.0)
    hub = np.array([300.0, 60.0])
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    h = np.eye(3)
    h[:2, :2] = rot
    h[:2, 2] = hub - rot @ hub
    h = np.array([[1.0, 0, 0], [0, 1.0, 0], [1e-4, 2e-4, 1.0]]) @ h
    c = (310.0, 240.0)
    true = SurfaceMotion(h, np.ones(1, bool), 0.0, np.zeros((1, 2)),
                         np.zeros((1, 2))).displacement_at(c)[0]
    rng = np.random.default_rng(11)
    z_parametric, z_motion = [], []
    for _ in range(draws):
        p1 = transfer(h, p0) + rng.normal(0.0, 1.0, p0.shape) * noise_px[:, None]
        m = fit_motion(p0, p1, threshold_px=3.0, min_points=8)
        assert m is not None and m.n == p0.shape[0]
        err = abs(m.displacement_at(c)[0] - true)
        z_parametric.append(err / k.displacement_se_px(m.H, m.p0, m.rms_px, *c))
        z_motion.append(err / m.displacement_se_px(c))
    return np.asarray(z_parametric), np.asarray(z_motion)


def test_the_se_covers_a_few_weak_points_that_carry_the_extrapolation() -> None:
    """60 crisp corners (0.05 px) along the rim's edge set the RMS; 10 weakly textured
    ones (0.5 px) nearer the contact carry the extrapolation to it. The parametric SE,
    every point as noisy as the RMS, is exceeded three times over in a third of the draws;
    the motion's SE (the sandwich here) in a few percent."""
    rng = np.random.default_rng(2)
    crisp = np.column_stack([rng.uniform(200, 400, 60), rng.uniform(160, 185, 60)])
    weak = np.column_stack([rng.uniform(280, 340, 10), rng.uniform(195, 225, 10)])
    noise = np.r_[np.full(60, 0.05), np.full(10, 0.5)]
    z_parametric, z_motion = _turning_sidewall_draws(noise, np.vstack([crisp, weak]), 300)
    assert (z_parametric > 3).mean() > 0.2
    assert (z_motion > 3).mean() < 0.1
    assert 0.5 < float(np.median(z_motion)) < 1.3


def test_with_equally_noisy_points_the_se_is_about_the_parametric_one() -> None:
    """Where every point is as noisy (0.2 px), the sandwich adds nothing the parametric
    SE did not say: the valid samples of a well-textured tyre are not thinned by it."""
    rng = np.random.default_rng(3)
    p0 = np.column_stack([rng.uniform(200, 400, 70), rng.uniform(160, 225, 70)])
    z_parametric, z_motion = _turning_sidewall_draws(np.full(70, 0.2), p0, 200)
    ratio = z_parametric / z_motion  # = the motion's SE / the parametric SE
    assert float(np.median(ratio)) < 1.2
    assert abs(float(np.median(z_motion)) / float(np.median(z_parametric)) - 1.0) < 0.25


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

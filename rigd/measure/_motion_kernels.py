"""The surface motions' per-point arithmetic (motion.py), compiled with numba.

A pair fits four motions and asks each for its transfer errors two or three times and for
the standard error of its velocity: a few hundred points each time, where numpy's
per-call overhead (a dozen temporaries per transfer) costs more than the arithmetic.
These loops do the same arithmetic in the same order as the numpy expressions they
replace (`transfer` then the row norm; the forward-difference Jacobian of
`displacement_se_px`), so the inlier sets and the figures are those of the numpy code;
tests/test_motion_kernels.py checks them against it. `nogil`: the feature workers and the
measurement's auxiliary threads keep running meanwhile.

Compiled once per machine (`cache=True`, see _agglomerate.py); `warm_up()` before the
first frame.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

from rigd.measure._homography_lsq import _mul3, _solve_in_place, fit_homography_lsq

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@numba.njit(cache=True, nogil=True)
def transfer_errors(h: FloatArray, p0: FloatArray, p1: FloatArray) -> FloatArray:
    """||H p0 - p1|| per point (px): `np.linalg.norm(transfer(h, p0) - p1, axis=1)`."""
    n = p0.shape[0]
    out = np.empty(n)
    for i in range(n):
        x, y = p0[i, 0], p0[i, 1]
        qx = x * h[0, 0] + y * h[0, 1] + h[0, 2]
        qy = x * h[1, 0] + y * h[1, 1] + h[1, 2]
        w = x * h[2, 0] + y * h[2, 1] + h[2, 2]
        if abs(w) < 1e-12:
            w = 1e-12  # as `transfer`
        dx = qx / w - p1[i, 0]
        dy = qy / w - p1[i, 1]
        out[i] = math.sqrt(dx * dx + dy * dy)
    return out


@numba.njit(cache=True, nogil=True)
def inliers_of(h: FloatArray, p0: FloatArray, p1: FloatArray, threshold_px: float) -> BoolArray:
    """Points whose transfer error under H is below the threshold."""
    return transfer_errors(h, p0, p1) < threshold_px


@numba.njit(cache=True, nogil=True)
def _take(p: FloatArray, mask: BoolArray) -> FloatArray:
    out = np.empty((int(mask.sum()), 2))
    j = 0
    for i in range(p.shape[0]):
        if mask[i]:
            out[j, 0] = p[i, 0]
            out[j, 1] = p[i, 1]
            j += 1
    return out


@numba.njit(cache=True, nogil=True)
def refine_motion(h: FloatArray, inl: BoolArray, p0: FloatArray, p1: FloatArray,
                  threshold_px: float, min_points: int, refits: int
                  ) -> tuple[FloatArray, BoolArray, float]:
    """Least-squares refits of H on its inliers (at most `refits`; stops when the
    inliers no longer change, or a refit fails or keeps too few), then the RMS transfer
    error of the final inliers: (H, inliers, rms px)."""
    for _ in range(refits):
        h2 = fit_homography_lsq(_take(p0, inl), _take(p1, inl))
        if not np.isfinite(h2).all():
            break
        new = inliers_of(h2, p0, p1, threshold_px)
        if new.sum() < min_points:
            break
        stable = bool(np.all(new == inl))
        h, inl = h2, new
        if stable:
            break  # another refit would fit the same points again: the same model
    err = transfer_errors(h, _take(p0, inl), _take(p1, inl))
    rms = math.sqrt(np.mean(err * err)) if err.size else math.nan
    return h, inl, rms


@numba.njit(cache=True, nogil=True)
def _apply(h: FloatArray, u: float, v: float) -> tuple[float, float]:
    """H (u, v), as `transfer`."""
    w = u * h[2, 0] + v * h[2, 1] + h[2, 2]
    if abs(w) < 1e-12:
        w = 1e-12
    return (u * h[0, 0] + v * h[0, 1] + h[0, 2]) / w, (u * h[1, 0] + v * h[1, 1] + h[1, 2]) / w


@numba.njit(cache=True, nogil=True)
def _centred_model(h: FloatArray, p0: FloatArray) -> tuple[FloatArray, float, float, float]:
    """H in coordinates centred on the points and scaled to O(1) (T H T^-1, h22 = 1),
    and that centre and scale: the standard errors' Jacobians are conditioned there."""
    n = p0.shape[0]
    mx = 0.0
    my = 0.0
    for i in range(n):
        mx += p0[i, 0]
        my += p0[i, 1]
    mx /= n
    my /= n
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(p0[i, 0] - mx), abs(p0[i, 1] - my))
    scale = max(scale, 1.0)
    t = np.zeros((3, 3))
    t[0, 0] = t[1, 1] = 1.0 / scale
    t[0, 2], t[1, 2], t[2, 2] = -mx / scale, -my / scale, 1.0
    t_inv = np.zeros((3, 3))
    t_inv[0, 0] = t_inv[1, 1] = scale
    t_inv[0, 2], t_inv[1, 2], t_inv[2, 2] = mx, my, 1.0
    hn = _mul3(_mul3(t, h), t_inv)
    hn /= hn[2, 2]
    return hn, mx, my, scale


@numba.njit(cache=True, nogil=True)
def _jacobian(hn: FloatArray, p0: FloatArray, mx: float, my: float, scale: float,
              cx: float, cy: float
              ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Forward-difference derivatives of each point's transfer (x: (n, 8), y: (n, 8)) and
    of c's x (8) by the centred model's 8 row-major parameters (h22 fixed), and J^T J."""
    n = p0.shape[0]
    eps = 1e-6
    jx = np.empty((n, 8))
    jy = np.empty((n, 8))
    g = np.empty(8)
    hp = hn.copy()  # the model with one parameter moved by eps
    for i in range(n + 1):
        if i < n:
            u, v = (p0[i, 0] - mx) / scale, (p0[i, 1] - my) / scale
        else:
            u, v = (cx - mx) / scale, (cy - my) / scale
        x0, y0 = _apply(hn, u, v)
        for j in range(8):
            r, c = j // 3, j % 3
            hp[r, c] = hn[r, c] + eps
            x1, y1 = _apply(hp, u, v)
            hp[r, c] = hn[r, c]
            if i < n:
                jx[i, j] = (x1 - x0) / eps
                jy[i, j] = (y1 - y0) / eps
            else:
                g[j] = (x1 - x0) / eps
    jtj = np.zeros((8, 8))
    for i in range(n):
        for a in range(8):
            for b in range(8):
                jtj[a, b] += jx[i, a] * jx[i, b] + jy[i, a] * jy[i, b]
    return jx, jy, g, jtj


@numba.njit(cache=True, nogil=True)
def displacement_se_px(h: FloatArray, p0: FloatArray, rms_px: float, cx: float,
                       cy: float) -> float:
    """Standard error (px) of the horizontal displacement at (cx, cy) from the
    homography's Gauss-Newton parameter covariance over the points p0 (motion.py's
    `SurfaceMotion.displacement_se_px`; inf when it is not determined)."""
    n = p0.shape[0]
    if n < 5:
        return math.inf
    hn, mx, my, scale = _centred_model(h, p0)
    _, _, g, jtj = _jacobian(hn, p0, mx, my, scale, cx, cy)
    sol = g.copy()
    if not _solve_in_place(jtj, sol):
        return math.inf
    quad = 0.0
    for a in range(8):
        quad += g[a] * sol[a]
    # residual noise per coordinate, in normalised units
    sigma2 = (rms_px / scale) ** 2 * n / max(2 * n - 8, 1)
    var = sigma2 * quad
    return math.sqrt(max(var, 0.0)) * scale


@numba.njit(cache=True, nogil=True)
def displacement_se_sandwich_px(h: FloatArray, p0: FloatArray, d: FloatArray, cx: float,
                                cy: float) -> float:
    """Standard error (px) of the horizontal displacement at (cx, cy) from each point's own
    residual: the sandwich (HC3, the jackknife's linearisation) estimate. A point's
    influence on the value at c is g (J^T J)^-1 J_i^T (I - H_ii)^-1 e_i (J_i its 2x8
    Jacobian, H_ii its 2x2 leverage block, e_i its residual); the variance is the sum of
    their squares. Unlike the parametric covariance it does not assume every point is as
    noisy as the RMS says: a few weakly textured points near c (with the leverage over the
    extrapolation) that err together show here, where the RMS of many crisp ones hides
    them. inf when it is not determined."""
    n = p0.shape[0]
    if n < 9:
        return math.inf
    hn, mx, my, scale = _centred_model(h, p0)
    jx, jy, g, jtj = _jacobian(hn, p0, mx, my, scale, cx, cy)
    ex = np.empty(n)
    ey = np.empty(n)
    for i in range(n):
        x0, y0 = _apply(hn, (p0[i, 0] - mx) / scale, (p0[i, 1] - my) / scale)
        ex[i] = x0 - (p0[i, 0] + d[i, 0] - mx) / scale
        ey[i] = y0 - (p0[i, 1] + d[i, 1] - my) / scale
    # (J^T J)^-1 column by column (8 small solves), then A = (J^T J)^-1 g
    inv = np.empty((8, 8))
    col = np.empty(8)
    work = np.empty((8, 8))
    for k in range(8):
        work[:, :] = jtj
        col[:] = 0.0
        col[k] = 1.0
        if not _solve_in_place(work, col):
            return math.inf
        inv[:, k] = col
    a_vec = np.zeros(8)
    for r in range(8):
        for c in range(8):
            a_vec[r] += inv[r, c] * g[c]
    var = 0.0
    for i in range(n):
        # H_ii = J_i inv J_i^T (2x2), then (I - H_ii)^-1 e_i (numba's @ needs scipy)
        hxx = hxy = hyy = 0.0
        ax = ay = 0.0
        for r in range(8):
            ix = iy = 0.0
            for c in range(8):
                ix += inv[r, c] * jx[i, c]
                iy += inv[r, c] * jy[i, c]
            hxx += jx[i, r] * ix
            hxy += jx[i, r] * iy
            hyy += jy[i, r] * iy
            ax += a_vec[r] * jx[i, r]
            ay += a_vec[r] * jy[i, r]
        m00, m01, m11 = 1.0 - hxx, -hxy, 1.0 - hyy
        det = m00 * m11 - m01 * m01
        if det < 1e-3:  # a point the fit passes through (leverage ~1): no residual to read
            return math.inf
        fx = (m11 * ex[i] - m01 * ey[i]) / det
        fy = (m00 * ey[i] - m01 * ex[i]) / det
        w = ax * fx + ay * fy
        var += w * w
    return math.sqrt(var) * scale


def warm_up() -> None:
    """Compile (or load from the cache) before the first frame."""
    p = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.5, 0.3], [0.2, 0.9]])
    h = np.eye(3)
    transfer_errors(h, p, p + 0.1)  # called from Python too: its own entry point
    inl = inliers_of(h, p, p + 0.1, 1.0)
    refine_motion(h, inl, p, p + 0.1, 1.0, 4, 1)
    displacement_se_px(h, p, 0.1, 0.5, 0.5)
    displacement_se_sandwich_px(h, np.vstack((p, p + 0.3)), np.full((12, 2), 0.1), 0.5, 0.5)

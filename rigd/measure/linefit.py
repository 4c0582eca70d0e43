"""Robust straight-line fits v = a + b*y by RANSAC with a least-squares refit.

Used for the road's parallax line (step 7) and the tyre's velocity gradient (step 8).
The previous frame's line is tried first, as the paper does: when it still explains the
data it costs one evaluation and keeps the fit stable from frame to frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class LineFit:
    intercept: float  # a, in units of v at y = 0
    slope: float  # b, dv/dy
    inliers: npt.NDArray[np.bool_]
    rms: float  # RMS residual over the inliers
    slope_se: float  # standard error of the slope
    y_mean: float  # centre of the inliers' y (for the error of an evaluation)
    s_yy: float  # sum of squared y deviations of the inliers

    def at(self, y: float) -> float:
        return self.intercept + self.slope * y

    def se_at(self, y: float) -> float:
        """Standard error of the fitted value at y (grows away from the data)."""
        n = int(self.inliers.sum())
        if n < 3:
            return float("inf")
        spread = (y - self.y_mean) ** 2 / self.s_yy if self.s_yy > 0 else 0.0
        return self.rms * float(np.sqrt(1.0 / n + spread))

    @property
    def t_slope(self) -> float:
        return abs(self.slope) / self.slope_se if self.slope_se > 0 else float("inf")


def _lsq(y: FloatArray, v: FloatArray) -> tuple[float, float, float, float, float, float]:
    """Least squares v = a + b y: (a, b, rms, slope_se, y_mean, s_yy)."""
    n = y.size
    y_mean = float(y.mean())
    dy = y - y_mean
    s_yy = float(dy @ dy)
    if s_yy <= 1e-9:
        a = float(v.mean())
        res = v - a
        return a, 0.0, float(np.sqrt(res @ res / max(n - 1, 1))), float("inf"), y_mean, 0.0
    b = float(dy @ (v - v.mean())) / s_yy
    a = float(v.mean()) - b * y_mean
    res = v - (a + b * y)
    dof = max(n - 2, 1)
    sigma2 = float(res @ res) / dof
    return a, b, float(np.sqrt(sigma2)), float(np.sqrt(sigma2 / s_yy)), y_mean, s_yy


def fit_line(y: FloatArray, v: FloatArray, *, tol: float, iterations: int,
             rng: np.random.Generator, previous: LineFit | None = None,
             min_points: int = 3) -> LineFit | None:
    """RANSAC line through (y, v); `tol` is the inlier band in units of v.

    Returns None when fewer than `min_points` points agree on a line.
    """
    n = y.size
    if n < min_points:
        return None
    best_count = 0
    best_mask: npt.NDArray[np.bool_] | None = None
    if previous is not None:
        mask = np.abs(v - (previous.intercept + previous.slope * y)) < tol
        best_count, best_mask = int(mask.sum()), mask
    pairs = rng.integers(0, n, size=(iterations, 2))
    # Every candidate line at once; the first candidate with the most inliers wins (what
    # trying them in order and keeping strict improvements selects).
    i, j = pairs[:, 0], pairs[:, 1]
    distinct = y[i] != y[j]
    if distinct.any():
        i, j = i[distinct], j[distinct]
        b = (v[j] - v[i]) / (y[j] - y[i])
        a = v[i] - b * y[i]
        masks = np.abs(v[None, :] - (a[:, None] + b[:, None] * y[None, :])) < tol
        counts = masks.sum(axis=1)
        best = int(np.argmax(counts))
        if int(counts[best]) > best_count:
            best_count, best_mask = int(counts[best]), masks[best]
    if best_mask is None or best_count < min_points:
        return None
    # Two refits: the least-squares line on the inliers, then the inliers of that line.
    mask = best_mask
    for _ in range(2):
        a, b, _, _, _, _ = _lsq(y[mask], v[mask])
        new_mask = np.abs(v - (a + b * y)) < tol
        if new_mask.sum() < min_points:
            break
        mask = new_mask
    a, b, rms, slope_se, y_mean, s_yy = _lsq(y[mask], v[mask])
    return LineFit(a, b, mask, rms, slope_se, y_mean, s_yy)

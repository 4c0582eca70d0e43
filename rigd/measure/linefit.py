"""Robust straight-line fits v = a + b*y by RANSAC with a least-squares refit.

Used for the road's parallax line (step 7) and the tyre's velocity gradient (step 8).
The previous frame's line is tried first, as the paper does: when it still explains the
data it costs one evaluation and keeps the fit stable from frame to frame.

The fit is compiled (_line_kernels.ransac_line: a few dozen numpy calls on ~100 points
each cost more than the arithmetic); the random pairs are still drawn here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rigd.measure._line_kernels import ransac_line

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
        n = int(np.count_nonzero(self.inliers))
        if n < 3:
            return float("inf")
        spread = (y - self.y_mean) ** 2 / self.s_yy if self.s_yy > 0 else 0.0
        return self.rms * math.sqrt(1.0 / n + spread)

    @property
    def t_slope(self) -> float:
        return abs(self.slope) / self.slope_se if self.slope_se > 0 else float("inf")


def fit_line(y: FloatArray, v: FloatArray, *, tol: float, iterations: int,
             rng: np.random.Generator, previous: LineFit | None = None,
             min_points: int = 3) -> LineFit | None:
    """RANSAC line through (y, v); `tol` is the inlier band in units of v.

    Returns None when fewer than `min_points` points agree on a line.
    """
    n = y.size
    if n < min_points:
        return None
    # The random pairs are drawn here, on the caller's generator, as they always were (the
    # stream and so every later draw stay the same); the rest is compiled.
    pairs = rng.integers(0, n, size=(iterations, 2))
    # The candidates are tried in order after the previous frame's line, each kept only when
    # it has strictly more inliers; then two refits: the least-squares line on the inliers,
    # then the inliers of that line (_line_kernels.ransac_line).
    prev_a, prev_b = (0.0, 0.0) if previous is None else (previous.intercept, previous.slope)
    found, mask, a, b, rms, slope_se, y_mean, s_yy = ransac_line(
        np.ascontiguousarray(y, dtype=np.float64), np.ascontiguousarray(v, dtype=np.float64),
        float(tol), pairs, previous is not None, float(prev_a), float(prev_b), int(min_points))
    if not found:
        return None
    return LineFit(a, b, mask, rms, slope_se, y_mean, s_yy)

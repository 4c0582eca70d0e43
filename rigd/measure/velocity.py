"""Steps 7 and 8: road and tyre velocity at the contact point.

Road (step 7): the road's image velocity changes with the row because of parallax (rows
lower in the image are nearer the camera); the paper fits a straight line of velocity
against the vertical pixel coordinate by RANSAC, refits it by least squares on the
inliers, tries the previous frame's line first, and evaluates it at the contact row.

Tyre (step 8): the paper averages the tyre points because its tyre showed no vertical
gradient. A rigidly turning sidewall does show one (points higher up are nearer the hub
and move slower), so a line is fitted as for the road and used when its slope is
significant (t-statistic above a threshold); otherwise the plain mean is used.

These lines are always fitted (they predict displacements and give the residuals on the
samples); the slip uses them with `velocity_method="line"`. The default ("homography",
motion.py) evaluates each surface's plane motion at the contact point instead: the lines
ignore the column (camera yaw and roll change the road's speed along a row by ~1-3 %
over the window on the synthetic scenes) and a bulged sidewall's curvature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rigd.measure._line_kernels import masked_mean_std, median_abs
from rigd.measure.linefit import LineFit, fit_line

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class VelocityAtContact:
    v_px_s: float
    se_px_s: float  # standard error of v
    rms_px_s: float  # residual RMS of the model
    gradient_px_s_per_px: float  # slope used (0 for a plain mean)
    line: LineFit
    n_used: int


def _tolerance(v: FloatArray, rel: float, floor_px_s: float) -> float:
    # median_abs: np.median(np.abs(v)) compiled (numpy's median is ~10 us of calls)
    return max(rel * median_abs(np.ascontiguousarray(v, dtype=np.float64)), floor_px_s)


def road_velocity(y: FloatArray, v: FloatArray, contact_y: float, *, rel_tol: float,
                  floor_px_s: float, iterations: int, rng: np.random.Generator,
                  previous: LineFit | None, min_points: int) -> VelocityAtContact | None:
    if y.size < min_points:
        return None
    tol = _tolerance(v, rel_tol, floor_px_s)
    line = fit_line(y, v, tol=tol, iterations=iterations, rng=rng, previous=previous,
                    min_points=min_points)
    if line is None:
        return None
    return VelocityAtContact(line.at(contact_y), line.se_at(contact_y), line.rms, line.slope,
                             line, int(np.count_nonzero(line.inliers)))


def tyre_velocity(y: FloatArray, v: FloatArray, contact_y: float, *, rel_tol: float,
                  floor_px_s: float, iterations: int, rng: np.random.Generator,
                  previous: LineFit | None, min_points: int,
                  gradient_t_min: float) -> VelocityAtContact | None:
    if y.size < min_points:
        return None
    tol = _tolerance(v, rel_tol, floor_px_s)
    line = fit_line(y, v, tol=tol, iterations=iterations, rng=rng, previous=previous,
                    min_points=min_points)
    if line is None:
        return None
    if line.t_slope >= gradient_t_min:
        return VelocityAtContact(line.at(contact_y), line.se_at(contact_y), line.rms,
                                 line.slope, line, int(np.count_nonzero(line.inliers)))
    # numpy's mean and std(ddof=1) of v[inliers] (inf below two points), compiled
    mean, sd, n = masked_mean_std(np.ascontiguousarray(v, dtype=np.float64), line.inliers)
    return VelocityAtContact(mean, sd / math.sqrt(n) if n else math.inf, sd, 0.0, line, n)

"""Image motion of a planar surface between two frames, and its velocity at one point.

Both surfaces near the contact patch are planes moving rigidly relative to the camera:
the road translates under the hub-mounted camera and the sidewall face turns about the
axle. The image motion of a rigidly moving plane is exactly a homography, so a
homography fitted (RANSAC, then least squares on the inliers) to a surface's matches
describes its motion everywhere, also at the contact point a few pixels outside the
points it was fitted on.

Velocities are evaluated as central differences: at the point `q` whose displacement
`H q - q` is centred on the evaluation point `c` (`(q + H q) / 2 = c`). The image velocity
of a surface changes across the image (depth varies with the column: camera yaw; with
the row: parallax), so attributing a displacement of ~25 px to its start point biases it by
up to ~1 %; the central difference removes the first-order term for both surfaces alike.

The standard error of a velocity comes from a local affine least-squares fit of the
displacements of the inliers (its covariance at `c`), which is cheap and scale-free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure.homography import transfer

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SurfaceMotion:
    H: FloatArray  # 3x3, frame t -> frame t+k, undistorted pixels
    inliers: npt.NDArray[np.bool_]  # over the points it was fitted to
    rms_px: float  # RMS transfer error of the inliers
    p0: FloatArray  # the inliers' positions in frame t (for the standard errors)
    d: FloatArray  # their displacements

    @property
    def n(self) -> int:
        return int(self.inliers.sum())

    def displacement_at(self, c_xy: tuple[float, float]) -> tuple[float, float]:
        """Displacement (px) centred on c: solves (q + H q) / 2 = c by fixed point."""
        c = np.array([c_xy], np.float64)
        q = c.copy()
        d = np.zeros((1, 2))
        for _ in range(4):
            d = transfer(self.H, q) - q
            q = c - 0.5 * d
        return float(d[0, 0]), float(d[0, 1])

    def displacement_se_px(self, c_xy: tuple[float, float]) -> float:
        """Standard error of the horizontal displacement at c (local affine fit)."""
        n = self.p0.shape[0]
        if n < 4:
            return math.inf
        scale = max(float(np.std(self.p0)), 1.0)
        centre = self.p0.mean(axis=0)
        x = np.column_stack([np.ones(n), (self.p0 - centre) / scale])
        xtx = x.T @ x
        try:
            inv = np.linalg.inv(xtx)
        except np.linalg.LinAlgError:
            return math.inf
        coef = inv @ (x.T @ self.d[:, 0])
        res = self.d[:, 0] - x @ coef
        sigma2 = float(res @ res) / max(n - 3, 1)
        c = np.array([1.0, (c_xy[0] - centre[0]) / scale, (c_xy[1] - centre[1]) / scale])
        return math.sqrt(max(sigma2 * float(c @ inv @ c), 0.0))


def fit_motion(p0: FloatArray, p1: FloatArray, *, threshold_px: float,
               min_points: int = 8) -> SurfaceMotion | None:
    """RANSAC homography p0 -> p1 with a least-squares refit on the inliers."""
    n = p0.shape[0]
    if n < max(min_points, 4):
        return None
    H, mask = cv2.findHomography(p0.reshape(-1, 1, 2), p1.reshape(-1, 1, 2), cv2.RANSAC,
                                 threshold_px, maxIters=300, confidence=0.995)
    if H is None or mask is None:
        return None
    inl = mask.ravel().astype(bool)
    if inl.sum() < min_points:
        return None
    # Least-squares refit on the inliers (RANSAC's model rests on four points only), then
    # the inliers of the refitted model.
    for _ in range(2):
        H2, _ = cv2.findHomography(p0[inl].reshape(-1, 1, 2), p1[inl].reshape(-1, 1, 2), 0)
        if H2 is None:
            break
        err = np.linalg.norm(transfer(np.asarray(H2, np.float64), p0) - p1, axis=1)
        new = err < threshold_px
        if new.sum() < min_points:
            break
        H, inl = H2, new
    H = np.asarray(H, np.float64)
    err = np.linalg.norm(transfer(H, p0[inl]) - p1[inl], axis=1)
    rms = float(np.sqrt(np.mean(err**2)))
    return SurfaceMotion(H, inl, rms, p0[inl].copy(), (p1[inl] - p0[inl]).copy())

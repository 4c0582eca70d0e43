"""Step 4: the road plane's homography between the two frames, and every match's error.

The road is a plane translating under the camera, so its image motion between two frames
is exactly a homography `q' ~ H q` (eq. 4). It is estimated by RANSAC over 4-point DLT
solutions (OpenCV's estimator) from matches in a road-only region below the contact
patch; the transfer error `||q' - H q||` of every match (eq. in section 3) then tells road
points (tiny error) from tyre points and mismatches.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure._motion_kernels import inliers_of, refine_motion, transfer_errors
from rigd.measure.matches import Matches


@dataclass(frozen=True, slots=True)
class RoadPlane:
    H: npt.NDArray[np.float64]  # 3x3, frame t -> frame t+k
    n_inliers: int
    errors_px: npt.NDArray[np.float64]  # transfer error of every match given to `errors`

    def transfer(self, p: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return transfer(self.H, p)


def transfer(H: npt.NDArray[np.float64], p: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Apply H to (N, 2) points."""
    q = p @ H[:, :2].T + H[:, 2]
    w = q[:, 2:3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return np.asarray(q[:, :2] / w)


def fit_road_plane(matches: Matches, road_region: npt.NDArray[np.bool_], *,
                   ransac_px: float, min_inliers: int = 8,
                   guess: npt.NDArray[np.float64] | None = None,
                   guess_fraction: float = 0.8) -> RoadPlane | None:
    """RANSAC homography from the matches flagged `road_region`; errors for all matches.

    A `guess` (the road's motion predicted from the previous pair) that explains
    `guess_fraction` of the region's matches replaces RANSAC's hypotheses: its inliers are
    a consensus set as good as RANSAC's; the model is then the least-squares fit to them
    (RANSAC's final step too), with the inliers of that fit."""
    src = matches.p0[road_region]
    dst = matches.p1[road_region]
    if src.shape[0] < max(min_inliers, 4):
        return None
    H: npt.NDArray[np.float64] | None = None
    if guess is not None:
        inl = inliers_of(guess, src, dst, ransac_px)
        if inl.sum() >= max(min_inliers, guess_fraction * src.shape[0]):
            H, inl, _ = refine_motion(np.asarray(guess, np.float64), inl, src, dst, ransac_px,
                                      min_inliers, 1)
            n_inliers = int(inl.sum())
    if H is None:
        H_cv, mask = cv2.findHomography(src.reshape(-1, 1, 2), dst.reshape(-1, 1, 2),
                                        cv2.RANSAC, ransac_px, maxIters=500, confidence=0.995)
        if H_cv is None or mask is None:
            return None
        n_inliers = int(mask.sum())
        H = np.asarray(H_cv, dtype=np.float64)
    if n_inliers < min_inliers:
        return None
    errors = transfer_errors(H, matches.p0, matches.p1)
    return RoadPlane(H, n_inliers, errors)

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

The standard error of a velocity: the homography's residual noise times the leverage of
`c` in a local affine least-squares fit of the inliers' displacements (cheap, scale-free).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure import _motion_kernels as _kernels

FloatArray = npt.NDArray[np.float64]
_Generator = tuple[list[float], tuple[float, float]]  # (L row-major, centre px)
_GEN_SCALE_PX = 256.0  # coordinates of the generator: pixels / this, about O(1)


@dataclass(frozen=True, slots=True)
class SurfaceMotion:
    H: FloatArray  # 3x3, frame t -> frame t+k, undistorted pixels
    inliers: npt.NDArray[np.bool_]  # over the points it was fitted to
    rms_px: float  # RMS transfer error of the inliers
    p0: FloatArray  # the inliers' positions in frame t (for the standard errors)
    d: FloatArray  # their displacements
    # the generator of velocity_at, computed once: {"gen": (L row-major, centre px) | None}
    _cache: dict[str, _Generator | None] = field(default_factory=dict, compare=False,
                                                 repr=False)

    @property
    def n(self) -> int:
        return int(self.inliers.sum())

    def displacement_at(self, c_xy: tuple[float, float]) -> tuple[float, float]:
        """Displacement (px) centred on c: solves (q + H q) / 2 = c by fixed point."""
        # One point: plain floats (numpy's per-call overhead dominates 2-vectors).
        h00, h01, h02, h10, h11, h12, h20, h21, h22 = self.H.ravel().tolist()
        cx, cy = float(c_xy[0]), float(c_xy[1])
        qx, qy = cx, cy
        dx = dy = 0.0
        for _ in range(30):
            w = h20 * qx + h21 * qy + h22
            if abs(w) < 1e-12:
                w = 1e-12  # as `transfer`
            dx = (h00 * qx + h01 * qy + h02) / w - qx
            dy = (h10 * qx + h11 * qy + h12) / w - qy
            nx, ny = cx - 0.5 * dx, cy - 0.5 * dy
            if max(abs(nx - qx), abs(ny - qy)) < 1e-9:
                break
            qx, qy = nx, ny
        return dx, dy

    def velocity_at(self, c_xy: tuple[float, float], dt_s: float) -> tuple[float, float]:
        """Instantaneous image velocity (px/s) at c from the motion's generator.

        Both surfaces move as one-parameter groups (the road translates, the sidewall
        turns about the axle at a steady rate over a frame interval), so the homographies
        of their plane motions are H(t) = exp(t L) and the velocity field is L itself; the
        displacement over the interval, even centred, overestimates a turning surface's
        speed by tan(a/2) / (a/2) (1.5 % at 25 degrees per frame, a fast wheel).

        L is computed once per motion (the ordered stage asks for a dozen points near the
        contact), in coordinates centred on the first point asked for and scaled to O(1)
        (the logarithm's series is best conditioned there); the velocity of any point q
        is then the projective flow (L q)_xy - q_xy (L q)_z, exactly what centring on q
        itself would give (log(T H T^-1) = T log(H) T^-1)."""
        gen = self._generator(c_xy)
        if gen is None:  # outside the series' reach: central difference
            d = self.displacement_at(c_xy)
            return d[0] / dt_s, d[1] / dt_s
        (l00, l01, l02, l10, l11, l12, l20, l21, l22), (ox, oy) = gen
        qx = (float(c_xy[0]) - ox) / _GEN_SCALE_PX
        qy = (float(c_xy[1]) - oy) / _GEN_SCALE_PX
        lz = l20 * qx + l21 * qy + l22
        vx = l00 * qx + l01 * qy + l02 - qx * lz
        vy = l10 * qx + l11 * qy + l12 - qy * lz
        return vx * _GEN_SCALE_PX / dt_s, vy * _GEN_SCALE_PX / dt_s

    def _generator(self, c_xy: tuple[float, float]) -> _Generator | None:
        """(L row-major, its centre px), cached; None when the series cannot reach it."""
        if "gen" in self._cache:
            return self._cache["gen"]
        cx, cy = float(c_xy[0]), float(c_xy[1])
        s = _GEN_SCALE_PX
        t = np.array([[1.0 / s, 0.0, -cx / s], [0.0, 1.0 / s, -cy / s], [0.0, 0.0, 1.0]])
        t_inv = np.array([[s, 0.0, cx], [0.0, s, cy], [0.0, 0.0, 1.0]])
        hn = t @ self.H @ t_inv
        det = float(np.linalg.det(hn))
        out: _Generator | None = None
        if det > 0:
            x = hn / det ** (1.0 / 3.0) - np.eye(3)
            # log A = 2 sum_j Y^(2j+1) / (2j+1), Y = (A - I)(A + I)^-1 = X (X + 2I)^-1:
            # the Mercator series' logarithm, but |Y| ~ |X| / 2 and only odd powers, so a
            # handful of terms instead of ~15. It converges where A's eigenvalues have a
            # positive real part: a turn under 90 degrees, however far the surface shifts
            # (a shift's part of Y is nilpotent). Accepted only once its terms have died
            # out: a bound on X's entries (0.8 before) refused a wheel turning 29 degrees
            # a frame with the point far from the hub (500 px in the test), and its chord
            # fallback read the tyre 2.2 % fast (seed 18 at 190 px a frame: 2.4 slip
            # points on every fourth pair).
            try:
                y = x @ np.linalg.inv(x + 2.0 * np.eye(3))
            except np.linalg.LinAlgError:  # a half turn
                y = None
            if y is not None:
                y2 = y @ y
                term = y
                log = y.copy()
                for j in range(1, 60):
                    term = term @ y2
                    log += term / (2 * j + 1)
                    if float(np.abs(term).max()) < 1e-13:
                        log *= 2.0
                        out = (log.ravel().tolist(), (cx, cy))
                        break
        self._cache["gen"] = out
        return out

    def displacement_se_px(self, c_xy: tuple[float, float]) -> float:
        """Standard error of the horizontal displacement at c: the larger of the
        homography's parameter covariance (Gauss-Newton: sigma^2 (J^T J)^-1 over the
        inliers, sigma their RMS) carried to c, and the sandwich estimate from each
        point's own residual. With few points or points far from c, the perspective terms
        are poorly determined and both grow, as they should (an affine leverage would not
        show it). The second is there because the points are not equally noisy: on a
        plain sidewall the crisp corners of the rim's edge set the RMS, while the few
        weakly textured ones near the contact, which the extrapolation to it rests on, err
        by half a pixel together (seed 4 with a plain sidewall: one pair 6.4 slip points
        off with a parametric error of 0.8)."""
        cx, cy = float(c_xy[0]), float(c_xy[1])
        parametric = float(_kernels.displacement_se_px(self.H, self.p0, self.rms_px, cx, cy))
        sandwich = float(_kernels.displacement_se_sandwich_px(self.H, self.p0, self.d, cx, cy))
        return max(parametric, sandwich)


def recruit(motion: SurfaceMotion, p0: FloatArray, p1: FloatArray,
            candidates: npt.NDArray[np.bool_], threshold_px: float,
            min_points: int) -> SurfaceMotion:
    """The motion refitted (least squares) on every candidate match it explains, not only
    the cluster it came from: the clustering's thresholds leave out surface points, the
    model does not. The motion itself when too few candidates agree."""
    if not candidates.any():
        return motion
    use = candidates & _kernels.inliers_of(motion.H, p0, p1, threshold_px)
    refit = fit_motion(p0[use], p1[use], threshold_px=threshold_px, min_points=min_points,
                       initial=motion.H)
    return refit if refit is not None else motion


def fit_motion(p0: FloatArray, p1: FloatArray, *, threshold_px: float,
               min_points: int = 8, initial: FloatArray | None = None,
               guess: FloatArray | None = None,
               guess_fraction: float = 0.8) -> SurfaceMotion | None:
    """RANSAC homography p0 -> p1 with least-squares refits on the inliers (two); with an
    `initial` model, its inliers replace RANSAC's (one refit). A `guess` (the motion
    predicted from the previous pair) that explains `guess_fraction` of the points
    replaces RANSAC's hypotheses: its inliers are a consensus set as good as RANSAC's
    (one refit: the edge refit, `recruit`, follows). The refits are the compiled
    least squares of `_homography_lsq` (OpenCV's estimator, without its call overhead)."""
    n = p0.shape[0]
    if n < max(min_points, 4):
        return None
    guessed = None
    if guess is not None and initial is None:
        g_inl = _kernels.inliers_of(guess, p0, p1, threshold_px)
        if g_inl.sum() >= max(min_points, guess_fraction * n):
            guessed = g_inl
    if guessed is not None:
        assert guess is not None
        H, inl = guess, guessed
        refits = 1
    elif initial is None:
        H, mask = cv2.findHomography(p0.reshape(-1, 1, 2), p1.reshape(-1, 1, 2), cv2.RANSAC,
                                     threshold_px, maxIters=300, confidence=0.995)
        if H is None or mask is None:
            return None
        inl = mask.ravel().astype(bool)
        refits = 2
    else:
        H = initial
        inl = _kernels.inliers_of(initial, p0, p1, threshold_px)
        refits = 1
    if inl.sum() < min_points:
        return None
    # Least-squares refits on the inliers (RANSAC's model rests on four points only), each
    # followed by the inliers of the refitted model.
    H, inl, rms = _kernels.refine_motion(np.asarray(H, np.float64), inl, p0, p1,
                                         threshold_px, min_points, refits)
    return SurfaceMotion(H, inl, rms, p0[inl].copy(), (p1[inl] - p0[inl]).copy())

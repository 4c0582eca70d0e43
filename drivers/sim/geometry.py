"""Camera model and poses of the simulated world.

Frames (all right-handed, metres):

* hub frame: origin at the wheel centre, X forward (direction of travel), Y along the
  axle pointing from the tyre towards the camera (the camera is inboard, looking
  outboard at the inner sidewall), Z up. The tyre's visible sidewall face is the plane
  ``Y = sidewall_y_m`` plus a bulge towards the camera (scene.py); the road is the
  plane ``Z = -h(t)`` with ``h`` the wheel-centre height (loaded radius). The camera is
  rigidly fixed to the hub frame.
* camera frame (OpenCV): x right, y down, z along the optical axis.

Looking along -Y with Z up, the image x axis points to -X (rearwards): when the vehicle
drives forward the road moves towards +x in the image (left to right), and so does the
tread at the contact patch while the wheel turns forwards. An outboard camera
(`CameraConfig.side = -1`, looking along +Y at the outer sidewall face ``Y =
-sidewall_y_m``) sees everything mirrored: the road moves towards -x.

Lens model: OpenCV's (k1, k2, p1, p2, k3). The renderer maps every *distorted* pixel to
its undistorted ray once (`pixel_rays`); truth coordinates are given in the undistorted
image of the same camera matrix, which is what ``cv2.initUndistortRectifyMap(K, d, None,
K, ...)`` produces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]

# Iterate the lens inversion to convergence: OpenCV's default 5 iterations leave
# visible errors at the corners of a strongly distorted lens.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Pinhole camera matrix and OpenCV distortion (k1, k2, p1, p2, k3)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist_coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def camera_matrix(self) -> F64:
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    @property
    def dist_array(self) -> F64:
        return np.array(self.dist_coeffs, dtype=np.float64)

    @property
    def is_distorted(self) -> bool:
        return any(c != 0.0 for c in self.dist_coeffs)


@dataclass(frozen=True, slots=True)
class Pose:
    """Rigid transform camera <- hub: ``p_cam = R @ (p_hub - centre)``."""

    rotation: F64 = field(repr=False)  # 3x3, rows are the camera axes in hub coordinates
    centre_m: F64  # camera centre in hub coordinates

    def to_camera(self, p_hub: F64) -> F64:
        """Points (..., 3) in the hub frame -> camera frame."""
        out: F64 = (np.asarray(p_hub, dtype=np.float64) - self.centre_m) @ self.rotation.T
        return out

    def dir_to_hub(self, d_cam: F64) -> F64:
        """Directions (..., 3) in the camera frame -> hub frame."""
        out: F64 = np.asarray(d_cam, dtype=np.float64) @ self.rotation
        return out


def camera_pose(
    centre_m: tuple[float, float, float], pitch_deg: float, yaw_deg: float, roll_deg: float,
    side: int = 1,
) -> Pose:
    """Camera looking along hub -Y (`side=1`, inboard camera; `side=-1`: along +Y, an
    outboard camera looking at the outer sidewall), pitched down by `pitch_deg`, yawed
    about the vertical (positive turns the inboard camera's view towards +X, forward),
    rolled about its optical axis."""
    if side not in (1, -1):
        raise ValueError(f"camera side must be +1 or -1, got {side!r}")
    # Start: optical axis -side*Y, image down -Z, image right = -side*X.
    z_c = np.array([0.0, -float(side), 0.0])
    y_c = np.array([0.0, 0.0, -1.0])
    x_c = np.cross(y_c, z_c)
    base = np.stack([x_c, y_c, z_c])  # rows: camera axes in hub coordinates
    p, y, r = (math.radians(a) for a in (pitch_deg, yaw_deg, roll_deg))
    # Pitch down = rotate about the camera x axis so the optical axis tilts to -Z.
    rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    # Yaw about hub Z, roll about the optical axis, both applied in the camera frame.
    ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    rz = np.array([[math.cos(r), math.sin(r), 0], [-math.sin(r), math.cos(r), 0], [0, 0, 1]])
    rotation = rz @ rx @ ry @ base
    # Check the yaw sign: positive yaw turns the optical axis towards +X.
    return Pose(rotation=rotation, centre_m=np.array(centre_m, dtype=np.float64))


def project(intr: Intrinsics, p_cam: F64, distorted: bool = False) -> F64:
    """Camera-frame points (..., 3) -> pixel coordinates (..., 2)."""
    p = np.asarray(p_cam, dtype=np.float64)
    x = p[..., 0] / p[..., 2]
    y = p[..., 1] / p[..., 2]
    if distorted and intr.is_distorted:
        x, y = distort_normalized(intr, x, y)
    return np.stack([intr.fx_px * x + intr.cx_px, intr.fy_px * y + intr.cy_px], axis=-1)


def distort_normalized(intr: Intrinsics, x: F64, y: F64) -> tuple[F64, F64]:
    """OpenCV's forward lens model on normalized coordinates."""
    k1, k2, p1, p2, k3 = intr.dist_coeffs
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort_pixels(intr: Intrinsics, uv: F64) -> F64:
    """Distorted pixel coordinates (N, 2) -> undistorted normalized coordinates (N, 2)."""
    pts = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2))
    if not intr.is_distorted:
        k = intr.camera_matrix
        return np.stack(
            [(pts[:, 0, 0] - k[0, 2]) / k[0, 0], (pts[:, 0, 1] - k[1, 2]) / k[1, 1]], axis=-1
        )
    out = cv2.undistortPoints(
        pts, intr.camera_matrix, intr.dist_array, criteria=_UNDISTORT_CRITERIA
    )
    res: F64 = out.reshape(-1, 2).astype(np.float64)
    return res


def pixel_rays(intr: Intrinsics, offsets: tuple[float, float] = (0.0, 0.0)) -> F64:
    """Unit-z ray directions (H, W, 3) in the camera frame for every distorted pixel
    (pixel centres at integer coordinates, plus a sub-pixel `offsets` for supersampling)."""
    u, v = np.meshgrid(
        np.arange(intr.width_px, dtype=np.float64) + offsets[0],
        np.arange(intr.height_px, dtype=np.float64) + offsets[1],
    )
    xy = undistort_pixels(intr, np.stack([u.ravel(), v.ravel()], axis=-1))
    rays = np.empty((intr.height_px, intr.width_px, 3))
    rays[..., 0] = xy[:, 0].reshape(u.shape)
    rays[..., 1] = xy[:, 1].reshape(u.shape)
    rays[..., 2] = 1.0
    return rays


def image_velocity_px_s(
    intr: Intrinsics, pose: Pose, p_hub: F64, v_hub_m_s: F64
) -> F64:
    """Undistorted image velocity (px/s, (..., 2)) of a point at `p_hub` moving at
    `v_hub_m_s` in the hub frame (the camera is fixed in that frame)."""
    pc = pose.to_camera(p_hub)
    vc = np.asarray(v_hub_m_s, dtype=np.float64) @ pose.rotation.T
    z = pc[..., 2]
    du = intr.fx_px * (vc[..., 0] / z - pc[..., 0] * vc[..., 2] / (z * z))
    dv = intr.fy_px * (vc[..., 1] / z - pc[..., 1] * vc[..., 2] / (z * z))
    return np.stack([du, dv], axis=-1)

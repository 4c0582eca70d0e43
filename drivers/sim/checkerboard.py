"""Checkerboard images through the scene's own camera model (for `rigd calibrate`).

A planar board at random, fully visible poses is ray-cast with the same distorted pixel
rays as the scene (2x2 supersampled), so a calibration recovers the scene's intrinsics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from drivers.sim import geometry as geo
from drivers.sim.textures import checker_value

U8 = npt.NDArray[np.uint8]
F64 = npt.NDArray[np.float64]

_OFFSETS = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


@dataclass(frozen=True, slots=True)
class BoardPose:
    rvec: tuple[float, float, float]  # board -> camera (Rodrigues)
    tvec_m: tuple[float, float, float]


def _rays(intr: geo.Intrinsics) -> list[F64]:
    return [geo.pixel_rays(intr, off).reshape(-1, 3) for off in _OFFSETS]


def random_poses(intr: geo.Intrinsics, n: int, board: tuple[int, int], square_m: float,
                 seed: int) -> list[BoardPose]:
    """`n` varied poses, each showing the whole board (with its quiet zone) in the
    distorted image, spread over the image so the lens corners are sampled too."""
    cols, rows = board
    rng = np.random.default_rng([seed, 7])
    outline = np.array(
        [[-2, -2, 0], [cols, -2, 0], [cols, rows, 0], [-2, rows, 0]], dtype=np.float64
    ) * square_m
    centre = np.array([(cols - 1) / 2, (rows - 1) / 2, 0.0]) * square_m
    poses: list[BoardPose] = []
    tries = 0
    while len(poses) < n and tries < 2000 * max(1, n):
        tries += 1
        tilt = np.radians([rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-25, 25)])
        rot, _ = cv2.Rodrigues(tilt)
        z = rng.uniform(0.24, 0.5)
        # Aim the board centre at a random pixel (undistorted ray), spread over the image.
        k = len(poses)
        gx, gy = (k % 3) / 2.0, ((k // 3) % 3) / 2.0
        u = (0.15 + 0.7 * np.clip(gx + rng.normal(0, 0.15), 0, 1)) * intr.width_px
        v = (0.15 + 0.7 * np.clip(gy + rng.normal(0, 0.15), 0, 1)) * intr.height_px
        xy = geo.undistort_pixels(intr, np.array([[u, v]]))[0]
        t = np.array([xy[0] * z, xy[1] * z, z]) - rot @ centre
        rvec = tilt.reshape(3, 1)
        pts, _ = cv2.projectPoints(outline, rvec, t, intr.camera_matrix, intr.dist_array)
        pts = pts.reshape(-1, 2)
        margin = 8.0
        cam_pts = outline @ rot.T + t
        if np.any(cam_pts[:, 2] < 0.1):
            continue
        # Squares of >= 12 px keep corner refinement unbiased (as a careful operator would).
        inner = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [cols - 1, rows - 1, 0],
                          [cols - 2, rows - 1, 0], [cols - 1, rows - 2, 0]], float) * square_m
        ip, _ = cv2.projectPoints(inner, rvec, t, intr.camera_matrix, intr.dist_array)
        ip = ip.reshape(-1, 2)
        spacing = min(np.hypot(*(ip[1] - ip[0])), np.hypot(*(ip[2] - ip[0])),
                      np.hypot(*(ip[4] - ip[3])), np.hypot(*(ip[5] - ip[3])))
        inside = np.all((pts > margin) & (pts < np.array([intr.width_px, intr.height_px]) - margin))
        if inside and spacing >= 12.0:
            # The projection must be inside the lens's monotonic zone: check the
            # undistortion round trip of the outline.
            back = geo.undistort_pixels(intr, pts)
            proj = cam_pts[:, :2] / cam_pts[:, 2:3]
            if np.max(np.abs(back - proj)) < 1e-6:
                poses.append(BoardPose(tuple(float(a) for a in tilt),  # type: ignore[arg-type]
                                       tuple(float(a) for a in t)))  # type: ignore[arg-type]
    if len(poses) < n:
        raise ValueError(f"could not place {n} checkerboards in the image (placed {len(poses)})")
    return poses


def render_checkerboard(intr: geo.Intrinsics, pose: BoardPose, board: tuple[int, int],
                        square_m: float, seed: int, rays: list[F64] | None = None,
                        noise_sigma_dn: float = 1.5) -> U8:
    cols, rows = board
    rot, _ = cv2.Rodrigues(np.array(pose.rvec, dtype=np.float64))
    t = np.array(pose.tvec_m)
    normal = rot[:, 2]
    acc = np.zeros(intr.width_px * intr.height_px)
    rng = np.random.default_rng([seed, 8])
    for d in rays if rays is not None else _rays(intr):
        denom = d @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (t @ normal) / denom
        p = d * s[:, None] - t
        uv = p @ rot  # board coordinates (rows of rot.T)
        val = checker_value(uv[:, 0], uv[:, 1], square_m, cols, rows)
        val = np.where((s > 0) & (val >= 0), val, 0.45)  # grey wall behind the board
        acc += val
    img = (acc / len(_OFFSETS)).reshape(intr.height_px, intr.width_px)
    uu, vv = np.meshgrid(np.arange(intr.width_px), np.arange(intr.height_px))
    shade = 1.0 - 0.2 * (np.hypot(uu - intr.cx_px, vv - intr.cy_px) / math.hypot(
        intr.cx_px, intr.cy_px)) ** 2
    out = 20.0 + 215.0 * img * shade + noise_sigma_dn * rng.standard_normal(img.shape)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def render_checkerboards(intr: geo.Intrinsics, n: int, board: tuple[int, int] = (9, 6),
                         square_m: float = 0.03, seed: int = 1) -> list[U8]:
    rays = _rays(intr)
    return [
        render_checkerboard(intr, p, board, square_m, seed * 1000 + i, rays)
        for i, p in enumerate(random_poses(intr, n, board, square_m, seed))
    ]

"""Lens calibration: a `Calibration` file, image/point undistortion, and calibration from
checkerboard images (the paper's first step: "the camera is initially calibrated to
remove any distortion caused by the lens").

The undistorted image keeps the camera matrix (new camera matrix = K), so undistorted
pixel coordinates are ``K @ normalized``; that is the frame the simulator's truth uses.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from rigd.errors import InputError

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]

#: iterate the point undistortion to convergence (OpenCV's default 5 iterations leave
#: errors of pixels at the corners of a strong wide-angle lens)
_POINT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
MIN_BOARD_IMAGES = 5
_SAME_VIEW_PX = 1.0  # a board whose every corner is this close to another image's: one view
FORMAT = "rigd-calibration-1"


@dataclass(frozen=True, slots=True, eq=False)
class Calibration:
    """Pinhole camera matrix (3x3), OpenCV distortion coefficients (k1, k2, p1, p2[, k3
    ...]), the image size it was made for (width, height) and the RMS reprojection error."""

    camera_matrix: F64
    dist_coeffs: F64
    image_size: tuple[int, int]
    rms_px: float = math.nan  # NaN: not known (a calibration made elsewhere)
    n_images: int = 0
    #: images given to the calibration in which the board was not found (not saved)
    rejected: tuple[str, ...] = ()
    #: images that showed the same view as an earlier one, left out (not saved)
    repeated: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "camera_matrix": self.camera_matrix.tolist(),
            "dist_coeffs": self.dist_coeffs.ravel().tolist(),
            "image_size": list(self.image_size),
            "rms_px": self.rms_px if math.isfinite(self.rms_px) else None,
            "n_images": self.n_images,
        }

    def save(self, path: Path | str) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @staticmethod
    def load(path: Path | str) -> Calibration:
        """Read a calibration file; any problem is an `InputError` naming file and key.

        A simulated scene's scene.json (`rigd simulate`) loads too: it has the exact
        camera matrix, distortion and image size (and no RMS: NaN)."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except OSError as err:
            raise InputError(f"{p}: cannot read calibration: {err.strerror or err}") from err
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InputError(f"{p}: not a JSON calibration file: {err}") from err
        if not isinstance(data, dict):
            raise InputError(f"{p}: calibration must be a JSON object")
        return Calibration.from_dict(data, source=str(p))

    @staticmethod
    def from_dict(data: dict[str, Any], source: str = "<calibration>") -> Calibration:
        def key(name: str) -> Any:
            if name not in data:
                raise InputError(f"{source}: key {name!r} missing")
            return data[name]

        def numbers(name: str, shape: tuple[int, ...] | None, sizes: tuple[int, ...] = ()) -> F64:
            try:
                arr = np.array(key(name), dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(f"{source}: key {name!r}: not numbers") from None
            if shape is not None and arr.shape != shape:
                raise InputError(f"{source}: key {name!r}: shape {arr.shape}, expected {shape}")
            if sizes and (arr.ndim != 1 or arr.size not in sizes):
                raise InputError(
                    f"{source}: key {name!r}: {arr.size} values, expected one of {sizes}"
                )
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{source}: key {name!r}: not finite")
            return arr

        k = numbers("camera_matrix", (3, 3))
        lower = (k[1, 0], k[2, 0], k[2, 1], k[2, 2])
        if not (k[0, 0] > 0 and k[1, 1] > 0 and lower == (0.0, 0.0, 0.0, 1.0)):
            raise InputError(f"{source}: key 'camera_matrix': not a camera matrix "
                             "(need fx, fy > 0 and last row 0 0 1)")
        d = numbers("dist_coeffs", None, (4, 5, 8, 12, 14))
        size = numbers("image_size", (2,))
        if not all(v >= 1 and v == int(v) for v in size):
            raise InputError(f"{source}: key 'image_size': need two positive integers")
        if data.get("rms_px") is None:  # unknown (e.g. a simulator's scene.json: exact lens)
            rms = np.array(math.nan)
        else:
            rms = numbers("rms_px", ())
            if float(rms) < 0:
                raise InputError(f"{source}: key 'rms_px': negative")
        n_images = int(data.get("n_images", 0)) if isinstance(data.get("n_images", 0), int) else 0
        return Calibration(k, d, (int(size[0]), int(size[1])), float(rms), n_images)


class Undistorter:
    """Undistorts whole images (maps computed once) and keypoint coordinates."""

    def __init__(self, calibration: Calibration) -> None:
        self.calibration = calibration
        k, d = calibration.camera_matrix, calibration.dist_coeffs
        self._map1, self._map2 = cv2.initUndistortRectifyMap(
            k, d, None, k, calibration.image_size, cv2.CV_16SC2
        )

    def undistort(self, image: U8) -> U8:
        h, w = image.shape[:2]
        if (w, h) != self.calibration.image_size:
            raise ValueError(
                f"image is {w}x{h}, calibration is for "
                f"{self.calibration.image_size[0]}x{self.calibration.image_size[1]} "
                "(calibrate this camera at this size: rigd calibrate)"
            )
        out: U8 = cv2.remap(image, self._map1, self._map2, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT)
        return out

    def undistort_points(self, pts: npt.ArrayLike) -> F64:
        """Distorted pixel coordinates (N, 2) -> undistorted pixel coordinates (N, 2)."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 1, 2)
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        k, d = self.calibration.camera_matrix, self.calibration.dist_coeffs
        out = cv2.undistortPoints(p, k, d, P=k, criteria=_POINT_CRITERIA)
        res: F64 = out.reshape(-1, 2).astype(np.float64)
        return res


def _find_board(path: Path, board: tuple[int, int]) -> tuple[F32 | None, tuple[int, int]]:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"{path}: not a readable image")
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(img, board, flags=flags)
    size = (img.shape[1], img.shape[0])
    if not ok:
        return None, size
    c = corners.reshape(-1, 2)
    # Refinement window scaled to the squares (0.3 of a square, at most 15x15): a window
    # reaching the neighbouring corners biases them, a tiny one ignores most of the edges.
    cols = board[0]
    spacing = float(np.median(np.hypot(*(c[1:cols] - c[: cols - 1]).T)))
    half = int(min(7, max(2, math.floor(spacing * 0.3))))
    refined = cv2.cornerSubPix(
        img, corners, (half, half), (-1, -1),
        (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4),
    )
    out: F32 = refined.reshape(-1, 1, 2).astype(np.float32)
    return out, size


def calibrate_from_images(paths: Sequence[Path | str], board: tuple[int, int],
                          square_m: float) -> Calibration:
    """Calibrate from checkerboard images (`board` = inner corners (cols, rows)).

    Images without a detectable board are named in the error if too few remain; all
    images must have the same size."""
    if square_m <= 0 or not math.isfinite(square_m):
        raise InputError(f"square size must be > 0 m, got {square_m}")
    if board[0] < 2 or board[1] < 2:
        raise InputError(f"board must have at least 2x2 inner corners, got {board}")
    if not paths:
        raise InputError("no checkerboard images given")
    cols, rows = board
    objp = np.zeros((cols * rows, 3), np.float32)
    objp[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    obj_pts: list[F32] = []
    img_pts: list[F32] = []
    missing: list[str] = []
    repeated: list[str] = []
    size: tuple[int, int] | None = None
    for raw in paths:
        path = Path(raw)
        corners, this_size = _find_board(path, board)
        if size is None:
            size = this_size
        elif this_size != size:
            raise InputError(f"{path}: image is {this_size[0]}x{this_size[1]}, the others "
                             f"{size[0]}x{size[1]}")
        if corners is None:
            missing.append(str(path))
            continue
        if any(float(np.abs(corners - seen).max()) < _SAME_VIEW_PX for seen in img_pts):
            # the same view again (a file copied, a camera not moved) adds no constraint,
            # yet counted it would let too few real views pass for enough
            repeated.append(str(path))
            continue
        obj_pts.append(objp)
        img_pts.append(corners)
    if len(img_pts) < MIN_BOARD_IMAGES:
        why = [f"not found in: {', '.join(missing)}"] if missing else []
        if repeated:
            why.append(f"the same view as an earlier image: {', '.join(repeated)}")
        raise InputError(
            f"board {cols}x{rows} found in {len(img_pts)} distinct views of {len(paths)} "
            f"images, need at least {MIN_BOARD_IMAGES}; {'; '.join(why) or '-'}"
        )
    assert size is not None
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, k, d, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None, criteria=criteria)
    return Calibration(
        camera_matrix=np.asarray(k, dtype=np.float64),
        dist_coeffs=np.asarray(d, dtype=np.float64).ravel(),
        image_size=size,
        rms_px=float(rms),
        n_images=len(img_pts),
        rejected=tuple(missing),
        repeated=tuple(repeated),
    )

"""Step 2's regions: which keypoints of frame t are tracked into frame t+k.

The window straddles the contact row (tyre above, road below) and is narrow enough that
the road seen beside the tyre stays out; the road-only region below it gives the road
plane (step 4). The road is rich in keypoints, the tyre is not: only the road's are
thinned, which bounds the tracking's and the clustering's cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rigd.measure._line_kernels import select_in_window
from rigd.measure.config import MeasureConfig

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Windows:
    window_rows_px: tuple[float, float]  # the contact-patch window's rows
    road_rows_px: tuple[float, float]  # the road-only region's rows (below the window's centre)
    cols_px: tuple[float, float]  # the window's columns
    select: npt.NDArray[np.intp]  # indices of the keypoints tracked


def regions(contact_y: float, image_hw: tuple[int, int], c: MeasureConfig,
            tyre_height_px: float | None = None
            ) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    """(window rows, road-only rows, columns) px around the contact row, in the image; the
    window reaches `tyre_height_px` above the row (default: its half height)."""
    h_img, w_img = image_hw
    hh = c.window_half_height_px
    above = hh if tyre_height_px is None else tyre_height_px
    win = (max(0.0, contact_y - above), min(float(h_img), contact_y + hh))
    road = (min(float(h_img) - 1, contact_y + c.road_gap_px),
            min(float(h_img), contact_y + c.road_gap_px + c.road_height_px))
    x_c = c.contact_x_px if c.contact_x_px is not None else w_img / 2
    x_lo = max(float(c.window_margin_x_px), x_c - c.window_half_width_px)
    x_hi = min(float(w_img - c.window_margin_x_px), x_c + c.window_half_width_px)
    return win, road, (x_lo, x_hi)


def select_keypoints(points: FloatArray, contact_y: float, image_hw: tuple[int, int],
                     c: MeasureConfig, lands: npt.NDArray[np.bool_] | None = None,
                     tyre_height_px: float | None = None) -> Windows:
    """The regions around the contact row `contact_y` and the keypoints (N, 2) inside;
    with `lands` (per keypoint), only those it marks: the ones predicted to stay in the
    image (at the fast end the road moves up to a third of the image's width a frame,
    and a quota spent on points about to leave it is spent on nothing)."""
    win, road, (x_lo, x_hi) = regions(contact_y, image_hw, c, tyre_height_px)
    if lands is not None:
        kept = np.flatnonzero(lands)
        inner = select_keypoints(points[kept], contact_y, image_hw, c,
                                 tyre_height_px=tyre_height_px)
        return Windows(win, road, (x_lo, x_hi), kept[inner.select])
    # The road below the contact is rich in keypoints, the tyre is not: only the road's are
    # thinned (evenly in the detector's order, so every part of the region keeps its
    # share), which bounds the clustering's cost. Compiled: one pass over the keypoints
    # instead of a dozen numpy calls (_line_kernels.select_in_window).
    # (floats and ints as the warm-up compiled them: no second compilation on a frame)
    select = select_in_window(np.ascontiguousarray(points, dtype=np.float64), float(x_lo),
                              float(x_hi), float(win[0]), float(max(win[1], road[1])),
                              float(contact_y), int(c.max_road_points))
    return Windows(win, road, (x_lo, x_hi), select)


def keypoint_region(contact_y: float, image_hw: tuple[int, int], c: MeasureConfig,
                    margin_px: int = 0, tyre_height_px: float | None = None
                    ) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) px holding every keypoint `select_keypoints` could pick around
    `contact_y`, grown by `margin_px` (where a detector needs to look)."""
    h_img, w_img = image_hw
    win, road, (x_lo, x_hi) = regions(contact_y, image_hw, c, tyre_height_px)
    bottom = max(win[1], road[1])
    return (max(0, math.floor(x_lo) - margin_px), max(0, math.floor(win[0]) - margin_px),
            min(w_img, math.ceil(x_hi) + margin_px), min(h_img, math.ceil(bottom) + margin_px))

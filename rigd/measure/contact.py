"""Step 6: the tyre-road contact point's row, filtered as in eq. 7.

The new estimate `Rbar_y` comes from the two clusters: the paper takes the point halfway
between their vertical centres ("midpoint"); "boundary" takes the row that best separates
tyre points (above) from road points (below), which does not depend on how the keypoints
are spread inside each cluster. Either feeds `R_y <- R_y + c (Rbar_y - R_y)`, and `R_y`
places the windows of the next frame. Its history is the rolling-radius signal.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def midpoint_row(y_tyre: FloatArray, y_road: FloatArray) -> float:
    return 0.5 * (float(np.mean(y_tyre)) + float(np.mean(y_road)))


def boundary_row(y_tyre: FloatArray, y_road: FloatArray) -> float:
    """The row minimising (tyre points below it) + (road points above it)."""
    y = np.concatenate([y_tyre, y_road])
    is_tyre = np.concatenate([np.ones(y_tyre.size, bool), np.zeros(y_road.size, bool)])
    order = np.argsort(y, kind="stable")
    y, is_tyre = y[order], is_tyre[order]
    # cost of a cut after position i (points 0..i above the cut):
    road_above = np.cumsum(~is_tyre)
    tyre_below = y_tyre.size - np.cumsum(is_tyre)
    cost = road_above + tyre_below
    best = np.flatnonzero(cost == cost.min())
    # Cut halfway between the last point above and the first below; average tied cuts.
    cuts = [0.5 * (y[i] + y[i + 1]) if i + 1 < y.size else y[i] for i in best]
    return float(np.mean(cuts))


class ContactPoint:
    """R_y with the eq. 7 update; also where the windows of the next frame go."""

    def __init__(self, initial_y_px: float, gain: float, method: str = "boundary") -> None:
        self.y_px = float(initial_y_px)
        self.gain = gain
        self.method = method
        self.updates = 0

    def update(self, y_tyre: FloatArray, y_road: FloatArray) -> float:
        if y_tyre.size == 0 or y_road.size == 0:
            return self.y_px
        estimate = (boundary_row if self.method == "boundary" else midpoint_row)(y_tyre, y_road)
        self.y_px += self.gain * (estimate - self.y_px)
        self.updates += 1
        return self.y_px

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

    def __init__(self, initial_y_px: float, gain: float, method: str = "boundary",
                 max_step_px: float = float("inf")) -> None:
        self.y_px = float(initial_y_px)
        self.gain = gain
        self.method = method
        self.max_step_px = max_step_px
        self.updates = 0
        self.last_innovation_px = 0.0

    def update(self, y_tyre: FloatArray, y_road: FloatArray, *,
               profile: tuple[FloatArray, FloatArray] | None = None) -> float:
        """Eq. 7 with a new estimate from the clusters' rows (midpoint, boundary) or, for
        "changepoint", from the velocity profile (rows, velocities) of the window."""
        estimate: float | None
        if self.method == "changepoint":
            estimate = None if profile is None else changepoint_row(*profile)
        elif y_tyre.size == 0 or y_road.size == 0:
            estimate = None
        elif self.method == "boundary":
            estimate = boundary_row(y_tyre, y_road)
        else:
            estimate = midpoint_row(y_tyre, y_road)
        if estimate is None:
            return self.y_px
        # A single wild estimate (a bad frame) may move R_y by at most max_step_px.
        innovation = estimate - self.y_px
        self.last_innovation_px = innovation
        self.y_px += max(-self.max_step_px, min(self.max_step_px, self.gain * innovation))
        self.updates += 1
        return self.y_px


def _split_sse(y: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """For points sorted by y: SSE of a line through the first i points plus a line
    through the rest, for every split i; returns (sse, split rows)."""
    n = y.size

    def prefix(a: FloatArray) -> FloatArray:
        return np.concatenate([[0.0], np.cumsum(a)])

    s1, sy, syy = prefix(np.ones(n)), prefix(y), prefix(y * y)
    sv, svv, syv = prefix(v), prefix(v * v), prefix(y * v)

    def sse(n_: FloatArray, y_: FloatArray, yy: FloatArray, v_: FloatArray, vv: FloatArray,
            yv: FloatArray) -> FloatArray:
        with np.errstate(divide="ignore", invalid="ignore"):
            cyy = yy - y_ * y_ / n_
            cyv = yv - y_ * v_ / n_
            cvv = vv - v_ * v_ / n_
            out = cvv - np.where(cyy > 1e-9, cyv * cyv / cyy, 0.0)
        return np.where(n_ >= 3, np.maximum(out, 0.0), np.inf)

    idx = np.arange(n + 1)
    upper = sse(s1[idx], sy[idx], syy[idx], sv[idx], svv[idx], syv[idx])
    lower = sse(s1[-1] - s1[idx], sy[-1] - sy[idx], syy[-1] - syy[idx], sv[-1] - sv[idx],
                svv[-1] - svv[idx], syv[-1] - syv[idx])
    total = upper + lower
    rows = np.concatenate([[y[0]], 0.5 * (y[:-1] + y[1:]), [y[-1]]])
    return total, rows


def changepoint_row(y: FloatArray, v: FloatArray, min_side: int = 5) -> float | None:
    """The row where the velocity profile changes from one straight line (tyre, above) to
    another (road, below), by least squares over every split, with one trimming pass.

    Works at any slip: with slip the profile jumps at the contact row; without slip it has
    a kink there (the road's parallax gradient differs from the turning tyre's). When it
    has neither, the two velocities agree near the contact and the row hardly matters.
    """
    if y.size < 2 * min_side:
        return None
    order = np.argsort(y, kind="stable")
    y, v = y[order], v[order]
    keep = np.ones(y.size, bool)
    best_row: float | None = None
    for _ in range(2):
        ys, vs = y[keep], v[keep]
        if ys.size < 2 * min_side:
            return best_row
        total, rows = _split_sse(ys, vs)
        total[:min_side] = np.inf
        total[-min_side:] = np.inf
        i = int(np.argmin(total))
        if not np.isfinite(total[i]):
            return best_row
        best_row = float(rows[i])
        # Trim points far from their side's line (mismatches, road seen beside the tyre).
        res = np.empty(ys.size)
        for sl in (slice(0, i), slice(i, ys.size)):
            yy, vv = ys[sl], vs[sl]
            b, a = np.polyfit(yy, vv, 1)
            res[sl] = vv - (a + b * yy)
        mad = float(np.median(np.abs(res))) * 1.4826 + 1e-9
        new_keep = np.zeros(y.size, bool)
        new_keep[np.flatnonzero(keep)] = np.abs(res) < 3 * mad
        keep = new_keep
    return best_row

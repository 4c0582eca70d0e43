"""Step 6: the tyre-road contact point's row, filtered as in eq. 7.

The new estimate `Rbar_y` comes from the two clusters: the paper takes the point halfway
between their vertical centres ("midpoint"); "boundary" takes the row that best separates
tyre points (above) from road points (below), which does not depend on how the keypoints
are spread inside each cluster; "changepoint" fits the velocity profile; "dense" (the
default, `dense_contact`) compares every pixel near the tyre's lower edge with the road's
and the tyre's motion models and finds the flat bottom of the tyre's silhouette: the
contact chord. The clusters' rows are ambiguous near the edge (tracking windows there
straddle both surfaces and are rejected or biased), and a pixel of row is ~0.3 slip
points on the synthetic scenes; the dense edge is found to ~0.5 px RMS. Any estimate
feeds `R_y <- R_y + c (Rbar_y - R_y)`, and `R_y` places the windows of the next frame.
Its history is the rolling-radius signal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure import _dense_kernels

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
        #: px/s: how fast the row moved in the last pair (set by the estimator), used once by
        #: `predict`
        self.rate_px_s: float | None = None
        self.t_ns: int | None = None  # the frame time y_px refers to (`predict`)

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
        return self.apply(estimate)

    def predict(self, t_ns: int) -> float:
        """R_y carried to frame time `t_ns` at the last pair's rate: the bounce moves the
        row by px per frame, and eq. 7 alone follows a moving row (1 - c) / c updates
        late. The rate counts once: after a pair that did not measure one, the row stays
        (a stale rate would carry it off). At most `max_step_px` per call."""
        rate, self.rate_px_s = self.rate_px_s, None
        if rate is not None and self.t_ns is not None and math.isfinite(rate):
            step = rate * (t_ns - self.t_ns) * 1e-9
            self.y_px += max(-self.max_step_px, min(self.max_step_px, step))
        self.t_ns = t_ns
        return self.y_px

    def relocate(self, y_px: float) -> None:
        """Start again from a row found elsewhere (`rigd.measure.locate`)."""
        self.y_px = float(y_px)
        self.rate_px_s = None

    def apply(self, estimate: float | None) -> float:
        """Eq. 7 with a new estimate made elsewhere (e.g. `dense_contact`)."""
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


@dataclass(frozen=True, slots=True)
class DenseContact:
    """The contact row found from every pixel near the tyre's lower edge."""

    y_px: float  # row of the contact chord (frame t)
    x_px: float  # its centre column
    spread_px: float  # robust spread (1.4826 MAD) of the chord blocks' rows
    n_blocks: int  # blocks on the chord
    block_x_px: FloatArray  # every block's centre column ...
    block_y_px: FloatArray  # ... and its boundary row (NaN: no clear boundary)
    chord: npt.NDArray[np.bool_]  # the blocks on the chord


def _warp(img1: npt.NDArray[np.uint8], h: FloatArray, x0: int, y0: int, w: int,
          hgt: int) -> npt.NDArray[np.uint8]:
    """img1 sampled at H p for every pixel p of the region (x0, y0, w, hgt) of frame t."""
    t = np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    out = cv2.warpPerspective(img1, h @ t, (w, hgt),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, np.uint8)


def _leaves_image(h: FloatArray, x0: int, y0: int, block_px: int, nb: int, hgt: int,
                  image_hw: tuple[int, int]) -> npt.NDArray[np.bool_]:
    """Per column block of the band (x0, y0, nb * block_px, hgt): whether `h` takes one of
    its corners out of the image (a homography keeps a rectangle's image within its
    corners' hull, short of the horizon)."""
    left = x0 + np.arange(nb, dtype=np.float64) * block_px
    xs = np.concatenate([left, left + block_px - 1])  # each block's first and last column
    corners = np.array([(x, y) for y in (y0, y0 + hgt - 1) for x in xs], np.float64)
    q = corners @ h[:, :2].T + h[:, 2]
    w = q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        qx, qy = q[:, 0] / w, q[:, 1] / w
    h_img, w_img = image_hw
    inside = (w > 0) & (qx >= 0) & (qx <= w_img - 1) & (qy >= 0) & (qy <= h_img - 1)
    # rows: top / bottom corners; columns: first columns, then last columns, per block
    return np.asarray(~inside.reshape(4, nb).all(axis=0), np.bool_)


def dense_contact(img0: npt.NDArray[np.uint8], img1: npt.NDArray[np.uint8],
                  h_road: FloatArray, h_tyre: FloatArray, *, rows: tuple[float, float],
                  cols: tuple[float, float], block_px: int = 16, min_side_px: int = 4,
                  chord_tol_px: float = 3.0, in_image_only: bool = False
                  ) -> DenseContact | None:
    """Where the tyre's motion stops explaining the image and the road's starts.

    Every pixel p of frame t in the band is compared with frame t+k at the road's
    prediction H_road p and at the tyre's H_tyre p; per column block, the row that best
    splits "tyre explains better" (above) from "road explains better" (below) is the
    tyre's lower edge in that block. Beside the contact patch the edge curves up (the
    road seen there lies behind the contact line), so the contact chord is the flat bottom
    of that silhouette: the blocks within `chord_tol_px` of the lowest edge row that
    several blocks share (`_dense_kernels.contact_chord`).

    Unlike the clusters' rows this does not depend on where keypoints happen to be, nor
    on the points within a tracking window of the edge (which straddle both surfaces):
    at any slip the two models differ on each side (at zero slip by the surfaces'
    different velocity gradients), so the sign of the residual difference flips at the
    edge.

    `in_image_only`: a block that either motion carries (in part) out of frame t+k has no
    boundary: it was compared with the warp's replicated border, not with the surface.
    (Taken in the first pair's search over the whole image, `rigd.measure.locate`. In the
    windows' search too it cut the fast end's RMS error, but 200 px a frame lost valid
    pairs in 7 of 60 seeds, 88 -> 19 % in one, and a sample 6 points off was valid.)
    """
    if img0.dtype != np.uint8 or img1.dtype != np.uint8:
        raise ValueError(f"dense_contact needs 8-bit images, not {img0.dtype}, {img1.dtype}")
    h_img, w_img = img0.shape[:2]
    y0 = max(0, math.floor(rows[0]))
    y1 = min(h_img, math.ceil(rows[1]))
    nb = int((min(w_img, cols[1]) - max(0.0, cols[0])) // block_px)
    if y1 - y0 < 2 * min_side_px + 2 or nb < 1:
        return None
    x0 = int(max(0.0, cols[0]))
    w = nb * block_px
    hgt = y1 - y0
    # Per pixel, (road residual)^2 - (tyre residual)^2: > 0 where the tyre's motion explains
    # it better; per block and cut row, the sum above the cut minus the sum below; the
    # best cut per block, where the sums' signs say it is clear (_dense_kernels: one pass).
    # Cuts 0..hgt; not within min_side_px of either end (as slices count them).
    cuts = range(hgt + 1)
    cut_lo, cut_hi = len(cuts[:min_side_px]), hgt + 1 - len(cuts[-min_side_px:])
    block_y = _dense_kernels.contact_blocks(np.ascontiguousarray(img0), y0, x0,
                                            _warp(img1, h_road, x0, y0, w, hgt),
                                            _warp(img1, h_tyre, x0, y0, w, hgt),
                                            block_px, cut_lo, cut_hi)
    block_x = (x0 + (np.arange(nb) + 0.5) * block_px).astype(np.float64)
    if in_image_only:
        leaves = _leaves_image(h_road, x0, y0, block_px, nb, hgt, (h_img, w_img))
        leaves |= _leaves_image(h_tyre, x0, y0, block_px, nb, hgt, (h_img, w_img))
        block_y = np.where(leaves, np.nan, block_y)
    n_chord, y, x, spread, chord = _dense_kernels.contact_chord(block_x, block_y,
                                                                    float(chord_tol_px))
    if n_chord == 0:
        return None
    return DenseContact(y, x, spread, n_chord, block_x, block_y, chord)

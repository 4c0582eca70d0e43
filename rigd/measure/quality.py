"""Step 10's inputs that need the images or the motions: the contact row's standard error
and the slip's sensitivity to it, and the tyre speed's correction from the rows just above
its edge (a bulged sidewall is not a plane). The validity gates themselves stay with the
sample in `estimator`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure import _dense_kernels
from rigd.measure.contact import DenseContact
from rigd.measure.homography import transfer
from rigd.measure.motion import SurfaceMotion

Image = npt.NDArray[np.uint8]
FloatArray = npt.NDArray[np.float64]


def contact_sigma(road_motion: SurfaceMotion | None,
                  tyre_motion: SurfaceMotion | None, dense: DenseContact | None,
                  x_c: float, r: float, dt: float, v_tyre: float, v_road: float, *,
                  contact_gain: float, last_innovation_px: float) -> tuple[float, float]:
    """(standard error of the contact row used, |d slip / d row|).

    The slip depends on the row through the surfaces' different velocity gradients
    (the road's parallax, the tyre's rotation): ds/dR = (g_t v_r - g_r v_t) / v_r^2. The
    row's error: the spread of the chord's blocks over their number, and the part of
    the latest innovation the eq. 7 filter has not followed yet."""
    if road_motion is None or tyre_motion is None or v_road == 0.0 or dt <= 0:
        return math.inf, 0.0

    def grad(mo: SurfaceMotion) -> float:
        up = mo.displacement_at((x_c, r - 1.0))[0]
        down = mo.displacement_at((x_c, r + 1.0))[0]
        return 0.5 * (down - up) / dt

    sens = abs(grad(tyre_motion) * v_road - grad(road_motion) * v_tyre) / v_road**2
    if dense is None:
        return math.inf, sens
    measured = dense.spread_px / math.sqrt(max(dense.n_blocks, 1))
    lag = (1.0 - contact_gain) * abs(last_innovation_px)
    # a chord of one block has no spread: at least half a pixel (the cut's resolution)
    return math.hypot(max(measured, 0.5), lag), sens


def edge_correction(img0: Image, img1: Image, motion: SurfaceMotion, dense: DenseContact,
                    r: float, side: int, *, block_px: int, edge_rows_px: int,
                    r_next: float | None = None) -> tuple[float, float] | None:
    """The surface's residual displacement at the contact row, measured on the rows
    just above (side -1) or below (+1) the edge in the chord's columns and extrapolated
    linearly to the edge: (residual px, its standard error px). `r_next`: the contact
    row in frame t+k (default `r`).

    Only pixels whose surface is still on its side of the edge in frame t+k count. The
    tyre turns: the part of the chord ahead of the contact moves down, into the patch,
    where the road hides it (a point 60 px ahead at 0.16 rad per frame sinks by 10 px).
    Compared with the road that shows there in frame t+k, those pixels pull the shift
    towards the road's motion: +2 % of the tyre's speed, and noise, before this mask."""
    ok = dense.chord
    if not ok.any():
        return None
    half = 0.5 * block_px
    x0 = int(dense.block_x_px[ok].min() - half)
    x1 = int(dense.block_x_px[ok].max() + half)
    gap = 2  # rows next to the edge mix both surfaces (interpolation, blur)
    offs = np.arange(gap + 1, gap + 1 + edge_rows_px)
    rows = np.round(r + side * offs).astype(np.int_)
    edge_next = (r if r_next is None or not math.isfinite(r_next) else r_next) + side * gap
    shift, weight = edge_shift_profile(img0, img1, motion.H, rows, (x0, x1),
                                       stay_side=(side, edge_next))
    # over the rows with a shift, weighted by their squared gradients: the residual at the
    # edge (y = r) and its standard error from the fit's residuals
    n_rows, c0, se = _dense_kernels.edge_line_fit(rows, shift, weight, float(r))
    if n_rows < 4:
        return None
    return float(c0), float(se)


def edge_shift_profile(img0: npt.NDArray[np.uint8], img1: npt.NDArray[np.uint8],
                       h: FloatArray, rows: npt.NDArray[np.int_], cols: tuple[int, int],
                       stay_side: tuple[int, float] | None = None
                       ) -> tuple[FloatArray, FloatArray]:
    """Horizontal residual displacement (px) of each image row against a motion model.
    `stay_side` (side, row): only the pixels p whose H p lies above (side -1) or below
    (+1) that row count (the surface is still visible there in frame t+k).

    Frame t+k is sampled at H p for the pixels p of each row; the residual shift d that
    remains solves I1(H p + d) = I0(p) in least squares over the row (three Gauss-Newton
    steps from zero). Returns (shift, weight =
    sum of squared gradients) per row. Used where the model is only approximately right:
    the sidewall bulges, so its motion is not exactly a homography, and its speed at the
    contact curves away from what points higher up predict; the rows just above the edge
    measure it directly, with every pixel."""
    x0, x1 = cols
    w = x1 - x0
    out = np.full(rows.size, np.nan)
    weight = np.zeros(rows.size)
    if w < 8 or rows.size == 0:
        return out, weight
    y0 = int(rows.min())
    hgt = int(rows.max()) - y0 + 1
    if y0 < 1 or y0 + hgt + 1 > img0.shape[0] or x0 < 1 or x1 + 1 > img0.shape[1]:
        return out, weight
    if img0.dtype != np.uint8 or img1.dtype != np.uint8:
        raise ValueError(f"edge_shift_profile needs 8-bit images, not {img0.dtype}, "
                         f"{img1.dtype}")
    # one spare column each side: base column j + 1 is image column x0 + j
    t = np.array([[1.0, 0.0, x0 - 1], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    # H, then the current per-row shift: frame t+k warped once, then resampled along each
    # row (_dense_kernels.edge_shifts: three Gauss-Newton steps, as cv2.remap would).
    base = cv2.warpPerspective(img1, h @ t, (w + 2, hgt),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
    use = np.ones((hgt, w), np.uint8)
    if stay_side is not None:
        side, edge = stay_side
        xs, ys = np.meshgrid(np.arange(x0, x1, dtype=np.float64),
                             np.arange(y0, y0 + hgt, dtype=np.float64))
        y_next = transfer(h, np.column_stack([xs.ravel(), ys.ravel()]))[:, 1]
        use = ((y_next.reshape(hgt, w) - edge) * side >= 0.0).astype(np.uint8)
    shift, weight = _dense_kernels.edge_shifts(np.ascontiguousarray(img0), y0, x0,
                                               np.asarray(base, np.uint8), 3, use)
    idx = rows - y0
    return shift[idx], weight[idx]


class EdgeCorrectionFilter:
    """The edge-row correction as a fraction of the tyre's speed, averaged over the pairs.

    The correction is geometry (the bulged sidewall's depth against the plane its
    homography fits), so as a fraction of the speed it changes slowly, while one pair's
    measurement of it is noisy: on a 22 mm bulge 0.8 % of the speed, more than the
    homography's own scatter (0.4 %). An exponential average with gain `gain` keeps
    sqrt(gain / (2 - gain)) of that noise (1: each pair's own, as measured)."""

    def __init__(self, gain: float) -> None:
        self.gain = gain
        self.fraction: float | None = None  # the averaged correction / tyre speed
        self._var = 0.0  # its variance, from the pairs' standard errors

    def update(self, fraction: float, se: float) -> None:
        if not (math.isfinite(fraction) and math.isfinite(se)):
            return
        if self.fraction is None:  # one pair: its own value and error
            self.fraction, self._var = fraction, se * se
            return
        g = self.gain
        self.fraction += g * (fraction - self.fraction)
        # (tends to g / (2 - g) of one pair's variance: the first pairs' errors are not
        # understated while the average still rests on a few)
        self._var = (1.0 - g) ** 2 * self._var + g * g * se * se

    @property
    def se(self) -> float:
        """Standard error of `fraction`."""
        return math.sqrt(self._var)


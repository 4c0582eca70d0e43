"""Step 10's inputs that need the images or the motions: the contact row's standard error
and the slip's sensitivity to it, and the tyre speed's correction from the rows just above
its edge (a bulged sidewall is not a plane). The validity gates themselves stay with the
sample in `estimator`.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from rigd.measure.contact import DenseContact
from rigd.measure.motion import SurfaceMotion, edge_shift_profile

Image = npt.NDArray[np.uint8]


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
                    r: float, side: int, *, block_px: int, chord_tol_px: float,
                    edge_rows_px: int) -> tuple[float, float] | None:
    """The surface's residual displacement at the contact row, measured on the rows
    just above (side -1) or below (+1) the edge in the chord's columns and extrapolated
    linearly to the edge: (residual px, its standard error px)."""
    ok = np.isfinite(dense.block_y_px) & (np.abs(dense.block_y_px - dense.y_px)
                                          <= chord_tol_px)
    if not ok.any():
        return None
    half = 0.5 * block_px
    x0 = int(dense.block_x_px[ok].min() - half)
    x1 = int(dense.block_x_px[ok].max() + half)
    gap = 2  # rows next to the edge mix both surfaces (interpolation, blur)
    offs = np.arange(gap + 1, gap + 1 + edge_rows_px)
    rows = np.round(r + side * offs).astype(np.int_)
    shift, weight = edge_shift_profile(img0, img1, motion.H, rows, (x0, x1))
    good = np.isfinite(shift) & (weight > 0)
    if good.sum() < 4:
        return None
    y, d, wt = rows[good].astype(np.float64), shift[good], weight[good]
    a = np.column_stack([np.ones(y.size), y - r])
    sw = np.sqrt(wt / wt.mean())
    coef, *_ = np.linalg.lstsq(a * sw[:, None], d * sw, rcond=None)
    res = (d - a @ coef) * sw
    dof = max(y.size - 2, 1)
    cov = np.linalg.pinv((a * sw[:, None]).T @ (a * sw[:, None])) * float(res @ res) / dof
    return float(coef[0]), math.sqrt(max(float(cov[0, 0]), 0.0))

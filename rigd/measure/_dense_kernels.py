"""The per-pixel arithmetic of the dense steps (contact row, edge correction), compiled.

`contact.dense_contact` and `quality.edge_shift_profile` made a dozen numpy passes over
a few thousand to thirty thousand pixels per pair (temporaries, small reductions, three
`cv2.remap` calls); here each is one pass, and the small statistics after it (the
chord's median, the edge line's fit) one call. The warps by the homographies stay with
`cv2.warpPerspective` (OpenCV's values, already vectorised). The results are the numbers
the numpy code gave, bit for bit (tests/test_dense_kernels.py keeps that code as the
reference), except the edge line's fit, a closed-form solve instead of LAPACK's SVD
(equal to rounding, ~1e-15 px):

* `contact_blocks`: every per-pixel value is an integer, |e_r^2 - e_t^2| <= 255^2, and a
  block's sum of up to 258 of them stays below 2^24: exact in float32 in any order; the
  column cumulative sum is float32 in row order, as `np.cumsum` does it.
* `contact_chord`: rows and columns are multiples of 0.5, medians and means exact.
* `edge_shifts`: the row sums are float32 in numpy's pairwise order (`_pairwise_sum`).
  The resampling along a row is what OpenCV 5.1's `cv2.remap` INTER_LINEAR computes for
  a float32 image and float32 maps (measured: no 1/32 px weight table any more, but
  a + f (b - a) rounded once to float32, a fused multiply-add, f = x - floor x; border
  replicated; integer rows: vertical weight 0). The base image holds integers 0..255 and
  f is a multiple of 2^-24, so a + f (b - a) is exact in float64 and its one rounding
  to float32 is the fused multiply-add's. (An OpenCV that rounds twice would differ in
  the last bit; test_row_resampling_is_cv2_remap says so if OpenCV's arithmetic changes.)

`warm_up()` compiles (or loads, `cache=True`) the signatures the callers use, before
the first frame. `nogil`: the feature workers keep running meanwhile.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

_F32 = np.float32
# Unsigned indices in the inner loops: numba wraps negative signed indices around, a
# select per access that keeps LLVM from vectorising (2x on the sums).
_U = np.uintp


@numba.njit(cache=True, nogil=True)
def contact_blocks(img0: npt.NDArray[np.uint8], y0: int, x0: int,
                   w_road: npt.NDArray[np.uint8], w_tyre: npt.NDArray[np.uint8],
                   block_px: int, cut_lo: int, cut_hi: int) -> npt.NDArray[np.float64]:
    """Per column block of the band of frame t at (x0, y0) the size of the warps, the row
    of the best tyre-above / road-below cut among cuts cut_lo..cut_hi - 1 (y0 + cut -
    0.5), or NaN where the cut is not clear: `dense_contact`'s per-block search.
    `w_road` / `w_tyre` are frame t+k sampled at each model's prediction."""
    hgt, w = w_road.shape
    nb = w // block_px
    # per row and block: sum of (road residual)^2 - (tyre residual)^2, each an integer of
    # magnitude <= 255^2: exact in float32 in any order up to 258 terms; numpy's float32
    # pairwise order beyond (a block that wide is not a useful setting, but the same).
    per_block = np.empty((hgt, nb), np.float32)
    diff = np.empty(block_px, np.float32)
    for i in range(hgt):
        ui = _U(i)
        ri = _U(y0 + i)
        for b in range(nb):
            c0 = b * block_px
            if block_px <= 258:
                s = 0
                for j in range(c0, c0 + block_px):
                    uj = _U(j)
                    p = np.int32(img0[ri, _U(x0 + j)])
                    er = p - np.int32(w_road[ui, uj])
                    et = p - np.int32(w_tyre[ui, uj])
                    s += int(er * er - et * et)
                per_block[i, b] = _F32(s)
            else:
                for j in range(block_px):
                    p = np.int32(img0[ri, _U(x0 + c0 + j)])
                    er = p - np.int32(w_road[ui, _U(c0 + j)])
                    et = p - np.int32(w_tyre[ui, _U(c0 + j)])
                    diff[j] = _F32(er * er - et * et)
                per_block[i, b] = _pairwise_sum(diff)
    out = np.full(nb, np.nan)
    above = np.empty(hgt + 1)
    for b in range(nb):
        run = _F32(0.0)  # np.cumsum of float32 rows: float32, in row order
        above[0] = 0.0
        for i in range(hgt):
            run = _F32(run + per_block[i, b])
            above[i + 1] = run
        total = above[hgt]
        best = -math.inf
        cut = 0  # (no cut allowed: np.argmax over -inf scores, row 0)
        for i in range(cut_lo, cut_hi):
            score = 2.0 * above[i] - total  # sum above the cut minus sum below it
            if score > best:  # the first of equal maxima, as np.argmax
                best = score
                cut = i
        sum_above = above[cut]
        if sum_above > 0 and total - sum_above < 0:
            out[b] = y0 + cut - 0.5
    return out


@numba.njit(cache=True, nogil=True)
def _median(v: npt.NDArray[np.float64]) -> float:
    """np.median of a non-empty array (the middle two's mean, (a + b) / 2, as numpy)."""
    s = np.sort(v)
    n = s.size
    if n % 2:
        return float(s[n // 2])
    return float((s[n // 2 - 1] + s[n // 2]) / 2.0)


@numba.njit(cache=True, nogil=True)
def contact_chord(block_x: npt.NDArray[np.float64], block_y: npt.NDArray[np.float64],
                  chord_tol_px: float, min_support: int = 3
                  ) -> tuple[int, float, float, float, npt.NDArray[np.bool_]]:
    """The flat bottom of the blocks' edge rows (NaN: no clear edge): the blocks within
    `chord_tol_px` of the lowest edge row that `min_support` blocks share (itself
    included, within the tolerance), so that a dip of a block or two under the chord
    (texture, a shadow) does not take the chord's place, as the lowest rows alone would
    let it; with no row that well supported, the second lowest (robust to one stray
    block). Returns (their number, median row, mean column, 1.4826 MAD of the rows (inf
    for one block), the blocks on it); 0 blocks: fewer than two clear ones. The rows and
    columns are multiples of 0.5, so every median, mean and sum here is exact."""
    nb = block_y.size
    chord = np.zeros(nb, np.bool_)
    by = block_y[np.isfinite(block_y)]
    if by.size < 2:
        return 0, math.nan, math.nan, math.nan, chord
    order = np.sort(by)[::-1]  # lowest edge (largest row) first
    peak = order[1] if by.size >= 3 else order[0]
    for cand in order:
        support = 0
        for v in by:
            if abs(v - cand) <= chord_tol_px:
                support += 1
        if support >= min_support:
            peak = cand
            break
    n = 0
    sum_x = 0.0
    yc = np.empty(nb)
    for b in range(nb):
        yb = block_y[b]
        if yb >= peak - chord_tol_px and yb <= peak + chord_tol_px:  # (NaN: neither)
            chord[b] = True
            yc[n] = yb
            sum_x += block_x[b]
            n += 1
    yc = yc[:n]
    y = _median(yc)
    spread = 1.4826 * _median(np.abs(yc - y)) if n > 1 else math.inf
    return n, y, sum_x / n, spread, chord


@numba.njit(cache=True, nogil=True)
def _pairwise_block(x: npt.NDArray[np.float32], lo: int, n: int) -> np.float32:
    """numpy's float32 pairwise sum of x[lo:lo + n] for n <= 128: 8 running sums."""
    if n < 8:
        res = _F32(0.0)
        for i in range(lo, lo + n):
            res = _F32(res + x[_U(i)])
        return res
    b = _U(lo)
    r0, r1, r2, r3 = x[b], x[b + _U(1)], x[b + _U(2)], x[b + _U(3)]
    r4, r5, r6, r7 = x[b + _U(4)], x[b + _U(5)], x[b + _U(6)], x[b + _U(7)]
    i = 8
    stop = n - n % 8
    while i < stop:
        p = _U(lo + i)
        r0 = _F32(r0 + x[p])
        r1 = _F32(r1 + x[p + _U(1)])
        r2 = _F32(r2 + x[p + _U(2)])
        r3 = _F32(r3 + x[p + _U(3)])
        r4 = _F32(r4 + x[p + _U(4)])
        r5 = _F32(r5 + x[p + _U(5)])
        r6 = _F32(r6 + x[p + _U(6)])
        r7 = _F32(r7 + x[p + _U(7)])
        i += 8
    res = _F32(_F32(_F32(r0 + r1) + _F32(r2 + r3)) + _F32(_F32(r4 + r5) + _F32(r6 + r7)))
    while i < n:
        res = _F32(res + x[_U(lo + i)])
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _half(n: int) -> int:
    """Where numpy splits a pairwise sum of n > 128 terms: half, down to a multiple of 8."""
    return n // 2 - (n // 2) % 8


# numpy's halving above 128 terms, one level per function up to n terms (a level takes
# up to twice the one below, less 8); written out: numba's cache mishandles recursion.

@numba.njit(cache=True, nogil=True)
def _pairwise_240(x: npt.NDArray[np.float32], lo: int, n: int) -> np.float32:
    if n <= 128:
        return _pairwise_block(x, lo, n)
    n2 = _half(n)
    return _F32(_pairwise_block(x, lo, n2) + _pairwise_block(x, lo + n2, n - n2))


@numba.njit(cache=True, nogil=True)
def _pairwise_464(x: npt.NDArray[np.float32], lo: int, n: int) -> np.float32:
    if n <= 240:
        return _pairwise_240(x, lo, n)
    n2 = _half(n)
    return _F32(_pairwise_240(x, lo, n2) + _pairwise_240(x, lo + n2, n - n2))


@numba.njit(cache=True, nogil=True)
def _pairwise_912(x: npt.NDArray[np.float32], lo: int, n: int) -> np.float32:
    if n <= 464:
        return _pairwise_464(x, lo, n)
    n2 = _half(n)
    return _F32(_pairwise_464(x, lo, n2) + _pairwise_464(x, lo + n2, n - n2))


@numba.njit(cache=True, nogil=True)
def _pairwise_1808(x: npt.NDArray[np.float32], lo: int, n: int) -> np.float32:
    if n <= 912:
        return _pairwise_912(x, lo, n)
    n2 = _half(n)
    return _F32(_pairwise_912(x, lo, n2) + _pairwise_912(x, lo + n2, n - n2))


@numba.njit(cache=True, nogil=True)
def _pairwise_3600(x: npt.NDArray[np.float32], lo: int, n: int) -> np.float32:
    if n <= 1808:
        return _pairwise_1808(x, lo, n)
    n2 = _half(n)
    return _F32(_pairwise_1808(x, lo, n2) + _pairwise_1808(x, lo + n2, n - n2))


@numba.njit(cache=True, nogil=True)
def _pairwise_7184(x: npt.NDArray[np.float32], lo: int, n: int) -> np.float32:
    if n <= 3600:
        return _pairwise_3600(x, lo, n)
    n2 = _half(n)
    return _F32(_pairwise_3600(x, lo, n2) + _pairwise_3600(x, lo + n2, n - n2))


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(x: npt.NDArray[np.float32]) -> np.float32:
    """numpy's float32 pairwise summation of x (the order `ndarray.sum` adds a contiguous
    row in): blocks of at most 128 terms, longer ranges halved and the halves added."""
    n = x.size
    # the shallowest level that takes n: each call costs ~15 ns (reference counts)
    if n <= 128:
        return _pairwise_block(x, 0, n)
    if n <= 240:
        return _pairwise_240(x, 0, n)
    if n <= 464:
        return _pairwise_464(x, 0, n)
    if n <= 912:
        return _pairwise_912(x, 0, n)
    if n <= 1808:
        return _pairwise_1808(x, 0, n)
    if n <= 3600:
        return _pairwise_3600(x, 0, n)
    if n <= 7184:
        return _pairwise_7184(x, 0, n)
    raise ValueError("_pairwise_sum: more than 7184 terms")


@numba.njit(cache=True, nogil=True)
def _resample_row(row: npt.NDArray[np.uint8], s32: np.float32,
                  out: npt.NDArray[np.float32]) -> None:
    """out[j] = row at x = float32(j + 1) + s32, linearly interpolated, the border
    replicated: cv2.remap's value (see the module's docstring)."""
    w = out.size
    last = row.size - 1
    if s32 >= last:  # every x beyond the last column
        out[:] = _F32(row[last])
        return
    if s32 <= -(w + 1):  # every x before the first
        out[:] = _F32(row[0])
        return
    # Here |s32| < w + 2: x lies in [m, m + 1] for m = j + c, and f = x - m is exact (by
    # Sterbenz, or x is a multiple of 2^-23 where it is not). f = 1 (x rounded up to
    # m + 1) gives row[m + 1] exactly, as remap's floor(x) = m + 1 with weight 0 does.
    c = int(np.floor(s32)) + 1
    lo = min(max(-c, 0), w)  # j in [lo, hi): m >= 0 and m + 1 <= last, no clamping
    hi = max(min(last - c, w), lo)
    for j in range(lo, hi):
        m = j + c
        f = _F32(_F32(_F32(j + 1) + s32) - _F32(m))
        v0 = np.float64(row[_U(m)])
        v1 = np.float64(row[_U(m + 1)])
        out[_U(j)] = _F32(v0 + np.float64(f) * (v1 - v0))  # exact in float64: one rounding
    for j in range(w):
        if lo <= j < hi:
            continue
        m = j + c
        f = _F32(_F32(_F32(j + 1) + s32) - _F32(m))
        v0 = np.float64(row[min(max(m, 0), last)])
        v1 = np.float64(row[min(max(m + 1, 0), last)])
        out[j] = _F32(v0 + np.float64(f) * (v1 - v0))


@numba.njit(cache=True, nogil=True)
def edge_shifts(img0: npt.NDArray[np.uint8], y0: int, x0: int, base: npt.NDArray[np.uint8],
                iterations: int, use: npt.NDArray[np.uint8]
                ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per row of frame t's region at (x0, y0) the size of `base` less two columns, the
    horizontal shift d solving base(x + 1 + d) = img0(x0 + x) by Gauss-Newton from 0
    (`iterations` steps), and the last step's sum of squared gradients:
    `edge_shift_profile`'s loop. `base` (hgt, w + 2, w >= 2) is frame t+k warped by the
    model with one spare column each side; pixels with `use` (hgt, w) 0 count for nothing
    (all 1: the same sums to the bit, zeros add nothing to a pairwise sum)."""
    hgt = base.shape[0]
    w = base.shape[1] - 2
    shift = np.zeros(hgt)
    weight = np.zeros(hgt)
    warped = np.empty(w, np.float32)
    gg = np.empty(w, np.float32)
    ge = np.empty(w, np.float32)
    half = _F32(0.5)
    tiny = _F32(1e-9)
    for _ in range(iterations):
        for i in range(hgt):
            _resample_row(base[i], _F32(shift[i]), warped)
            # np.gradient: one-sided at the ends, central (halved: exact) inside
            g = _F32(warped[1] - warped[0])
            ri = _U(y0 + i)
            e = _F32(warped[0] - _F32(img0[ri, _U(x0)]))
            gg[0], ge[0] = _F32(g * g), _F32(g * e)
            for j in range(1, w - 1):
                uj = _U(j)
                g = _F32(_F32(warped[uj + _U(1)] - warped[uj - _U(1)]) * half)
                e = _F32(warped[uj] - _F32(img0[ri, _U(x0 + j)]))
                gg[uj] = _F32(g * g)
                ge[uj] = _F32(g * e)
            g = _F32(warped[w - 1] - warped[w - 2])
            e = _F32(warped[w - 1] - _F32(img0[ri, _U(x0 + w - 1)]))
            gg[w - 1], ge[w - 1] = _F32(g * g), _F32(g * e)
            for j in range(w):
                if use[i, j] == 0:
                    gg[_U(j)] = _F32(0.0)
                    ge[_U(j)] = _F32(0.0)
            den = _F32(_F32(0.0) + _pairwise_sum(gg))
            num = _F32(_F32(0.0) + _pairwise_sum(ge))
            step = _F32(-num / max(den, tiny)) if den > 0 else _F32(0.0)
            shift[i] = shift[i] + np.float64(step)
            weight[i] = np.float64(den)
    return shift, weight


@numba.njit(cache=True, nogil=True)
def edge_line_fit(rows: npt.NDArray[np.int_], d: npt.NDArray[np.float64],
                  wt: npt.NDArray[np.float64], r: float) -> tuple[int, float, float]:
    """The weighted least-squares line d = c0 + c1 (row - r) over the rows with a finite
    d and a positive weight wt (weights over their mean): (rows used, c0, its standard
    error from the residuals over n - 2 degrees of freedom); NaN for fewer than two
    distinct rows. Centred normal equations: the line an SVD solve gives, to rounding."""
    n = 0
    sum_w = 0.0
    for i in range(rows.size):
        if np.isfinite(d[i]) and wt[i] > 0:
            n += 1
            sum_w += wt[i]
    if n == 0:
        return 0, math.nan, math.nan
    mean_w = sum_w / n
    s0 = su = sd = 0.0
    for i in range(rows.size):
        if np.isfinite(d[i]) and wt[i] > 0:
            wi = wt[i] / mean_w
            s0 += wi
            su += wi * (rows[i] - r)
            sd += wi * d[i]
    u_bar = su / s0
    d_bar = sd / s0
    suu = sud = 0.0
    for i in range(rows.size):
        if np.isfinite(d[i]) and wt[i] > 0:
            wi = wt[i] / mean_w
            du = rows[i] - r - u_bar
            suu += wi * du * du
            sud += wi * du * (d[i] - d_bar)
    if not suu > 0:
        return n, math.nan, math.nan
    c1 = sud / suu
    c0 = d_bar - c1 * u_bar
    rss = 0.0
    for i in range(rows.size):
        if np.isfinite(d[i]) and wt[i] > 0:
            res = d[i] - c0 - c1 * (rows[i] - r)
            rss += wt[i] / mean_w * res * res
    var = rss / max(n - 2, 1)
    var0 = (1.0 / s0 + u_bar * u_bar / suu) * var
    return n, c0, math.sqrt(max(var0, 0.0))


def warm_up() -> None:
    """Compile (or load from the cache) the callers' signatures before the first frame:
    the frame t+k warps are OpenCV's (contiguous, writable); frame t as extracted, or as
    the camera delivered it (a read-only view of its buffer when not undistorted)."""
    img = np.zeros((40, 80), np.uint8)
    frozen = img.copy()
    frozen.flags.writeable = False
    warp = np.zeros((20, 64), np.uint8)
    for im in (img, frozen):
        rows = contact_blocks(im, 2, 3, warp, warp, 16, 4, 17)
        edge_shifts(im, 2, 3, np.zeros((20, 66), np.uint8), 3, np.ones((20, 64), np.uint8))
    contact_chord(np.arange(rows.size, dtype=np.float64), rows, 3.0)
    v = np.arange(5.0)
    edge_line_fit(np.arange(5), v, v + 1.0, 1.0)

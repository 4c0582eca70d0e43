"""Small per-pair steps compiled with numba: line fits (steps 7, 8), the keypoint selection
(step 2) and the clustering's normalisation (step 5).

Each of these is a few dozen numpy calls on 50-600 elements; at ~1-5 us of call overhead
apiece they cost 0.03-0.15 ms a call, several times a pair, against an ordered stage's
budget of a few ms. Compiled, each is one call. `nogil`: the feature workers keep running
meanwhile.

The results are numpy's: the elementwise arithmetic is the same (no fast-math, so no fused
multiply-adds), the means, medians and standard deviations add in numpy's order (pairwise
along a contiguous array, `_pairwise_sum`; row after row down the columns of an (N, D)
array), so the tolerance, the RANSAC candidates' inlier counts, the normalised features
and the keypoint selection are identical bit for bit. The exception is the least squares'
dot products: numpy hands them to BLAS, whose blocking depends on the CPU; here they add
in order, so a refitted line may differ in the last bits (~1e-15 relative; on the cached
scenes every inlier set and every sample stayed the same). tests/test_line_kernels.py
checks the kernels against their plain Python execution (`.py_func`) and the numpy code
they replace.

Compiled once per machine (`cache=True`, as `_agglomerate`); `warm_up()` compiles or
loads them before the first frame so that no frame pays for it.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

_PW_BLOCK = 128  # numpy's PW_BLOCKSIZE: below it, eight running sums


@numba.njit(cache=True, nogil=True)
def _pairwise_block(a: FloatArray, lo: int, n: int) -> float:
    """numpy's pairwise summation of a[lo:lo + n] for n <= 128: eight running sums."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    end8 = n - n % 8
    while i < end8:
        j = lo + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(a: FloatArray, lo: int, n: int) -> float:
    """sum(a[lo:lo + n]) added as numpy adds a contiguous float64 array: blocks of up to
    128 (`_pairwise_block`), longer runs halved (at a multiple of 8) and the halves' sums
    added. The halving is numpy's recursion, unrolled on explicit stacks: numba loads a
    recursive function from its cache wrongly (it crashed)."""
    if n <= _PW_BLOCK:
        return _pairwise_block(a, lo, n)
    # each halving keeps its parent on the stack: <= 2 entries per level, < 64 levels
    seg_lo = np.empty(128, np.int64)
    seg_n = np.empty(128, np.int64)
    halved = np.zeros(128, np.bool_)
    sums = np.empty(128)
    n_sums = 0
    seg_lo[0], seg_n[0] = lo, n
    top = 1
    while top:
        t = top - 1
        m = seg_n[t]
        if m <= _PW_BLOCK:
            sums[n_sums] = _pairwise_block(a, seg_lo[t], m)
            n_sums += 1
            top -= 1
        elif not halved[t]:
            halved[t] = True
            m2 = m // 2
            m2 -= m2 % 8
            # the right half below the left, so the left is summed first
            seg_lo[top], seg_n[top], halved[top] = seg_lo[t] + m2, m - m2, False
            seg_lo[top + 1], seg_n[top + 1], halved[top + 1] = seg_lo[t], m2, False
            top += 2
        else:
            sums[n_sums - 2] = sums[n_sums - 2] + sums[n_sums - 1]  # left + right
            n_sums -= 1
            top -= 1
    return sums[0]


@numba.njit(cache=True, nogil=True)
def _band(y: FloatArray, v: FloatArray, a: float, b: float, tol: float, mask: BoolArray) -> int:
    """mask = |v - (a + b y)| < tol; returns its count."""
    count = 0
    for p in range(y.shape[0]):
        inside = abs(v[p] - (a + b * y[p])) < tol
        mask[p] = inside
        if inside:
            count += 1
    return count


@numba.njit(cache=True, nogil=True)
def _count_band(y: FloatArray, v: FloatArray, a: float, b: float, tol: float) -> int:
    count = 0
    for p in range(y.shape[0]):
        if abs(v[p] - (a + b * y[p])) < tol:
            count += 1
    return count


@numba.njit(cache=True, nogil=True)
def _lsq_masked(y: FloatArray, v: FloatArray, mask: BoolArray, ym: FloatArray,
                vm: FloatArray) -> tuple[float, float, float, float, float, float]:
    """linefit._lsq(y[mask], v[mask]): (a, b, rms, slope_se, y_mean, s_yy); `ym`, `vm` are
    scratch of y's size."""
    n = 0
    for p in range(y.shape[0]):
        if mask[p]:
            ym[n] = y[p]
            vm[n] = v[p]
            n += 1
    y_mean = _pairwise_sum(ym, 0, n) / n if n else math.nan
    s_yy = 0.0
    for p in range(n):
        dy = ym[p] - y_mean
        s_yy += dy * dy
    v_mean = _pairwise_sum(vm, 0, n) / n if n else math.nan
    if s_yy <= 1e-9:
        ss = 0.0
        for p in range(n):
            r = vm[p] - v_mean
            ss += r * r
        return v_mean, 0.0, math.sqrt(ss / max(n - 1, 1)), math.inf, y_mean, 0.0
    s_yv = 0.0
    for p in range(n):
        s_yv += (ym[p] - y_mean) * (vm[p] - v_mean)
    b = s_yv / s_yy
    a = v_mean - b * y_mean
    ss = 0.0
    for p in range(n):
        r = vm[p] - (a + b * ym[p])
        ss += r * r
    sigma2 = ss / max(n - 2, 1)
    return a, b, math.sqrt(sigma2), math.sqrt(sigma2 / s_yy), y_mean, s_yy


@numba.njit(cache=True, nogil=True)
def ransac_line(y: FloatArray, v: FloatArray, tol: float, pairs: npt.NDArray[np.int64],
                has_previous: bool, previous_a: float, previous_b: float, min_points: int
                ) -> tuple[bool, BoolArray, float, float, float, float, float, float]:
    """linefit.fit_line's arithmetic after its random draw `pairs` (iterations, 2):
    (found, inliers, a, b, rms, slope_se, y_mean, s_yy); `found` False is its None.

    The previous line first, then the candidates in order, each kept only when it has
    strictly more inliers (the vectorised rule's first argmax that beats the previous);
    then the two least-squares refits and the final fit on the inliers."""
    n = y.shape[0]
    mask = np.zeros(n, np.bool_)
    best_count = 0
    best_a = best_b = 0.0
    have = False
    if has_previous:
        best_count = _count_band(y, v, previous_a, previous_b, tol)
        best_a, best_b, have = previous_a, previous_b, True
    for it in range(pairs.shape[0]):
        i, j = pairs[it, 0], pairs[it, 1]
        if y[i] == y[j]:  # one row: no line (NaN rows are tried, as numpy did)
            continue
        b = (v[j] - v[i]) / (y[j] - y[i])
        a = v[i] - b * y[i]
        count = _count_band(y, v, a, b, tol)
        if count > best_count:
            best_count, best_a, best_b, have = count, a, b, True
    if not have or best_count < min_points:
        return False, mask, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    _band(y, v, best_a, best_b, tol, mask)
    ym = np.empty(n)
    vm = np.empty(n)
    new_mask = np.empty(n, np.bool_)
    for _ in range(2):
        a, b, _rms, _se, _ym, _syy = _lsq_masked(y, v, mask, ym, vm)
        if _band(y, v, a, b, tol, new_mask) < min_points:
            break
        mask, new_mask = new_mask, mask
    a, b, rms, slope_se, y_mean, s_yy = _lsq_masked(y, v, mask, ym, vm)
    return True, mask, a, b, rms, slope_se, y_mean, s_yy


@numba.njit(cache=True, nogil=True)
def median_abs(v: FloatArray) -> float:
    """np.median(np.abs(v)) (NaN if any is NaN, as numpy's; v not empty)."""
    a = np.empty(v.shape[0])
    for p in range(v.shape[0]):
        if math.isnan(v[p]):
            return math.nan
        a[p] = abs(v[p])
    a.sort()
    half = a.shape[0] // 2
    if a.shape[0] % 2:
        return a[half]
    return (a[half - 1] + a[half]) / 2.0  # numpy: the mean of the two middle values


@numba.njit(cache=True, nogil=True)
def masked_mean_std(v: FloatArray, mask: BoolArray) -> tuple[float, float, int]:
    """(v[mask].mean(), v[mask].std(ddof=1), count), numpy's arithmetic (its std: the
    squared deviations from the mean, summed pairwise, over count - 1); the std is inf
    below two values, the mean NaN for none."""
    vm = np.empty(v.shape[0])
    n = 0
    for p in range(v.shape[0]):
        if mask[p]:
            vm[n] = v[p]
            n += 1
    if n == 0:
        return math.nan, math.inf, 0
    mean = _pairwise_sum(vm, 0, n) / n
    if n == 1:
        return mean, math.inf, 1
    for p in range(n):
        d = vm[p] - mean
        vm[p] = d * d
    return mean, math.sqrt(_pairwise_sum(vm, 0, n) / (n - 1)), n


@numba.njit(cache=True, nogil=True)
def select_in_window(points: FloatArray, x_lo: float, x_hi: float, y_lo: float, y_hi: float,
                     contact_y: float, max_road_points: int) -> npt.NDArray[np.int64]:
    """windows.select_keypoints' indices: points (N, 2) with x_lo <= x < x_hi and
    y_lo <= y < y_hi, in order; those below `contact_y` (the road) thinned to
    `max_road_points` (if positive) evenly in their order, as numpy's
    `linspace(0, n_road - 1, max_road_points).astype(int)` picks them."""
    n = points.shape[0]
    select = np.empty(n, np.int64)
    below = np.empty(n, np.bool_)
    m = 0
    n_below = 0
    for p in range(n):
        x = points[p, 0]
        y = points[p, 1]
        if x >= x_lo and x < x_hi and y >= y_lo and y < y_hi:
            select[m] = p
            is_below = y > contact_y
            below[m] = is_below
            if is_below:
                n_below += 1
            m += 1
    if not 0 < max_road_points < n_below:
        return select[:m].copy()
    # linspace: i * step (start 0), the last exactly the stop
    keep = np.zeros(n_below, np.bool_)
    stop = float(n_below - 1)
    if max_road_points > 1:
        step = stop / (max_road_points - 1)
        for i in range(max_road_points - 1):
            keep[int(i * step)] = True
        keep[n_below - 1] = True
    else:
        keep[0] = True
    out = np.empty(m - n_below + max_road_points, np.int64)
    k = 0
    r = 0
    for q in range(m):
        if below[q]:
            if keep[r]:
                out[k] = select[q]
                k += 1
            r += 1
        else:
            out[k] = select[q]
            k += 1
    return out[:k].copy()


@numba.njit(cache=True, nogil=True)
def normalise_columns(features: FloatArray, extra: FloatArray
                      ) -> tuple[FloatArray, FloatArray, bool]:
    """clustering.normalise for a C-contiguous (N > 0, D) `features`: (features - mean) / std
    per column (std below 1e-9 taken as 1), `extra` (M, D) scaled alike, and whether every
    value of both results is finite. numpy sums a C-contiguous array's columns row after
    row, so do these."""
    n, d = features.shape
    mean = np.zeros(d)
    for i in range(n):
        for c in range(d):
            mean[c] += features[i, c]
    for c in range(d):
        mean[c] /= n
    var = np.zeros(d)
    for i in range(n):
        for c in range(d):
            e = features[i, c] - mean[c]
            var[c] += e * e
    std = np.empty(d)
    for c in range(d):
        s = math.sqrt(var[c] / n)
        std[c] = 1.0 if s < 1e-9 else s
    finite = True
    out = np.empty((n, d))
    for i in range(n):
        for c in range(d):
            x = (features[i, c] - mean[c]) / std[c]
            out[i, c] = x
            finite &= math.isfinite(x)
    out_extra = np.empty(extra.shape)
    for i in range(extra.shape[0]):
        for c in range(d):
            x = (extra[i, c] - mean[c]) / std[c]
            out_extra[i, c] = x
            finite &= math.isfinite(x)
    return out, out_extra, finite


def warm_up() -> None:
    """Compile (or load from the cache) before the first frame."""
    y = np.array([0.0, 1.0, 2.0, 3.0])
    v = np.array([0.0, 1.0, 2.0, 10.0])
    ransac_line(y, v, 0.5, np.array([[0, 1], [1, 2]], np.int64), True, 0.0, 1.0, 2)
    median_abs(v)
    masked_mean_std(v, np.ones(4, np.bool_))
    select_in_window(np.column_stack([y, v]), 0.0, 3.0, 0.0, 3.0, 1.0, 1)
    normalise_columns(np.column_stack([y, v, y]), np.zeros((1, 3)))

"""The compiled dense steps (rigd/measure/_dense_kernels.py) give the numbers the numpy and
OpenCV code they replaced gave, on the inputs the estimator really passes them.

The replaced code is kept here, verbatim, as the reference (`_dense_contact_numpy`,
`_edge_shift_profile_numpy`, `_edge_fit_lstsq`). The inputs are recorded from a
`SlipEstimator` run on a rendered scene (the real functions are called; the recorder only
keeps their arguments), then varied (block sizes, band widths, row counts) so the kernels'
other paths run too. Equality is exact except for the edge correction's line fit, which
is a closed-form solve instead of LAPACK's (equal to rounding). The contact chord chosen
among the blocks is a newer rule than the replaced code's (the best-supported line at the
bottom, not the lowest rows): it is tested on its own (test_contact_chord_*).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest

import rigd.measure.estimator as estimator_module
from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from rigd.measure import _dense_kernels
from rigd.measure.config import MeasureConfig
from rigd.measure.contact import DenseContact, dense_contact
from rigd.measure.estimator import SlipEstimator
from rigd.measure.quality import edge_correction, edge_shift_profile

# -- the replaced code (as of 9c0bb96), the reference --------------------------------------


def _warp_numpy(img1: np.ndarray, h: np.ndarray, x0: int, y0: int, w: int,
                hgt: int) -> np.ndarray:
    t = np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    out = cv2.warpPerspective(img1, h @ t, (w, hgt),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, np.float32)


def _dense_contact_numpy(img0: np.ndarray, img1: np.ndarray, h_road: np.ndarray,
                         h_tyre: np.ndarray, *, rows: tuple[float, float],
                         cols: tuple[float, float], block_px: int = 16,
                         min_side_px: int = 4, chord_tol_px: float = 3.0,
                         in_image_only: bool = False
                         ) -> tuple[np.ndarray, np.ndarray] | None:
    """The per-block edge rows of the numpy code the kernel replaced (the chord chosen
    among them is tested apart: test_contact_chord_*)."""
    h_img, w_img = img0.shape[:2]
    y0 = max(0, math.floor(rows[0]))
    y1 = min(h_img, math.ceil(rows[1]))
    nb = int((min(w_img, cols[1]) - max(0.0, cols[0])) // block_px)
    if y1 - y0 < 2 * min_side_px + 2 or nb < 1:
        return None
    x0 = int(max(0.0, cols[0]))
    w = nb * block_px
    hgt = y1 - y0
    a = img0[y0:y1, x0:x0 + w].astype(np.float32)
    er = a - _warp_numpy(img1, h_road, x0, y0, w, hgt)
    et = a - _warp_numpy(img1, h_tyre, x0, y0, w, hgt)
    diff = er * er - et * et
    per_block = diff.reshape(hgt, nb, block_px).sum(axis=2)
    above = np.concatenate([np.zeros((1, nb)), np.cumsum(per_block, axis=0)], axis=0)
    total = above[-1]
    score = 2.0 * above - total
    score[:min_side_px] = -np.inf
    score[-min_side_px:] = -np.inf
    cut = np.argmax(score, axis=0)
    idx = np.arange(nb)
    sum_above = above[cut, idx]
    sum_below = total - sum_above
    clear = (sum_above > 0) & (sum_below < 0)
    # a block either motion takes (a corner) out of frame t+k has no evidence
    for h in (h_road, h_tyre) if in_image_only else ():
        for b in idx:
            xa, xb = x0 + b * block_px, x0 + (b + 1) * block_px - 1
            corners = np.array([[[xa, y0], [xb, y0], [xa, y1 - 1], [xb, y1 - 1]]], np.float64)
            q = cv2.perspectiveTransform(corners, h)[0]
            if not ((q >= 0).all() and (q[:, 0] <= w_img - 1).all()
                    and (q[:, 1] <= h_img - 1).all()):
                clear[b] = False
    block_y = np.where(clear, y0 + cut - 0.5, np.nan)
    block_x = (x0 + (idx + 0.5) * block_px).astype(np.float64)
    if clear.sum() < 2:
        return None
    return block_x, block_y


def _edge_shift_profile_numpy(img0: np.ndarray, img1: np.ndarray, h: np.ndarray,
                              rows: np.ndarray, cols: tuple[int, int],
                              stay_side: tuple[int, float] | None = None
                              ) -> tuple[np.ndarray, np.ndarray]:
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
    a = img0[y0:y0 + hgt, x0:x1].astype(np.float32)
    t = np.array([[1.0, 0.0, x0 - 1], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    shift = np.zeros(hgt)
    base = cv2.warpPerspective(img1, h @ t, (w + 2, hgt),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
    ys = np.repeat(np.arange(hgt, dtype=np.float32)[:, None], w, axis=1)
    use = np.ones((hgt, w), bool)
    if stay_side is not None:  # (added later: the pixels still on their side in frame t+k)
        pts = np.stack(np.meshgrid(np.arange(x0, x1), np.arange(y0, y0 + hgt)), -1)
        moved = cv2.perspectiveTransform(pts.reshape(-1, 1, 2).astype(np.float64), h)
        use = ((moved[:, 0, 1].reshape(hgt, w) - stay_side[1]) * stay_side[0] >= 0.0)
    for _ in range(3):
        xs = np.arange(w, dtype=np.float32)[None, :] + 1.0 + shift[:, None].astype(np.float32)
        warped = cv2.remap(base, xs.astype(np.float32), ys, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        gx = np.gradient(warped, axis=1)
        e = warped - a
        den = np.where(use, gx * gx, np.float32(0.0)).sum(axis=1)
        num = np.where(use, gx * e, np.float32(0.0)).sum(axis=1)
        step = np.where(den > 0, -num / np.maximum(den, 1e-9), 0.0)
        shift = shift + step
        weight = den
    idx = rows - y0
    out = shift[idx]
    return np.asarray(out, np.float64), np.asarray(weight[idx], np.float64)


def _edge_fit_lstsq(y: np.ndarray, d: np.ndarray, wt: np.ndarray,
                    r: float) -> tuple[float, float]:
    a = np.column_stack([np.ones(y.size), y - r])
    sw = np.sqrt(wt / wt.mean())
    coef, *_ = np.linalg.lstsq(a * sw[:, None], d * sw, rcond=None)
    res = (d - a @ coef) * sw
    dof = max(y.size - 2, 1)
    cov = np.linalg.pinv((a * sw[:, None]).T @ (a * sw[:, None])) * float(res @ res) / dof
    return float(coef[0]), math.sqrt(max(float(cov[0, 0]), 0.0))


# -- inputs recorded from the estimator ------------------------------------------------------

_CALLS: dict[str, list[tuple[tuple[Any, ...], dict[str, Any]]]] = {}


@pytest.fixture(scope="module")
def calls() -> dict[str, list[tuple[tuple[Any, ...], dict[str, Any]]]]:
    """The arguments of every dense_contact / edge_correction call of a 14-frame run of the
    braking ramp (~4 s to render)."""
    if _CALLS:
        return _CALLS
    recorded: dict[str, list[tuple[tuple[Any, ...], dict[str, Any]]]] = {"dense": [],
                                                                         "edge": []}
    real_dense, real_edge = estimator_module.dense_contact, estimator_module.edge_correction

    def record_dense(*a: Any, **k: Any) -> Any:
        recorded["dense"].append((a, k))
        return real_dense(*a, **k)

    def record_edge(*a: Any, **k: Any) -> Any:
        recorded["edge"].append((a, k))
        return real_edge(*a, **k)

    scene = Scene(get_scenario("braking-ramp", duration_s=0.14))
    est = SlipEstimator(MeasureConfig())
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(estimator_module, "dense_contact", record_dense)
        mp.setattr(estimator_module, "edge_correction", record_edge)
        for i in range(scene.n_frames):
            est.update(est.extract(scene.render(i)), round(scene.time_s(i) * 1e9), i)
    assert len(recorded["dense"]) >= 8 and len(recorded["edge"]) >= 8
    _CALLS.update(recorded)
    return _CALLS


def _same_blocks(a: tuple[np.ndarray, np.ndarray] | None, b: DenseContact | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return (np.array_equal(a[0], b.block_x_px)
            and np.array_equal(a[1], b.block_y_px, equal_nan=True))


def test_dense_contact_is_the_numpy_rule(calls: dict[str, list[Any]]) -> None:
    """The blocks' edge rows bit for bit, on the estimator's calls and on variants of them
    (other block sizes, a block too wide for the exact integer sums, a narrower band, a
    shifted band; the blocks a motion carries out of the image dropped)."""
    found = 0
    for a, k in calls["dense"]:
        variants = [k, {**k, "block_px": 8, "min_side_px": 2}, {**k, "min_side_px": 0},
                    {**k, "block_px": 300, "cols": (0.0, 640.0)},
                    {**k, "block_px": 300, "cols": (0.0, 640.0), "in_image_only": True},
                    {**k, "cols": (0.0, 640.0), "in_image_only": True},
                    {**k, "rows": (k["rows"][0] + 7.3, k["rows"][1] - 9.1)},
                    {**k, "rows": (k["rows"][0] - 30.0, k["rows"][1] - 30.0),
                     "chord_tol_px": 6}]
        for kv in variants:
            ref = _dense_contact_numpy(*a, **kv)
            new = dense_contact(*a, **kv)
            assert _same_blocks(ref, new), kv
            found += new is not None
    assert found >= len(calls["dense"])  # the chord code ran, not only the early exits


def test_edge_shift_profile_is_the_remap_rule(calls: dict[str, list[Any]]) -> None:
    """Bit for bit against cv2.remap + numpy, at the estimator's rows and columns and
    with wider spans (pairwise sums over more than 128 and 240 terms) and more rows."""
    for (img0, img1, motion, dense, r, _side), k in calls["edge"]:
        ok = np.isfinite(dense.block_y_px)
        x0 = int(dense.block_x_px[ok].min() - 8)
        x1 = int(dense.block_x_px[ok].max() + 8)
        for rows, cols in [(np.round(r - np.arange(3, 3 + k["edge_rows_px"])).astype(int),
                            (x0, x1)),
                           (np.arange(int(r) - 60, int(r) - 2), (5, 630)),
                           (np.arange(int(r) - 20, int(r) + 20), (x0 - 100, x1 + 90))]:
            ref = _edge_shift_profile_numpy(img0, img1, motion.H, rows, cols)
            new = edge_shift_profile(img0, img1, motion.H, rows, cols)
            assert np.array_equal(ref[0], new[0], equal_nan=True)
            assert np.array_equal(ref[1], new[1])
            assert np.all(new[1] > 0)
            # only the pixels that stay above a row in frame t+k (some rows lose all)
            stay = (-1, float(r) - 8.0)
            ref = _edge_shift_profile_numpy(img0, img1, motion.H, rows, cols, stay)
            kept = edge_shift_profile(img0, img1, motion.H, rows, cols, stay)
            assert np.array_equal(ref[0], kept[0], equal_nan=True)
            assert np.array_equal(ref[1], kept[1])
            assert np.any(kept[1] < 0.5 * new[1])  # rows that lost pixels


def test_edge_correction_is_the_lstsq_fit(calls: dict[str, list[Any]]) -> None:
    """The same residual and standard error as the SVD solve, to rounding."""
    for (img0, img1, motion, dense, r, side), k in calls["edge"]:
        ok = dense.chord
        x0 = int(dense.block_x_px[ok].min() - 0.5 * k["block_px"])
        x1 = int(dense.block_x_px[ok].max() + 0.5 * k["block_px"])
        rows = np.round(r + side * np.arange(3, 3 + k["edge_rows_px"])).astype(np.int_)
        r_next = k.get("r_next", r)
        shift, weight = _edge_shift_profile_numpy(img0, img1, motion.H, rows, (x0, x1),
                                                  (side, r_next + side * 2))
        good = np.isfinite(shift) & (weight > 0)
        ref = _edge_fit_lstsq(rows[good].astype(np.float64), shift[good], weight[good], r)
        new = edge_correction(img0, img1, motion, dense, r, side, **k)
        assert new is not None
        assert new[0] == pytest.approx(ref[0], rel=1e-12, abs=1e-14)
        assert new[1] == pytest.approx(ref[1], rel=1e-9, abs=1e-14)


# -- the pieces: OpenCV's resampling, numpy's summation order ---------------------------------


def test_row_resampling_is_cv2_remap() -> None:
    """OpenCV 5's INTER_LINEAR remap of a float32 image (fused multiply-add, no 1/32 px
    table), border replicated, for sub-pixel, whole-pixel and far out-of-range shifts
    over several widths. Fails if OpenCV changes its arithmetic."""
    rng = np.random.default_rng(3)
    shifts = np.concatenate([rng.uniform(-2, 2, 40), rng.uniform(-40, 40, 10),
                             [0.0, -1.0, 1.0, 0.9999999, -0.9999999, 1e-7, -1e-7,
                              200.0, -200.0, 1e6, -1e6, 3e9, -3e9]]).astype(np.float32)
    for w in (8, 9, 31, 64, 100, 161, 250):
        base = rng.integers(0, 256, (shifts.size, w + 2)).astype(np.uint8)
        xs = np.arange(w, dtype=np.float32)[None, :] + 1.0 + shifts[:, None]
        ys = np.repeat(np.arange(shifts.size, dtype=np.float32)[:, None], w, axis=1)
        ref = cv2.remap(base.astype(np.float32), xs.astype(np.float32), ys, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        out = np.empty(w, np.float32)
        for i, s in enumerate(shifts):
            _dense_kernels._resample_row(base[i], s, out)
            assert np.array_equal(out, ref[i]), (w, s)


def test_row_sums_follow_numpys_pairwise_order() -> None:
    """float32 row sums equal to numpy's for every length up to 1000 and some longer,
    with magnitudes that make the order matter (a plain running sum differs)."""
    rng = np.random.default_rng(5)
    order_mattered = 0
    for n in [*range(1, 1001), 1807, 1808, 1809, 3600, 5000, 7184]:
        x = (rng.standard_normal(n) * 10.0 ** rng.uniform(-2, 4, n)).astype(np.float32)
        assert _dense_kernels._pairwise_sum(x) == x.sum(), n
        running = np.float32(0.0)
        for v in x:
            running = np.float32(running + v)
        order_mattered += running != x.sum()
    assert order_mattered > 100
    with pytest.raises(ValueError, match="7184"):
        _dense_kernels._pairwise_sum(np.zeros(7185, np.float32))


def test_the_dense_steps_refuse_other_than_8_bit_images() -> None:
    """The exactness arguments hold for 8-bit images only: anything else is refused
    rather than truncated."""
    img: Any = np.zeros((200, 300), np.float32)  # deliberately not the declared type
    with pytest.raises(ValueError, match="8-bit"):
        dense_contact(img, img, np.eye(3), np.eye(3), rows=(50, 120), cols=(20, 280))
    with pytest.raises(ValueError, match="8-bit"):
        edge_shift_profile(img, img, np.eye(3), np.arange(60, 80), (20, 280))


def _chord(rows: list[float], tol: float = 3.0) -> tuple[int, float, float, float, np.ndarray]:
    by = np.array(rows, np.float64)
    bx = np.asarray(100.0 + 16.0 * np.arange(by.size), np.float64)
    return _dense_kernels.contact_chord(bx, by, tol)


def test_contact_chord_is_the_straight_bottom_of_the_silhouette() -> None:
    # flanks curving up on both sides of a level chord of six blocks, NaN where unclear
    n, y, x, spread, chord = _chord([np.nan, 214.5, 226.5, 236.5, 241.5, 242.5, 241.5,
                                     242.5, 241.5, 242.5, 237.5, 228.5, np.nan])
    assert n == 6 and list(np.flatnonzero(chord)) == [4, 5, 6, 7, 8, 9]
    assert y == 242.0 and x == 100.0 + 16.0 * 6.5 and spread < 1.0


def test_contact_chord_ignores_a_dip_of_a_few_blocks_under_it() -> None:
    # a recorded failure (a random scene): two blocks 4-5 px lower than the ~100 px long
    # bottom beside them (the true contact at column 265, row 241.6); the lowest rows (the
    # old rule) made the chord those two blocks alone, at column 180, and kept the contact
    # column search there. The chord now spans the bottom and the true contact.
    rows = [214.5, 225.5, 233.5, 240.5, 245.5, 245.5, 240.5, 240.5, 241.5, 241.5, 240.5,
            240.5, 238.5, 237.5, 236.5, 230.5, 221.5]
    n, y, _, _, chord = _chord(rows)
    cols = 100.0 + 16.0 * np.flatnonzero(chord)
    assert n >= 6 and cols.min() <= 265.0 - 16 and cols.max() >= 265.0 + 16
    assert abs(y - 241.0) <= 1.0 and not chord[4] and not chord[5]
    # one stray block lower still: ignored
    n1, y1, _, _, chord1 = _chord([236.5, 240.5, 241.5, 250.5, 241.5, 240.5, 236.5])
    assert not chord1[3] and n1 == 4 and y1 == 241.0


def test_contact_chord_needs_two_clear_blocks() -> None:
    assert _chord([np.nan, 240.5, np.nan])[0] == 0
    assert _chord([240.5, 241.0])[0] == 2


def test_blocks_a_motion_carries_out_of_the_image_are_marked() -> None:
    """`_leaves_image`: a block leaves when a corner's prediction falls off frame t+k."""
    from rigd.measure.contact import _leaves_image

    right = np.array([[1.0, 0.0, 200.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    leaves = _leaves_image(right, 0, 200, 16, 40, 70, (480, 640))
    # block b spans columns 16 b .. 16 b + 15: + 200 px, beyond column 639 from b = 27
    assert np.array_equal(leaves, np.arange(40) >= 27)
    down = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 300.0], [0.0, 0.0, 1.0]])
    assert _leaves_image(down, 0, 200, 16, 40, 70, (480, 640)).all()
    assert not _leaves_image(np.eye(3), 0, 200, 16, 40, 70, (480, 640)).any()

"""The compiled small steps (rigd/measure/_line_kernels.py) against their plain Python
execution (`.py_func`) and against the numpy code they replaced, on data shaped like the
estimator's (a road line with parallax and ~half outliers, a tyre cluster, ~580 keypoints).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from rigd.measure import _line_kernels as K
from rigd.measure.clustering import Label, cluster, normalise
from rigd.measure.config import MeasureConfig
from rigd.measure.linefit import LineFit, fit_line
from rigd.measure.velocity import _tolerance, road_velocity, tyre_velocity
from rigd.measure.windows import regions, select_keypoints

F = npt.NDArray[np.float64]


# -- the numpy code the kernels replace (as it was before them) -------------------------------

def _lsq_numpy(y: F, v: F) -> tuple[float, float, float, float, float, float]:
    n = y.size
    y_mean = float(y.mean())
    dy = y - y_mean
    s_yy = float(dy @ dy)
    if s_yy <= 1e-9:
        a = float(v.mean())
        res = v - a
        return a, 0.0, float(np.sqrt(res @ res / max(n - 1, 1))), float("inf"), y_mean, 0.0
    b = float(dy @ (v - v.mean())) / s_yy
    a = float(v.mean()) - b * y_mean
    res = v - (a + b * y)
    sigma2 = float(res @ res) / max(n - 2, 1)
    return a, b, float(np.sqrt(sigma2)), float(np.sqrt(sigma2 / s_yy)), y_mean, s_yy


def _fit_line_numpy(y: F, v: F, *, tol: float, iterations: int, rng: np.random.Generator,
                    previous: LineFit | None = None, min_points: int = 3) -> LineFit | None:
    n = y.size
    if n < min_points:
        return None
    best_count = 0
    best_mask = None
    if previous is not None:
        mask = np.abs(v - (previous.intercept + previous.slope * y)) < tol
        best_count, best_mask = int(mask.sum()), mask
    pairs = rng.integers(0, n, size=(iterations, 2))
    i, j = pairs[:, 0], pairs[:, 1]
    distinct = y[i] != y[j]
    if distinct.any():
        i, j = i[distinct], j[distinct]
        b = (v[j] - v[i]) / (y[j] - y[i])
        a = v[i] - b * y[i]
        masks = np.abs(v[None, :] - (a[:, None] + b[:, None] * y[None, :])) < tol
        counts = masks.sum(axis=1)
        best = int(np.argmax(counts))
        if int(counts[best]) > best_count:
            best_count, best_mask = int(counts[best]), masks[best]
    if best_mask is None or best_count < min_points:
        return None
    mask = best_mask
    for _ in range(2):
        a0, b0, _, _, _, _ = _lsq_numpy(y[mask], v[mask])
        new_mask = np.abs(v - (a0 + b0 * y)) < tol
        if new_mask.sum() < min_points:
            break
        mask = new_mask
    a1, b1, rms, slope_se, y_mean, s_yy = _lsq_numpy(y[mask], v[mask])
    return LineFit(a1, b1, mask, rms, slope_se, y_mean, s_yy)


def _select_numpy(points: F, contact_y: float, image_hw: tuple[int, int],
                  c: MeasureConfig) -> npt.NDArray[np.intp]:
    win, road, (x_lo, x_hi) = regions(contact_y, image_hw, c)
    p = points
    in_x = (p[:, 0] >= x_lo) & (p[:, 0] < x_hi)
    rows = (p[:, 1] >= win[0]) & (p[:, 1] < max(win[1], road[1]))
    select = np.flatnonzero(in_x & rows)
    below = p[select, 1] > contact_y
    if 0 < c.max_road_points < int(below.sum()):
        sel_road = select[below]
        keep = np.linspace(0, sel_road.size - 1, c.max_road_points).astype(int)
        select = np.sort(np.concatenate([select[~below], sel_road[keep]]))
    return select


# -- realistic inputs ----------------------------------------------------------------------

def _road(rng: np.random.Generator, n: int) -> tuple[F, F]:
    """Road points: parallax line (speed grows ~20 px/s a row), ~half scattered widely
    (matches of the tyre's edge and of the road beside it), a few far outliers."""
    y = rng.uniform(228.0, 346.0, n)
    v = -2150.0 + 19.8 * y + rng.normal(0.0, 20.0, n)
    wide = rng.random(n) < 0.5
    v[wide] += rng.normal(0.0, 150.0, int(wide.sum()))
    far = rng.random(n) < 0.05
    v[far] = rng.uniform(0.0, 5000.0, int(far.sum()))
    return y, v


def _tyre(rng: np.random.Generator, n: int, slope: float) -> tuple[F, F]:
    y = rng.uniform(173.0, 240.0, n)
    v = -170.0 + slope * y + rng.normal(0.0, 15.0, n)
    v[rng.random(n) < 0.2] += rng.normal(0.0, 120.0, 1)[0]
    return y, v


def _same_line(a: LineFit | None, b: LineFit | None) -> None:
    assert (a is None) == (b is None)
    if a is None or b is None:
        return
    assert a.inliers.dtype == b.inliers.dtype and a.inliers.tolist() == b.inliers.tolist()
    for f in ("intercept", "slope", "rms", "slope_se", "y_mean", "s_yy"):
        x, y = getattr(a, f), getattr(b, f)
        assert type(x) is float and type(y) is float
        # the dot products add in another order than BLAS: last bits only
        assert x == pytest.approx(y, rel=1e-12, abs=1e-9), f


# -- tests ---------------------------------------------------------------------------------

def test_pairwise_sum_is_numpys_sum_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for n in [*range(0, 300), 511, 512, 1000, 1031, 4099, 20000]:
        a = rng.normal(size=n) * 10.0 ** rng.uniform(-4, 4, n)
        assert K._pairwise_sum(a, 0, n) == a.sum()
        if n > 6:
            assert K._pairwise_sum(a, 3, n - 5) == a[3:n - 2].sum()


@pytest.mark.parametrize("with_previous", [False, True])
def test_fit_line_matches_the_numpy_ransac(with_previous: bool) -> None:
    rng = np.random.default_rng(1)
    found = 0
    for trial in range(60):
        y, v = _road(rng, int(rng.integers(11, 165)))
        if trial % 7 == 0:
            y = np.round(y)  # repeated rows: candidate pairs on one row are skipped
        tol = _tolerance(v, 0.02, 8.0)
        previous = None
        if with_previous:
            previous = _fit_line_numpy(y, v, tol=tol, iterations=60,
                                       rng=np.random.default_rng(trial), min_points=10)
            v = v + rng.normal(0.0, 5.0, v.size)  # the next pair's data
        r_new, r_old = np.random.default_rng(100 + trial), np.random.default_rng(100 + trial)
        new = fit_line(y, v, tol=tol, iterations=60, rng=r_new, previous=previous,
                       min_points=10)
        old = _fit_line_numpy(y, v, tol=tol, iterations=60, rng=r_old, previous=previous,
                              min_points=10)
        _same_line(new, old)
        found += new is not None
        assert r_new.random() == r_old.random()  # the same draws were taken
    assert found > 50


def test_fit_line_edge_cases_match_the_numpy_ransac() -> None:
    rng = np.random.default_rng(2)
    cases: list[tuple[F, F, float, int]] = [
        (np.full(12, 240.0), rng.normal(-900, 3, 12), 10.0, 3),  # one row: no slope
        (np.array([1.0, 2.0]), np.array([1.0, 2.0]), 1.0, 3),  # too few
        (np.arange(20.0), np.where(np.arange(20) % 2 == 0, 0.0, 1e4), 1.0, 12),  # no consensus
        (np.arange(6.0), 2.0 * np.arange(6.0), 0.5, 2),  # exact line
        (np.arange(30.0), np.zeros(30), 1e-3, 3),  # flat, zero residual
    ]
    for y, v, tol, min_points in cases:
        # a previous line through the data's median: on one row, the fit without a slope
        prev = LineFit(float(np.median(v)), 0.0, np.zeros(y.size, bool), 1.0, 1.0, 0.0, 1.0)
        for iterations in (0, 5, 60):
            for previous in (None, prev):
                new = fit_line(y, v, tol=tol, iterations=iterations, previous=previous,
                               rng=np.random.default_rng(5), min_points=min_points)
                old = _fit_line_numpy(y, v, tol=tol, iterations=iterations, previous=previous,
                                      rng=np.random.default_rng(5), min_points=min_points)
                _same_line(new, old)


def test_ransac_kernel_is_its_plain_python_execution() -> None:
    rng = np.random.default_rng(3)
    for trial in range(15):
        y, v = _road(rng, int(rng.integers(11, 165)))
        pairs = rng.integers(0, y.size, size=(60, 2))
        tol = 0.02 * float(np.median(np.abs(v)))
        args = (y, v, tol, pairs, trial % 2 == 1, -2150.0, 19.8, 10)
        compiled, plain = K.ransac_line(*args), K.ransac_line.py_func(*args)
        assert compiled[0] == plain[0] and compiled[1].tolist() == plain[1].tolist()
        assert compiled[2:] == plain[2:]  # the same operations in the same order


def test_velocities_match_the_numpy_steps() -> None:
    rng = np.random.default_rng(4)
    used_mean = used_line = 0
    for trial in range(40):
        y, v = _road(rng, int(rng.integers(20, 165)))
        res = road_velocity(y, v, 240.0, rel_tol=0.02, floor_px_s=8.0, iterations=60,
                            rng=np.random.default_rng(trial), previous=None, min_points=10)
        line = _fit_line_numpy(y, v, tol=max(0.02 * float(np.median(np.abs(v))), 8.0),
                               iterations=60, rng=np.random.default_rng(trial), min_points=10)
        assert res is not None and line is not None
        _same_line(res.line, line)
        assert res.n_used == int(line.inliers.sum())
        assert res.v_px_s == pytest.approx(line.at(240.0), rel=1e-12)
        # tyre: flat (the mean of the inliers) or sloped (the line)
        ty, tv = _tyre(rng, int(rng.integers(8, 80)), 0.0 if trial % 2 else 11.5)
        t = tyre_velocity(ty, tv, 240.0, rel_tol=0.02, floor_px_s=8.0, iterations=60,
                          rng=np.random.default_rng(trial), previous=None, min_points=8,
                          gradient_t_min=4.0)
        tline = _fit_line_numpy(ty, tv, tol=max(0.02 * float(np.median(np.abs(tv))), 8.0),
                                iterations=60, rng=np.random.default_rng(trial), min_points=8)
        assert (t is None) == (tline is None)
        if t is None or tline is None:
            continue
        _same_line(t.line, tline)
        if t.gradient_px_s_per_px == 0.0:
            used_mean += 1
            vi = tv[t.line.inliers]  # same inliers as the reference's
            assert t.v_px_s == float(vi.mean())  # numpy's summation order: exact
            assert t.rms_px_s == float(vi.std(ddof=1))
            assert t.se_px_s == float(vi.std(ddof=1)) / np.sqrt(vi.size)
        else:
            used_line += 1
    assert used_mean > 5 and used_line > 5


def test_tolerance_is_numpys_median() -> None:
    rng = np.random.default_rng(5)
    for n in range(1, 200):
        v = rng.normal(-900.0, 300.0, n)
        assert _tolerance(v, 0.02, 8.0) == max(0.02 * float(np.median(np.abs(v))), 8.0)
        assert K.median_abs(v) == K.median_abs.py_func(v) == float(np.median(np.abs(v)))
    assert np.isnan(K.median_abs(np.array([1.0, np.nan, 3.0])))


def test_masked_mean_std_is_numpys() -> None:
    rng = np.random.default_rng(6)
    for n in range(0, 300, 7):
        v = rng.normal(-700.0, 40.0, n)
        m = rng.random(n) < 0.7
        mean, sd, count = K.masked_mean_std(v, m)
        assert np.array_equal([mean, sd, count], K.masked_mean_std.py_func(v, m),
                              equal_nan=True)
        assert count == int(m.sum())
        if count >= 2:
            assert mean == float(v[m].mean()) and sd == float(v[m].std(ddof=1))
        elif count == 1:
            assert mean == float(v[m][0]) and sd == float("inf")
        else:
            assert np.isnan(mean) and sd == float("inf")


@pytest.mark.parametrize("max_road_points", [0, 1, 2, 60, 100, 10_000])
def test_select_keypoints_matches_numpy(max_road_points: int) -> None:
    rng = np.random.default_rng(7)
    c = MeasureConfig(max_road_points=max_road_points)
    for trial in range(20):
        pts = np.column_stack([rng.uniform(0, 640, 580), rng.uniform(0, 480, 580)])
        if trial % 5 == 0:
            pts[:20] = np.round(pts[:20])  # on the regions' edges
            pts[20] = np.nan
        contact_y = float(rng.uniform(150, 330))
        w = select_keypoints(pts, contact_y, (480, 640), c)
        ref = _select_numpy(pts, contact_y, (480, 640), c)
        assert w.select.dtype == ref.dtype and w.select.tolist() == ref.tolist()
        win, road, cols = regions(contact_y, (480, 640), c)
        assert (w.window_rows_px, w.road_rows_px, w.cols_px) == (win, road, cols)
        kernel_args = (pts, cols[0], cols[1], win[0], max(win[1], road[1]), contact_y,
                       max_road_points)
        assert (K.select_in_window(*kernel_args).tolist()
                == K.select_in_window.py_func(*kernel_args).tolist())


def test_normalise_is_numpys_bit_for_bit() -> None:
    rng = np.random.default_rng(8)
    for n in [1, 2, 7, 150, 193, 400]:
        x = rng.normal([-2000.0, 250.0, 2.0], [600.0, 40.0, 3.0], size=(n, 3))
        x[:, 2] = np.minimum(np.abs(x[:, 2]), 10.0)
        extra = rng.normal([-1900.0, 200.0, 4.0], [30.0, 5.0, 0.3], size=(5, 3))
        fn, seeds = normalise(x, extra)
        mean, std = x.mean(axis=0), x.std(axis=0)
        std = np.where(std < 1e-9, 1.0, std)
        assert np.array_equal(fn, (x - mean) / std)
        assert seeds is not None and np.array_equal(seeds, (extra - mean) / std)
        out = K.normalise_columns(x, extra)
        plain = K.normalise_columns.py_func(x, extra)
        assert np.array_equal(out[0], plain[0]) and np.array_equal(out[1], plain[1])
        assert out[2] is plain[2] is True
    # a constant column keeps unit scale; a NaN spoils its column (and the flag)
    x = np.column_stack([np.arange(5.0), np.full(5, 3.0), np.arange(5.0)])
    fn, _ = normalise(x)
    assert fn[:, 1].tolist() == [0.0] * 5
    x[2, 0] = np.nan
    assert K.normalise_columns(x, np.zeros((0, 3)))[2] is False
    # non-contiguous input takes numpy's path: the same values
    xf = np.asfortranarray(np.column_stack([np.arange(9.0), np.arange(9.0) ** 2,
                                            np.ones(9)]))
    fn_f, none = normalise(xf)
    assert none is None
    assert np.allclose(fn_f, normalise(np.ascontiguousarray(xf))[0], rtol=0, atol=1e-15)


def test_cluster_labels_unchanged_by_the_compiled_normalisation() -> None:
    """The clustering on estimator-like features: the same labels as when the features
    are normalised by numpy and the compiled joins run on them."""
    from rigd.measure._agglomerate import agglomerate_k_nearest

    rng = np.random.default_rng(9)
    for _ in range(10):
        y_road, v_road = _road(rng, 110)
        y_tyre, v_tyre = _tyre(rng, 60, 11.5)
        feats = np.column_stack([np.concatenate([v_road, v_tyre]),
                                 np.concatenate([y_road, y_tyre]),
                                 np.concatenate([np.abs(rng.normal(0, 0.2, 110)),
                                                 rng.uniform(2, 10, 60)])])
        road_seed = np.zeros(170, bool)
        road_seed[:110] = feats[:110, 2] < 0.1
        tyre_seed = feats[110:116] + np.array([5.0, -2.0, 0.1])
        got = cluster(feats, road_seed, tyre_seed, threshold=0.6, linkage_k=3)
        mean, std = feats.mean(axis=0), feats.std(axis=0)
        labels = np.zeros(170, np.int8)
        joined = agglomerate_k_nearest((feats - mean) / std, (tyre_seed - mean) / std,
                                       road_seed, 3, 0.6, labels)
        assert got.labels.tolist() == labels.tolist() and got.n_joined_tyre == joined
        assert got.count(Label.ROAD) >= int(road_seed.sum())


"""Step 5: seeded clustering of the matches into tyre, road and outliers (paper, sec. 3).

Each match is described by three features: horizontal image velocity, vertical pixel
coordinate and road-homography error, each normalised to zero mean and unit variance.
Two main clusters start from seeds (road: matches of very low homography error; tyre:
the previous frame's highest tyre points, or on the first frame points a little above
the road moving like it). Then, repeatedly, the single remaining match nearest to either
main cluster's centroid joins that cluster and the centroid is recomputed, until the
nearest distance exceeds a threshold. What is left over is outliers.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rigd.measure._agglomerate import agglomerate_k_nearest
from rigd.measure._line_kernels import normalise_columns

FloatArray = npt.NDArray[np.float64]


class Label(enum.IntEnum):
    OUTLIER = 0
    TYRE = 1
    ROAD = 2


@dataclass(frozen=True, slots=True)
class Clusters:
    labels: npt.NDArray[np.int8]  # Label per match
    n_joined_tyre: int  # matches that joined the tyre cluster beyond its seeds

    def mask(self, label: Label) -> npt.NDArray[np.bool_]:
        return np.asarray(self.labels == label)

    def count(self, label: Label) -> int:
        return int((self.labels == label).sum())


def normalise(features: FloatArray, extra: FloatArray | None = None
              ) -> tuple[FloatArray, FloatArray | None]:
    """Zero mean, unit variance per column over `features`; `extra` uses the same scaling."""
    fn, seeds, _ = _normalise(features, extra)
    return fn, seeds


def _normalise(features: FloatArray, extra: FloatArray | None
               ) -> tuple[FloatArray, FloatArray | None, bool]:
    """normalise, and whether every value of both results is finite."""
    if (features.ndim == 2 and features.shape[0] > 0 and features.dtype == np.float64
            and features.flags.c_contiguous
            and (extra is None or (extra.ndim == 2 and extra.shape[1] == features.shape[1]))):
        # Compiled (numpy's arithmetic and summation order, so the same values): the
        # dozen numpy calls on ~200 x 3 values cost more than the arithmetic.
        ex = np.zeros((0, features.shape[1])) if extra is None else extra
        fn, ex_n, finite = normalise_columns(features, np.ascontiguousarray(ex, np.float64))
        return fn, (None if extra is None else ex_n), bool(finite)
    mean = features.mean(axis=0)
    std = features.std(axis=0)
    std = np.where(std < 1e-9, 1.0, std)
    out = (features - mean) / std
    seeds = None if extra is None else (extra - mean) / std
    finite = bool(np.isfinite(out).all()) and (seeds is None or bool(np.isfinite(seeds).all()))
    return out, seeds, finite


def cluster(features: FloatArray, road_seed: npt.NDArray[np.bool_], tyre_seed: FloatArray,
            *, threshold: float, linkage_k: int = 3) -> Clusters:
    """Agglomerate `features` (N, 3) onto a road and a tyre cluster.

    `road_seed` marks matches that start in the road cluster; `tyre_seed` holds feature
    vectors (M, 3) in the same raw units that start the tyre cluster (they may be points of
    the previous frame, so they are not among the N matches).

    The distance of a point to a main cluster is the mean distance to the cluster's
    `linkage_k` nearest members: a local centroid. The paper's global centroid works for
    compact clusters, but the road cluster is long (parallax makes its speed change with
    the row), so its far end sits far from its centroid, and matches of the road just below
    the contact point would be pulled into the tyre cluster at low slip. The local centroid
    lets both clusters grow along their own surface, meeting at the contact line.
    `linkage_k=0` gives the paper's global centroid.
    """
    n = features.shape[0]
    labels = np.zeros(n, dtype=np.int8)
    if n == 0:
        return Clusters(labels, 0)
    fn, seeds, finite_all = _normalise(features, tyre_seed if tyre_seed.size else None)
    if linkage_k > 0 and finite_all:
        # The rule below, compiled (the one-at-a-time joins are ~N^2 scalar steps); it
        # labels the road seeds itself.
        seed_arr = np.zeros((0, fn.shape[1])) if seeds is None else np.ascontiguousarray(seeds)
        joined = agglomerate_k_nearest(np.ascontiguousarray(fn), seed_arr,
                                       np.ascontiguousarray(road_seed, dtype=np.bool_),
                                       linkage_k, float(threshold), labels)
        return Clusters(labels, int(joined))
    labels[road_seed] = Label.ROAD
    free = ~road_seed.copy()
    if linkage_k <= 0:
        return _cluster_centroid(fn, seeds, labels, free, threshold)
    k = linkage_k
    inf = np.inf
    # Non-finite features (NaN never joins, as numpy's argmin would have it otherwise):
    # vectorised. For every point, the k smallest distances to each cluster's members.
    near = {Label.TYRE: np.full((n, k), inf), Label.ROAD: np.full((n, k), inf)}

    # Every pairwise distance once (N is a few hundred): the road seeds are among the
    # points, and each join then only looks up its row instead of recomputing it.
    diff_all = fn[:, None, :] - fn[None, :, :]
    pair = np.sqrt(np.einsum("ijk,ijk->ij", diff_all, diff_all))

    def absorb(label: Label, d: FloatArray) -> None:
        if d.shape[1] == 0:
            return
        near[label] = np.sort(np.concatenate([near[label], d], axis=1), axis=1)[:, :k]

    absorb(Label.ROAD, pair[:, road_seed])
    if seeds is not None:
        diff = fn[:, None, :] - seeds[None, :, :]
        absorb(Label.TYRE, np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)))

    def linkage(label: Label) -> FloatArray:
        m = near[label]
        counts = np.minimum(np.isfinite(m).sum(axis=1), k)
        with np.errstate(invalid="ignore"):
            total = np.where(np.isfinite(m), m, 0.0).sum(axis=1)
            out = np.where(counts > 0, total / np.maximum(counts, 1), inf)
        return np.asarray(out)

    dist = np.column_stack([linkage(Label.TYRE), linkage(Label.ROAD)])
    dist[~free] = inf
    joined_tyre = 0
    for _ in range(n):
        flat = int(dist.argmin())
        i, col = divmod(flat, 2)
        if not dist[i, col] <= threshold:
            break
        label = Label.TYRE if col == 0 else Label.ROAD
        labels[i] = label
        joined_tyre += label is Label.TYRE
        free[i] = False
        dist[i] = inf
        # Insert the new member's distance into every free point's k nearest for that
        # cluster (points already joined keep an infinite distance).
        d_new = pair[i]
        m = near[label]
        ins = np.flatnonzero(free & (d_new < m[:, -1]))
        if ins.size:
            merged = np.sort(np.concatenate([m[ins, : k - 1], d_new[ins, None]], axis=1),
                             axis=1)
            m[ins] = merged
            finite = np.isfinite(merged)
            counts = finite.sum(axis=1)
            total = np.where(finite, merged, 0.0).sum(axis=1)
            dist[ins, col] = np.where(counts > 0, total / np.maximum(counts, 1), inf)
    return Clusters(labels, joined_tyre)


def _cluster_centroid(fn: FloatArray, seeds: FloatArray | None, labels: npt.NDArray[np.int8],
                      free: npt.NDArray[np.bool_], threshold: float) -> Clusters:
    """The paper's rule: distance to the main clusters' centroids."""
    n = fn.shape[0]
    road = labels == Label.ROAD
    sums = {Label.ROAD: fn[road].sum(axis=0), Label.TYRE: np.zeros(fn.shape[1])}
    counts = {Label.ROAD: int(road.sum()), Label.TYRE: 0}
    if seeds is not None:
        sums[Label.TYRE] = seeds.sum(axis=0)
        counts[Label.TYRE] = seeds.shape[0]
    inf = np.inf
    dist = np.full((n, 2), inf)

    def refresh(label: Label) -> None:
        col = 0 if label is Label.TYRE else 1
        if counts[label] == 0:
            dist[:, col] = inf
            return
        diff = fn - sums[label] / counts[label]
        dist[:, col] = np.sqrt(np.einsum("ij,ij->i", diff, diff))

    refresh(Label.TYRE)
    refresh(Label.ROAD)
    dist[~free] = inf
    joined_tyre = 0
    for _ in range(n):
        flat = int(np.argmin(dist))
        i, col = divmod(flat, 2)
        if not dist[i, col] <= threshold:
            break
        label = Label.TYRE if col == 0 else Label.ROAD
        labels[i] = label
        sums[label] = sums[label] + fn[i]
        counts[label] += 1
        joined_tyre += label is Label.TYRE
        free[i] = False
        refresh(label)
        dist[~free] = inf
    return Clusters(labels, joined_tyre)

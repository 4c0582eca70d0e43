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
    mean = features.mean(axis=0)
    std = features.std(axis=0)
    std = np.where(std < 1e-9, 1.0, std)
    out = (features - mean) / std
    return out, (None if extra is None else (extra - mean) / std)


def cluster(features: FloatArray, road_seed: npt.NDArray[np.bool_], tyre_seed: FloatArray,
            *, threshold: float) -> Clusters:
    """Agglomerate `features` (N, 3) onto a road and a tyre cluster.

    `road_seed` marks matches that start in the road cluster; `tyre_seed` holds feature
    vectors (M, 3) in the same raw units that start the tyre cluster (they may be points of
    the previous frame, so they are not among the N matches).
    """
    n = features.shape[0]
    labels = np.zeros(n, dtype=np.int8)
    if n == 0:
        return Clusters(labels, 0)
    fn, seeds = normalise(features, tyre_seed if tyre_seed.size else None)
    labels[road_seed] = Label.ROAD
    sums = {Label.ROAD: fn[road_seed].sum(axis=0), Label.TYRE: np.zeros(fn.shape[1])}
    counts = {Label.ROAD: int(road_seed.sum()), Label.TYRE: 0}
    if seeds is not None:
        sums[Label.TYRE] = seeds.sum(axis=0)
        counts[Label.TYRE] = seeds.shape[0]

    inf = np.inf
    dist = np.full((n, 2), inf)  # column 0: tyre, column 1: road
    free = labels == Label.OUTLIER

    def refresh(label: Label) -> None:
        col = 0 if label is Label.TYRE else 1
        if counts[label] == 0:
            dist[:, col] = inf
            return
        centre = sums[label] / counts[label]
        diff = fn - centre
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

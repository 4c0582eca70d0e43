"""The first pair's motions, before any motion model exists (estimator, step 2).

Motion-compensated tracking needs a predicted motion per surface. For the first pair
there is none: the road's shift is measured by phase correlation in strips of rows below
the contact (parallax shears it, so one shift per strip; at speed, where the strips
overlap too little, its blocks are matched by correlation), the tyre is assumed to move
like the road at the contact row (the paper's no-slip start), and the tyre's actual
motion is bootstrapped from SIFT matches, which are invariant to its rotation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure.homography import transfer
from rigd.measure.linefit import fit_line
from rigd.measure.matches import Matches

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]


def strip_shifts(a: npt.NDArray[np.float32], b: npt.NDArray[np.float32], strip: int,
                 pre_shift: int) -> tuple[FloatArray, FloatArray]:
    """Horizontal shift of b against a in overlapping strips of rows, by phase
    correlation (b pre-shifted by `pre_shift` px); strips with a weak peak are dropped."""
    w = a.shape[1]
    s = max(-(w - 32), min(w - 32, pre_shift))
    if s >= 0:
        a_c, b_c = a[:, : w - s], b[:, s:]
    else:
        a_c, b_c = a[:, -s:], b[:, : w + s]
    win = cv2.createHanningWindow((a_c.shape[1], strip), cv2.CV_32F)
    centres: list[float] = []
    shifts: list[float] = []
    for s0 in range(0, a.shape[0] - strip + 1, max(1, strip // 2)):
        (dx, _), response = cv2.phaseCorrelate(np.ascontiguousarray(a_c[s0:s0 + strip]),
                                               np.ascontiguousarray(b_c[s0:s0 + strip]), win)
        if response > 0.2:
            centres.append(s0 + 0.5 * strip)
            shifts.append(dx + s)
    return np.asarray(centres, np.float64), np.asarray(shifts, np.float64)


def road_shear_guess(img0: Image, img1: Image, p: FloatArray, contact_y: float,
                     road_rows: tuple[float, float], rng: np.random.Generator,
                     sift: cv2.SIFT | None = None, ratio: float = 0.75,
                     max_dy_ratio: float = 0.35
                     ) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """(displacement guess per point, road motion, tyre motion) for a pair without a model:
    the road's shift in strips of rows below the contact by phase correlation of high-passed
    images (the static shading, vignetting and the tyre's shadow would pull the peak to
    zero). One shift for the whole region fails at speed: parallax shears it by tens of
    pixels. Above the contact, the paper's no-slip start: the tyre moves like the road at
    the contact row. Where fewer than three strips correlate (at speed the lower strips
    shift by a good part of their width and blur, and a yawed camera sees the road move
    down or up the image by several rows too), the road's motion is the homography of its
    blocks matched by correlation (`road_block_motion`), or of its SIFT matches if that
    fails and `sift` is given (`max_dy_ratio`: the vertical motion allowed a match, as a
    fraction of its horizontal one). None when the region is too small or nothing
    correlates."""
    strip = 24
    h_img, w_img = img0.shape[:2]
    x0 = max(0, int(p[:, 0].min()) - 8)
    x1 = min(w_img, int(p[:, 0].max()) + 8)
    y_lo = max(0, int(contact_y))
    y_hi = min(h_img, int(road_rows[1]))
    if x1 - x0 < 32 or y_hi - y_lo < strip:
        return None
    a_img = img0[y_lo:y_hi, x0:x1].astype(np.float32)
    b_img = img1[y_lo:y_hi, x0:x1].astype(np.float32)
    a_img -= cv2.GaussianBlur(a_img, (0, 0), 4.0)
    b_img -= cv2.GaussianBlur(b_img, (0, 0), 4.0)
    centres, shifts = strip_shifts(a_img, b_img, strip, 0)
    if shifts.size:
        # Second pass with frame t+k pre-shifted by the typical shift: at speed the
        # shift is a good part of the strip's width and the overlap too small.
        centres, shifts = strip_shifts(a_img, b_img, strip // 2,
                                       round(float(np.median(shifts))))
    yc, sh = centres + y_lo, shifts
    if yc.size < 3:
        road_h = road_block_motion(img0, img1, (y_lo, y_hi), max_dy_ratio)
        if road_h is None and sift is not None:
            road_h = road_sift_motion(sift, img0, img1, (x0, y_lo, x1, y_hi), ratio,
                                       max_dy_ratio)
        if road_h is not None:
            return _motions_from_road_homography(road_h, p, contact_y)
    if not yc.size:
        return None
    y = np.maximum(p[:, 1], contact_y)
    a, b = float(np.median(sh)), 0.0
    if yc.size >= 3:
        line = fit_line(yc, sh, tol=2.0, iterations=20, rng=rng, min_points=2)
        if line is not None:
            a, b = line.intercept, line.slope
    # As motions for the compensated tracker: the road sheared by its parallax, the
    # tyre shifted like the road at the contact row.
    road_h = np.array([[1.0, b, a], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    tyre_h = np.array([[1.0, 0.0, a + b * contact_y], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return np.column_stack([a + b * y, np.zeros_like(y)]), road_h, tyre_h


def road_sift_motion(sift: cv2.SIFT, img0: Image, img1: Image,
                     region: tuple[int, int, int, int], ratio: float, max_dy_ratio: float
                     ) -> FloatArray | None:
    """The road's homography (frame t -> t+k) from SIFT matches of `region` (x0, y0, x1, y1)
    of frame t, searched in frame t+k over every column (SIFT finds a match however far it
    moved) and the rows a match may reach moving along the road (vertically up to a few px
    plus `max_dy_ratio` of its horizontal motion: a yawed camera). RANSAC at 3 px; None
    with fewer than eight inliers or under half the plausible matches."""
    h, w = img0.shape[:2]
    x0, y0, x1, y1 = region
    m = _SIFT_MARGIN_PX
    dy_fixed = 8.0
    band = int(dy_fixed + max_dy_ratio * w)
    k0, d0 = _sift_in(sift, img0, (max(0, x0 - m), max(0, y0 - m), min(w, x1 + m),
                                   min(h, y1 + m)), region)
    b0, b1 = max(0, y0 - band), min(h, y1 + band)
    k1, d1 = _sift_in(sift, img1, (0, max(0, b0 - m), w, min(h, b1 + m)), (0, b0, w, b1))
    if d0 is None or d1 is None or len(k0) < 8 or len(k1) < 2:
        return None
    off0 = np.array([max(0, x0 - m), max(0, y0 - m)], np.float64)
    off1 = np.array([0, max(0, b0 - m)], np.float64)
    p0 = np.array([k.pt for k in k0], np.float64) + off0
    p1 = np.array([k.pt for k in k1], np.float64) + off1
    # Lowe's ratio test among the candidates a match along the road could reach: against
    # every keypoint of the band, the road's repeated texture fails it for most.
    dx = p1[None, :, 0] - p0[:, None, 0]
    dy = p1[None, :, 1] - p0[:, None, 1]
    i0, i1 = ratio_matches_among(d0, d1, np.abs(dy) <= dy_fixed + max_dy_ratio * np.abs(dx),
                                 ratio)
    return _consensus_homography(p0[i0], p1[i1])


def road_block_motion(img0: Image, img1: Image, rows: tuple[int, int], max_dy_ratio: float
                      ) -> FloatArray | None:
    """The road's homography (frame t -> t+k) from blocks of frame t's road rows
    (`road_block_matches`). None with fewer than eight consistent."""
    src, dst = road_block_matches(img0, img1, rows, max_dy_ratio)
    return _consensus_homography(src, dst)


def road_block_matches(img0: Image, img1: Image, rows: tuple[int, int], max_dy_ratio: float
                       ) -> tuple[FloatArray, FloatArray]:
    """(centres in frame t, where they are in frame t+k), (N, 2) full-resolution px, of
    blocks of frame t's road rows (64 x 16 px, across the whole width) found in frame t+k
    by normalised cross-correlation, at half resolution (4x fewer pixels to correlate, and
    the parallax shear inside a block halved; positions to 2 px). A block's arrangement
    of several stones is unique where a single stone's SIFT descriptor is not: on a road
    of many alike stones moving a third of the image a frame, Lowe's ratio test rejects
    most SIFT matches, and phase correlation of strips sees too little overlap. A block
    counts if its peak is clear (>= 0.4, and 0.1 above the best away from it) and its
    motion runs along the road (vertically up to 8 px plus `max_dy_ratio` of its
    horizontal motion)."""
    w = img0.shape[1]
    a = cv2.pyrDown(img0).astype(np.float32)
    b = cv2.pyrDown(img1).astype(np.float32)
    bw, bh = 32, 8  # block, half-resolution px
    band = int((8 + max_dy_ratio * w / 2) / 2)  # rows searched above and below a block
    y_lo, y_hi = max(0, rows[0] // 2), min(a.shape[0], rows[1] // 2)
    src: list[tuple[float, float]] = []
    dst: list[tuple[float, float]] = []
    for y in range(y_lo, y_hi - bh + 1, bh):
        b0, b1 = max(0, y - band), min(b.shape[0], y + bh + band)
        for x in range(0, a.shape[1] - bw + 1, 24):
            block = a[y:y + bh, x:x + bw]
            if float(block.std()) < 2.0:  # no texture to correlate
                continue
            ncc = cv2.matchTemplate(b[b0:b1], block, cv2.TM_CCOEFF_NORMED)
            _, peak, _, (px, py) = cv2.minMaxLoc(ncc)
            ncc[max(0, py - 6):py + 7, max(0, px - 12):px + 13] = -1.0
            dx, dy = 2.0 * (px - x), 2.0 * (b0 + py - y)
            if (peak >= 0.4 and float(ncc.max()) < peak - 0.1
                    and abs(dy) <= 8.0 + max_dy_ratio * abs(dx)):
                c = (2.0 * x + bw, 2.0 * y + bh)  # the block's centre, full-resolution px
                src.append(c)
                dst.append((c[0] + dx, c[1] + dy))
    return (np.asarray(src, np.float64).reshape(-1, 2),
            np.asarray(dst, np.float64).reshape(-1, 2))


def _consensus_homography(a: FloatArray, b: FloatArray) -> FloatArray | None:
    """RANSAC homography (3 px) of the correspondences a -> b (N, 2); None unless at least
    eight and half of them agree."""
    if a.shape[0] < 8:
        return None
    H, mask = cv2.findHomography(a.reshape(-1, 1, 2), b.reshape(-1, 1, 2), cv2.RANSAC, 3.0,
                                 maxIters=500, confidence=0.995)
    if H is None or mask is None:
        return None
    n_in = int(mask.sum())
    if n_in < 8 or n_in < 0.5 * a.shape[0]:
        return None
    return np.asarray(H, np.float64)


def _motions_from_road_homography(road_h: FloatArray, p: FloatArray, contact_y: float
                                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(displacement guess per point, road motion, tyre motion) from the road's homography:
    the road's points (below the contact row) move by it; the tyre (above) is shifted like
    the road at the contact row under the points' middle column (the no-slip start)."""
    x_mid = float(np.median(p[:, 0])) if p.shape[0] else 0.0
    at_contact = np.array([[x_mid, contact_y]], np.float64)
    shift = transfer(road_h, at_contact)[0] - at_contact[0]
    tyre_h = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]], [0.0, 0.0, 1.0]])
    below = p[:, 1] > contact_y
    guess = np.empty_like(p)
    guess[below] = transfer(road_h, p[below]) - p[below]
    guess[~below] = shift
    return guess, road_h, tyre_h


def ratio_matches(d0: npt.NDArray[np.float32], d1: npt.NDArray[np.float32], ratio: float
                   ) -> tuple[list[int], list[int]]:
    """Indices (in d0, in d1) of the nearest neighbours that pass Lowe's ratio test."""
    i0: list[int] = []
    i1: list[int] = []
    for pair in cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            i0.append(pair[0].queryIdx)
            i1.append(pair[0].trainIdx)
    return i0, i1


def ratio_matches_among(d0: npt.NDArray[np.float32], d1: npt.NDArray[np.float32],
                        allowed: npt.NDArray[np.bool_], ratio: float
                        ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Indices (in d0, in d1) of the nearest neighbours that pass Lowe's ratio test, each
    descriptor of d0 compared only with those of d1 that `allowed` (len(d0), len(d1))
    marks; a descriptor with a single allowed candidate passes (none to confuse it with),
    one with none is not matched."""
    a = d0.astype(np.float64)
    b = d1.astype(np.float64)
    dist2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    dist2 = np.where(allowed, np.maximum(dist2, 0.0), np.inf)
    if dist2.shape[1] < 2:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    two = np.partition(dist2, 1, axis=1)[:, :2]
    best = np.argmin(dist2, axis=1)
    ok = np.isfinite(two[:, 0]) & (np.sqrt(two[:, 0]) < ratio * np.sqrt(two[:, 1]))
    i0 = np.flatnonzero(ok)
    return i0, best[i0]


@dataclass(frozen=True, slots=True)
class TyreSift:
    """SIFT keypoints and descriptors of frame t's tyre region (the first pair's frame t)."""

    region: tuple[int, int, int, int]  # (x0, y0, x1, y1) px: keypoints detected inside
    points: FloatArray  # (N, 2) image px
    descriptors: npt.NDArray[np.float32] | None


def tyre_region(rows: tuple[float, float], cols: tuple[float, float],
                image_hw: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) px of the tyre's rows and columns in the image; None: too small."""
    h, w = image_hw
    y0, y1 = max(0, int(rows[0])), min(h, int(rows[1]))
    x0, x1 = max(0, int(cols[0])), min(w, int(cols[1]))
    if y1 - y0 < 8 or x1 - x0 < 8:
        return None
    return x0, y0, x1, y1


def sift_tyre(sift: cv2.SIFT, image: Image, region: tuple[int, int, int, int]) -> TyreSift:
    """SIFT of frame t in its tyre region: a pure function of the image and the region,
    so it may be computed ahead, between frames (`SlipEstimator.prepare_next`)."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = region
    m = _SIFT_MARGIN_PX
    crop = (max(0, x0 - m), max(0, y0 - m), min(w, x1 + m), min(h, y1 + m))
    k, d = _sift_in(sift, image, crop, region)
    p = np.array([kp.pt for kp in k], np.float64).reshape(-1, 2) + np.array(crop[:2], np.float64)
    return TyreSift(region, p, d)


def sift_tyre_matches(sift: cv2.SIFT, img0: Image, img1: Image, rows: tuple[float, float],
                      cols: tuple[float, float], max_dy: float, ratio: float,
                      first: TyreSift | None = None) -> Matches:
    """SIFT matches of the tyre region (rows above the contact), for a first tyre
    motion; computed only while no tyre motion is known. `first`: frame t's SIFT computed
    ahead (used if it is of the same region).

    SIFT runs on crops: the region in frame t, its rows (+- max_dy) in frame t+k, each
    with a margin for the descriptors. A mask alone would still build the scale space of
    the whole frame: ~100 ms for the pair, ten frame periods the daemon's queue would
    have to hold (one crop pair is a fraction of that)."""
    h, w = img0.shape[:2]
    region = tyre_region(rows, cols, (h, w))
    if region is None:
        return Matches.empty()
    s0 = first if first is not None and first.region == region else sift_tyre(sift, img0, region)
    y0, y1 = region[1], region[3]
    m = _SIFT_MARGIN_PX
    b0, b1 = max(0, int(y0 - max_dy)), min(h, int(y1 + max_dy))
    c1 = (0, max(0, b0 - m), w, min(h, b1 + m))
    k1, d1 = _sift_in(sift, img1, c1, (0, b0, w, b1))
    d0 = s0.descriptors
    if d0 is None or d1 is None or len(s0.points) < 2 or len(k1) < 2:
        return Matches.empty()
    p0 = s0.points
    p1 = np.array([k.pt for k in k1], np.float64) + np.array(c1[:2], np.float64)
    i0, i1 = ratio_matches(d0, d1, ratio)
    if not i0:
        return Matches.empty()
    a, b = p0[i0], p1[i1]
    keep = np.abs(b[:, 1] - a[:, 1]) <= max_dy
    return Matches(a[keep], b[keep])


_SIFT_MARGIN_PX = 24  # around a crop: the descriptor windows of keypoints near its edge


def _sift_in(sift: cv2.SIFT, image: Image, crop: tuple[int, int, int, int],
             keep: tuple[int, int, int, int]
             ) -> tuple[Sequence[cv2.KeyPoint], npt.NDArray[np.float32] | None]:
    """SIFT on image[crop] (x0, y0, x1, y1), keypoints only inside `keep` (image px)."""
    cx0, cy0, cx1, cy1 = crop
    sub = np.ascontiguousarray(image[cy0:cy1, cx0:cx1])
    mask = np.zeros(sub.shape[:2], np.uint8)
    mask[keep[1] - cy0:keep[3] - cy0, keep[0] - cx0:keep[2] - cx0] = 255
    k, d = sift.detectAndCompute(sub, mask)
    return k, d

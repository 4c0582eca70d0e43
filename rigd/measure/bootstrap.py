"""The first pair's motions, before any motion model exists (estimator, step 2).

Motion-compensated tracking needs a predicted motion per surface. For the first pair
there is none: the road's shift is measured by phase correlation in strips of rows below
the contact (parallax shears it, so one shift per strip), the tyre is assumed to move like
the road at the contact row (the paper's no-slip start), and the tyre's actual motion is
bootstrapped from SIFT matches, which are invariant to its rotation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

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
                     sift: cv2.SIFT | None = None, ratio: float = 0.75
                     ) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """(displacement guess per point, road motion, tyre motion) for a pair without a model:
    the road's shift in strips of rows below the contact by phase correlation of high-passed
    images (the static shading, vignetting and the tyre's shadow would pull the peak to
    zero). One shift for the whole region fails at speed: parallax shears it by tens of
    pixels. Above the contact, the paper's no-slip start: the tyre moves like the road at
    the contact row. Where fewer than three strips correlate (at speed the lower strips
    shift by a good part of their width and blur), the shear is fitted to the road's SIFT
    matches instead, if `sift` is given. None when the region is too small or nothing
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
    if yc.size < 3 and sift is not None:
        matched = _road_sift_shifts(sift, img0, img1, (x0, y_lo, x1, y_hi), ratio)
        if matched is not None:
            yc, sh = matched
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


def _road_sift_shifts(sift: cv2.SIFT, img0: Image, img1: Image,
                      region: tuple[int, int, int, int], ratio: float
                      ) -> tuple[FloatArray, FloatArray] | None:
    """(rows, horizontal shifts) of the road's SIFT matches from `region` (x0, y0, x1, y1)
    of frame t into the same rows of frame t+k, any column (SIFT finds a match however
    far it moved); matches that move vertically by more than a few pixels are dropped
    (the road's motion is along the rows). None with fewer than six."""
    h, w = img0.shape[:2]
    x0, y0, x1, y1 = region
    m = _SIFT_MARGIN_PX
    dy = 8
    k0, d0 = _sift_in(sift, img0, (max(0, x0 - m), max(0, y0 - m), min(w, x1 + m),
                                   min(h, y1 + m)), region)
    k1, d1 = _sift_in(sift, img1, (0, max(0, y0 - dy - m), w, min(h, y1 + dy + m)),
                      (0, max(0, y0 - dy), w, min(h, y1 + dy)))
    if d0 is None or d1 is None or len(k0) < 6 or len(k1) < 2:
        return None
    off0 = np.array([max(0, x0 - m), max(0, y0 - m)], np.float64)
    off1 = np.array([0, max(0, y0 - dy - m)], np.float64)
    p0 = np.array([k.pt for k in k0], np.float64) + off0
    p1 = np.array([k.pt for k in k1], np.float64) + off1
    i0, i1 = ratio_matches(d0, d1, ratio)
    a, b = p0[i0].reshape(-1, 2), p1[i1].reshape(-1, 2)
    along = np.abs(b[:, 1] - a[:, 1]) <= dy
    if int(along.sum()) < 6:
        return None
    return a[along, 1], b[along, 0] - a[along, 0]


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

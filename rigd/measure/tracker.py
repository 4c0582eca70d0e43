"""Step 2: keypoints and their correspondences between two frames, behind one interface.

`extract` runs once per frame (in the worker pool: it touches no shared state), `match`
pairs an earlier frame's keypoints inside the contact-patch window with the later frame
(in the ordered stage). Two trackers:

- `SiftTracker`, the paper's: SIFT keypoints and descriptors; Euclidean nearest neighbour
  with Lowe's ratio test, candidates limited to a vertical search band.
- `LkTracker`: Shi-Tomasi corners followed by pyramidal Lucas-Kanade, seeded with the
  displacement predicted from the previous frame's velocity lines, with a forward-backward
  check. Several times faster; see `rigd bench-measure` and the README for the comparison.
  It needs keypoints only in frame t and only around the contact patch, so it detects
  them there, once per frame, when the frame is first paired (`detects_in_region`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure.config import MeasureConfig

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class FrameFeatures:
    """What one frame contributes to the pairs it takes part in; computed once."""

    image: Image
    points_raw: npt.NDArray[np.float32]  # (N, 2) keypoints in the raw (distorted) image
    points: FloatArray  # (N, 2) the same keypoints, undistorted
    descriptors: npt.NDArray[np.float32] | None = None  # SIFT (N, 128)
    #: the region (x0, y0, x1, y1) px the keypoints were detected in; None: not yet (the
    #: LK tracker detects in the contact-patch region when the frame is first paired)
    region: tuple[int, int, int, int] | None = None

    def covers(self, region: tuple[int, int, int, int]) -> bool:
        r = self.region
        return r is not None and (r[0] <= region[0] and r[1] <= region[1]
                                  and r[2] >= region[2] and r[3] >= region[3])


@dataclass(frozen=True, slots=True)
class TrackResult:
    index0: npt.NDArray[np.intp]  # which keypoints of the earlier frame were matched
    p1_raw: npt.NDArray[np.float32]  # their positions in the later frame (raw image)


class Tracker(abc.ABC):
    name: str = "?"
    #: keypoints are detected only in the region the pair needs (in the ordered stage),
    #: not over the whole frame in `extract`
    detects_in_region: bool = False

    def __init__(self, config: MeasureConfig) -> None:
        self.config = config

    @abc.abstractmethod
    def detect(self, image: Image, region: tuple[int, int, int, int] | None = None,
               split_y: float | None = None
               ) -> tuple[npt.NDArray[np.float32], FrameFeatures | None]:
        """Keypoints (N, 2) of the raw image (in `region` (x0, y0, x1, y1) px if given)
        and tracker-specific data; `split_y`: the contact row, where a detector that
        ranks its keypoints by strength ranks those above it (tyre) and below (road)
        apart."""

    @abc.abstractmethod
    def match(self, f0: FrameFeatures, f1: FrameFeatures, select0: npt.NDArray[np.intp],
              guess_d_px: FloatArray | None, max_dy_px: float) -> TrackResult:
        """Find keypoints `select0` of `f0` in `f1`. `guess_d_px`: predicted displacement."""


class SiftTracker(Tracker):
    name = "sift"

    def __init__(self, config: MeasureConfig) -> None:
        super().__init__(config)
        self._sift = cv2.SIFT_create(nfeatures=config.max_keypoints)
        self._matcher = cv2.BFMatcher(cv2.NORM_L2)

    def detect(self, image: Image, region: tuple[int, int, int, int] | None = None,
               split_y: float | None = None
               ) -> tuple[npt.NDArray[np.float32], FrameFeatures | None]:
        # the whole frame: frame t+k's keypoints are the candidates of the matching
        keypoints, descriptors = self._sift.detectAndCompute(image, None)
        pts = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
        if descriptors is None:
            descriptors = np.zeros((0, 128), np.float32)
        elif pts.shape[0]:
            # SIFT repeats a keypoint for each dominant orientation: one point, counted
            # once (duplicates would inflate the counts and shrink the standard errors).
            _, first = np.unique(np.round(pts * 8).astype(np.int64), axis=0, return_index=True)
            first = np.sort(first)
            pts, descriptors = pts[first], descriptors[first]
        h, w = image.shape[:2]
        extra = FrameFeatures(image, pts, pts.astype(np.float64), descriptors=descriptors,
                              region=(0, 0, w, h))
        return pts, extra

    def match(self, f0: FrameFeatures, f1: FrameFeatures, select0: npt.NDArray[np.intp],
              guess_d_px: FloatArray | None, max_dy_px: float) -> TrackResult:
        empty = TrackResult(np.zeros(0, np.intp), np.zeros((0, 2), np.float32))
        if f0.descriptors is None or f1.descriptors is None or select0.size == 0:
            return empty
        if f1.descriptors.shape[0] < 2:
            return empty
        d0 = f0.descriptors[select0]
        y0 = f0.points_raw[select0, 1]
        # Search band: candidates in the later frame within max_dy rows of the keypoint.
        band = np.abs(f1.points_raw[None, :, 1] - y0[:, None]) <= max_dy_px
        knn = self._matcher.knnMatch(d0, f1.descriptors, k=2, mask=band.astype(np.uint8))
        idx0: list[int] = []
        idx1: list[int] = []
        ratio = self.config.sift_ratio
        for pair in knn:
            if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
                idx0.append(pair[0].queryIdx)
                idx1.append(pair[0].trainIdx)
            elif len(pair) == 1:  # only one candidate in the band: no ratio test possible
                continue
        if not idx0:
            return empty
        i0 = np.asarray(idx0, np.intp)
        i1 = np.asarray(idx1, np.intp)
        # Keep one-to-one matches: a later keypoint claimed twice is ambiguous.
        uniq, counts = np.unique(i1, return_counts=True)
        keep = np.isin(i1, uniq[counts == 1])
        return TrackResult(select0[i0[keep]], f1.points_raw[i1[keep]].astype(np.float32))


# `max_keypoints` is per frame of up to this many pixels (VGA, where it was set); beyond,
# per this much of the image
_QUOTA_FRAME_PX = 640 * 480


class LkTracker(Tracker):
    name = "lk"
    # Only frame t's keypoints are needed (LK finds them in t+k), and only in the window
    # and the road region: a quarter of the frame, a quarter of the detector's cost.
    detects_in_region = True

    def detect(self, image: Image, region: tuple[int, int, int, int] | None = None,
               split_y: float | None = None
               ) -> tuple[npt.NDArray[np.float32], FrameFeatures | None]:
        c = self.config
        h, w = image.shape[:2]
        x0, y0, x1, y1 = region if region is not None else (0, 0, w, h)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        # Corners are ranked by strength, relative to the strongest in the area searched:
        # a textured road's outrank a dark tyre's and fill the quota, leaving the tyre a
        # handful. Above and below the contact row (tyre, road) each get their area's
        # share, ranked among themselves.
        bands = [(y0, y1)]
        if split_y is not None and y0 + 8 <= split_y <= y1 - 8:
            bands = [(y0, round(split_y)), (round(split_y), y1)]
        parts = [np.zeros((0, 2), np.float32)]
        if x1 - x0 >= 8:
            for b0, b1 in bands:
                if b1 - b0 < 8:
                    continue
                # What a whole-frame search with `max_keypoints` would keep in the band: its
                # area's share, and a third more (the contact patch is more textured than
                # the frame on average: 1.2-1.4x its share of the strongest corners). The
                # share of a frame no larger than VGA: a larger sensor's windows (fixed in
                # px) get the corners they get there, not fewer (at 1280 x 960 a quarter:
                # 3 of 6 scenes lost their tyres, TOO_FEW_TYRE).
                n_max = max(50 // len(bands),
                            round(1.3 * c.max_keypoints * (x1 - x0) * (b1 - b0)
                                  / min(w * h, _QUOTA_FRAME_PX)))
                corners = cv2.goodFeaturesToTrack(np.ascontiguousarray(image[b0:b1, x0:x1]),
                                                  maxCorners=n_max, qualityLevel=0.005,
                                                  minDistance=6, blockSize=7)
                if corners is not None:
                    parts.append(corners.reshape(-1, 2).astype(np.float32)
                                 + np.array([x0, b0], np.float32))
        pts = np.concatenate(parts)
        # OpenCV's Python binding cannot take prebuilt pyramids, so LK builds them per call.
        return pts, FrameFeatures(image, pts, pts.astype(np.float64), region=(x0, y0, x1, y1))

    def match(self, f0: FrameFeatures, f1: FrameFeatures, select0: npt.NDArray[np.intp],
              guess_d_px: FloatArray | None, max_dy_px: float) -> TrackResult:
        empty = TrackResult(np.zeros(0, np.intp), np.zeros((0, 2), np.float32))
        if select0.size == 0:
            return empty
        c = self.config
        p0 = f0.points_raw[select0].reshape(-1, 1, 2)
        guess = p0.copy()
        if guess_d_px is not None:
            guess = (p0 + guess_d_px.reshape(-1, 1, 2)).astype(np.float32)
        win = (c.lk_window_px, c.lk_window_px)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(f0.image, f1.image, p0, guess,
                                              winSize=win, maxLevel=c.lk_levels,
                                              criteria=criteria,
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(f1.image, f0.image, p1,
                                                p0.copy(), winSize=win, maxLevel=c.lk_levels,
                                                criteria=criteria,
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < c.lk_max_fb_error_px)
        h, w = f1.image.shape[:2]
        q = p1.reshape(-1, 2)
        ok &= (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        return TrackResult(select0[ok], q[ok].astype(np.float32))


class CompensatedLk:
    """Lucas-Kanade after compensating a predicted surface motion (used by `LkTracker`).

    LK models a window's motion as a translation. The tyre turns by ~8 degrees per frame at
    4 m/s and the road's speed changes by ~0.2 px per row per frame (parallax), so a
    17 px window deforms by about a pixel: LK then drifts towards whichever part of the
    window has the most texture. Warping frame t+k back by the surface's predicted motion
    H (the previous pair's homography) leaves a small, nearly rigid residual motion that LK
    measures accurately; the match is H applied to the point plus that residual.
    """

    @staticmethod
    def track(img0: Image, img1: Image, p0: npt.NDArray[np.float32], h_pred: FloatArray,
              *, window_px: int, levels: int, max_fb_px: float, iterations: int = 20
              ) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float32], FloatArray]:
        """(ok mask, positions in img1, forward-backward errors px) of the raw points p0
        (N, 2) of img0."""
        n = p0.shape[0]
        if n == 0:
            return np.zeros(0, bool), np.zeros((0, 2), np.float32), np.zeros(0)
        h, w = img0.shape[:2]
        m = window_px + 8
        x0 = int(max(0, np.floor(p0[:, 0].min()) - m))
        y0 = int(max(0, np.floor(p0[:, 1].min()) - m))
        x1 = int(min(w, np.ceil(p0[:, 0].max()) + m))
        y1 = int(min(h, np.ceil(p0[:, 1].max()) + m))
        t = np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
        warped = cv2.warpPerspective(img1, h_pred @ t, (x1 - x0, y1 - y0),
                                     flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_REPLICATE)
        crop = np.ascontiguousarray(img0[y0:y1, x0:x1])
        q0 = (p0 - np.array([x0, y0], np.float32)).reshape(-1, 1, 2).astype(np.float32)
        win = (window_px, window_px)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, 0.01)
        q1, st1, _ = cv2.calcOpticalFlowPyrLK(crop, warped, q0, q0.copy(), winSize=win,
                                              maxLevel=levels, criteria=criteria,
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(warped, crop, q1, q0.copy(), winSize=win,
                                                maxLevel=levels, criteria=criteria,
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        fb = np.linalg.norm((back - q0).reshape(-1, 2), axis=1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < max_fb_px)
        # Back to frame t+k: the residual position in the warped crop, through H.
        r = q1.reshape(-1, 2).astype(np.float64) + np.array([x0, y0], np.float64)
        q = r @ h_pred[:, :2].T + h_pred[:, 2]
        den = np.where(np.abs(q[:, 2]) < 1e-12, 1e-12, q[:, 2])
        p1 = (q[:, :2] / den[:, None]).astype(np.float32)
        ok &= (p1[:, 0] >= 0) & (p1[:, 0] < w) & (p1[:, 1] >= 0) & (p1[:, 1] < h)
        return ok, p1, fb.astype(np.float64)


def make_tracker(config: MeasureConfig) -> Tracker:
    return {"sift": SiftTracker, "lk": LkTracker}[config.tracker](config)

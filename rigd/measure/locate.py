"""Where the contact patch is in the image, found from one frame pair (before the windows).

The windows of step 2 sit on the contact row; started in the wrong place (a camera aimed
higher or lower than the image's middle) they hold only road, or only tyre, and the
eq. 7 update (a few px a frame) cannot walk them to a contact 70 px away. So the first
moving pair locates the contact over the whole image:

1. SIFT over both frames, matched with Lowe's ratio test (invariant to the tyre's turn);
   and blocks of the image's lower half matched by correlation (`road_block_matches`):
   at speed the ratio test rejects most of the near road's SIFT matches (alike stones a
   third of the image apart), and the lowest SIFT matches left were the tyre's. (Blocks
   of the lowest third only gave a road motion that, extrapolated up to the contact, did
   not explain the road there: the chord was found 60 px low.)
2. The road: the image's lowest matches are road in any placement that sees the contact
   patch from above; the homography they agree on (RANSAC), grown to every match it
   explains, is the road plane's motion.
3. The tyre: the largest rigid motion (a homography of the sidewall plane) among the
   moving matches the road does not explain, lying above the road; or, if there is none,
   the matches fixed in the image (a locked wheel). If one homography explains the road
   and this "tyre" alike, the pair cannot tell them apart (too slow): nothing is found.
4. Its lowest matches per column give the edge roughly (a keypoint sits a few px above
   it); `dense_contact` with both motions, on a band from there down, gives the chord.

Nothing is returned unless the road moves, tyre and road move apart, the chord spans
several column blocks and road is seen below it (a chord under every road match is the
road beside the tyre taken for the road); the caller then keeps its start (and may try a
later pair). A chord the road moves less than `MIN_CHORD_SHIFT_PX` in the pair is
returned `too_short`: the caller tries a longer pair, not this chord.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure._motion_kernels import inliers_of
from rigd.measure.bootstrap import ratio_matches, road_block_matches
from rigd.measure.contact import dense_contact

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

_ROAD_PX = 2.0  # RANSAC / inlier threshold of the road's motion
_TYRE_PX = 3.0  # ... of the tyre's (the bulged sidewall is not quite a plane)
_STILL_PX = 1.0  # a match moving less is fixed in the image
_MIN_ROAD_SHIFT_PX = 2.0  # the road's median shift: below, nothing tells the surfaces apart
_MIN_POINTS = 8  # per motion (a homography has 8 parameters)
_BIN_PX = 32  # column bins of the coarse edge
_CHORD_TOL_PX = 8.0  # bins whose lowest tyre match is this close to the lowest: the chord
_BAND_ABOVE_PX = 16  # the dense band: from this far above the lowest tyre match ...
_BAND_BELOW_PX = 160  # ... to this far below it (a keypoint may sit far above the edge)
_MIN_CHORD_BLOCKS = 3  # fewer agreeing column blocks: not believed
#: a chord the road's motion carries less far than this in the pair is not believed: the
#: surfaces part by a fraction of that shift (the slip, the velocity gradients), twice the
#: road's inlier band is the least the dense search tells apart. At 2 px a frame 4 of 20
#: scenes' first pairs put the chord 65-125 px above the contact, each with a shift of
#: 0.25-1.2 px there; at 3 px a frame every chord found was right, with 3.0-3.2 px.
MIN_CHORD_SHIFT_PX = 2.0 * _ROAD_PX
_BLOCK_ROWS_FRACTION = 0.5  # the image's lower half: road blocks matched by correlation


@dataclass(frozen=True, slots=True)
class LocatedContact:
    """The contact chord found over the whole image (frame t of the pair)."""

    x_px: float  # the chord's centre column
    y_px: float  # its row
    n_blocks: int  # column blocks on the chord
    n_road: int  # matches of each surface
    n_tyre: int
    #: how far the road's motion carries the chord's centre in the pair (px)
    road_shift_px: float

    @property
    def too_short(self) -> bool:
        """The pair's road moved too little at the chord for it to be believed: a longer
        pair may locate it (`MIN_CHORD_SHIFT_PX`)."""
        return not self.road_shift_px >= MIN_CHORD_SHIFT_PX


def _road_motion(p0: FloatArray, p1: FloatArray) -> FloatArray | None:
    """The homography of the lowest matches, grown to all it explains (refitted twice)."""
    n_seed = max(12, len(p0) * 15 // 100)
    seed = np.argsort(p0[:, 1])[-n_seed:]
    h, _ = cv2.findHomography(p0[seed], p1[seed], cv2.RANSAC, _ROAD_PX)
    for _ in range(2):
        if h is None:
            return None
        road = inliers_of(h, p0, p1, _ROAD_PX)
        if road.sum() < _MIN_POINTS:
            return None
        refit, _ = cv2.findHomography(p0[road], p1[road], cv2.RANSAC, _ROAD_PX)
        h = refit if refit is not None else h
    return None if h is None else np.asarray(h, np.float64)


def _tyre_motion(p0: FloatArray, p1: FloatArray, road: npt.NDArray[np.bool_],
                 not_tyre: npt.NDArray[np.bool_]
                 ) -> tuple[FloatArray, npt.NDArray[np.bool_]] | None:
    """(homography, its matches) of the tyre among the matches the road does not explain
    (and that are not `not_tyre`: the road's blocks)."""
    shift = np.linalg.norm(p1 - p0, axis=1)
    moving = ~road & ~not_tyre & (shift >= _STILL_PX)
    if moving.sum() >= _MIN_POINTS:
        h, _ = cv2.findHomography(p0[moving], p1[moving], cv2.RANSAC, _TYRE_PX)
        if h is not None:
            tyre = moving & inliers_of(h, p0, p1, _TYRE_PX)
            # the tyre stands on the road: its matches lie above the road's
            if (tyre.sum() >= _MIN_POINTS
                    and np.median(p0[tyre, 1]) < np.median(p0[road, 1])):
                return np.asarray(h, np.float64), tyre
    still = ~road & ~not_tyre & (shift < _STILL_PX)
    if still.sum() >= _MIN_POINTS:  # a locked wheel (or nothing but the background)
        return np.eye(3), still
    return None


def _one_plane(p0: FloatArray, p1: FloatArray, road: npt.NDArray[np.bool_],
               tyre: npt.NDArray[np.bool_]) -> FloatArray | None:
    """The homography of road and tyre together if it explains nine in ten of each (the
    two are one plane's motion), else None. A turning tyre and the road it rolls on move
    alike only along the contact; over the sidewall's rows they part."""
    both = road | tyre
    h, _ = cv2.findHomography(p0[both], p1[both], cv2.RANSAC, _ROAD_PX)
    if h is None:
        return None
    for part in (road, tyre):
        if inliers_of(h, p0[part], p1[part], _ROAD_PX).mean() < 0.9:
            return None
    return np.asarray(h, np.float64)


def _coarse_chord(tyre_p: FloatArray) -> tuple[float, tuple[float, float]] | None:
    """(row, column span) of the lowest tyre matches: per column bin the second lowest
    (one stray match does not set it), the bins within a few px of the lowest."""
    bins = (tyre_p[:, 0] // _BIN_PX).astype(np.int64)
    lows: dict[int, float] = {}
    for b in np.unique(bins):
        ys = np.sort(tyre_p[bins == b, 1])
        if ys.size >= 2:
            lows[int(b)] = float(ys[-2])
    if not lows:
        return None
    y_low = max(lows.values())
    chord = [b for b, y in lows.items() if y >= y_low - _CHORD_TOL_PX]
    return y_low, (float(min(chord) * _BIN_PX), float((max(chord) + 1) * _BIN_PX))


def locate_contact(img0: Image, img1: Image, sift: cv2.SIFT, *, ratio: float = 0.8,
                   max_dy_ratio: float = 0.35) -> LocatedContact | None:
    """The contact chord of frame t from the pair (img0, img1) of undistorted frames
    (`max_dy_ratio`: the road blocks' vertical motion allowed, as a fraction of their
    horizontal one)."""
    k0, d0 = sift.detectAndCompute(img0, None)
    k1, d1 = sift.detectAndCompute(img1, None)
    if d0 is None or d1 is None or len(k0) < 2 or len(k1) < 2:
        return None
    i0, i1 = ratio_matches(d0, d1, ratio)
    h = img0.shape[0]
    b0, b1 = road_block_matches(img0, img1, (h - round(_BLOCK_ROWS_FRACTION * h), h),
                                max_dy_ratio)
    if len(i0) + len(b0) < 3 * _MIN_POINTS:
        return None
    p0 = np.vstack([np.array([k0[i].pt for i in i0], np.float64).reshape(-1, 2), b0])
    p1 = np.vstack([np.array([k1[i].pt for i in i1], np.float64).reshape(-1, 2), b1])
    # the blocks are the road's evidence only: positioned to 2 px, the few the road's
    # motion leaves out (a slow pair's road and tyre move alike) joined the tyre's and
    # set its lowest row 180 px below the contact (seed 20, pitched 8 degrees down)
    block = np.arange(len(p0)) >= len(i0)
    h_road = _road_motion(p0, p1)
    if h_road is None:
        return None
    road = inliers_of(h_road, p0, p1, _ROAD_PX)
    if np.median(np.linalg.norm(p1[road] - p0[road], axis=1)) < _MIN_ROAD_SHIFT_PX:
        return None
    tyre = _tyre_motion(p0, p1, road, block)
    if tyre is not None and _one_plane(p0, p1, road, tyre[1]) is not None:
        # one plane's motion explains the "tyre" and the road alike: with the road's
        # blocks over the lower half this is no longer road higher up that the lowest
        # matches' motion did not reach (that "tyre" was taken into the road, and the tyre
        # looked for again: at 0.5 m/s the second search took 19 stray matches for it and
        # put the chord 35 px low, seed 162), but a pair too slow to tell them apart
        return None
    if tyre is None:
        return None
    h_tyre, on_tyre = tyre
    coarse = _coarse_chord(p0[on_tyre])
    if coarse is None:
        return None
    y_low, (x_lo, x_hi) = coarse
    # the dense search's columns: the coarse chord and a few blocks either side (the
    # bins only hold the keypoints, the chord may be wider)
    dense = dense_contact(img0, img1, h_road, h_tyre,
                          rows=(y_low - _BAND_ABOVE_PX, y_low + _BAND_BELOW_PX),
                          cols=(x_lo - 2 * _BIN_PX, x_hi + 2 * _BIN_PX),
                          # at the fast end the road moves a third of the image a frame:
                          # blocks it carries out of the image are no evidence (seed 34
                          # at 200 px a frame had its chord put 137 px low by them)
                          in_image_only=True)
    if dense is None or dense.n_blocks < _MIN_CHORD_BLOCKS:
        return None
    if int((p0[road, 1] > dense.y_px).sum()) < _MIN_POINTS:
        # the road is seen below the contact: a chord under the road's matches came from
        # road beside the tyre taken for the road (the near road's matches lost at speed)
        return None
    at = h_road @ np.array([dense.x_px, dense.y_px, 1.0])
    shift = float(np.hypot(at[0] / at[2] - dense.x_px, at[1] / at[2] - dense.y_px))
    return LocatedContact(dense.x_px, dense.y_px, dense.n_blocks, int(road.sum()),
                          int(on_tyre.sum()), shift)

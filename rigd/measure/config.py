"""Parameters of the measurement, with the reasons for their defaults.

Pixel quantities refer to the undistorted 640x480 image unless a name says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from rigd.errors import ConfigError

TRACKERS = ("lk", "sift")
CONTACT_METHODS = ("midpoint", "boundary", "changepoint", "dense")
VELOCITY_METHODS = ("line", "homography")


@dataclass(frozen=True, slots=True)
class MeasureConfig:
    # -- tracker (step 2) -------------------------------------------------------------
    tracker: str = "lk"  # "lk" (pyramidal Lucas-Kanade, fast) or "sift" (the paper's)
    max_keypoints: int = 1500  # per frame; bounds the cost of matching
    max_road_points: int = 100  # road keypoints (below the contact) tracked per pair (0: all)
    sift_ratio: float = 0.75  # Lowe's nearest / second-nearest distance ratio test
    lk_window_px: int = 17  # OpenCV's LK takes 17 px windows in half the time of 21 (its
    # SIMD rows: 0.37 against 0.70 ms for 200 points); the same accuracy on 240 scenes
    lk_levels: int = 4
    lk_max_fb_error_px: float = 0.7  # forward-backward consistency: rejects drift
    lk_comp_levels: int = 0  # pyramid levels after motion compensation (small residuals:
    # none needed, a third of the cost of two; the same accuracy on the synthetic scenes)
    lk_comp_iterations: int = 10  # LK steps per point after compensation (the residual is
    # small: 10 give the accuracy of 20 on the scenes, for 13 % less LK time)
    # -- windows (steps 2, 4, 6) --------------------------------------------------------
    initial_contact_y_px: float | None = None  # None: the middle of the image
    # without initial_contact_y_px the first moving pairs locate the contact over the
    # whole image (rigd.measure.locate: SIFT, the road's and the tyre's motions, the dense
    # edge; ~0.2 s once): a camera aimed higher or lower puts the contact beyond the
    # reach of windows started mid-image (their columns stay as configured). At most
    # this many pairs try (0: never; the windows start mid-image): after one that found
    # nothing, the next two pairs, then `locate_retry_s` apart; after a chord found, only
    # if none of the 20 pairs after it was well measured
    locate_attempts: int = 10
    locate_retry_s: float = 0.5
    window_half_height_px: int = 70  # tyre above / road below the contact point
    window_margin_x_px: int = 16  # keep keypoints away from the left/right borders
    contact_x_px: float | None = None  # the window's centre column; None: image centre
    window_half_width_px: int = 220  # a small window: the road beside the tyre stays out
    road_gap_px: int = 12  # the road-only region starts this far below the contact
    road_height_px: int = 90  # and is this tall (clipped to the image)
    # -- step 3: vertical outliers --------------------------------------------------------
    max_dy_px: float = 3.0  # allowed vertical motion per frame pair, plus ...
    max_dy_ratio: float = 0.35  # ... this fraction of the horizontal motion (rotation)
    # -- step 4: road homography ------------------------------------------------------------
    homography_ransac_px: float = 1.0
    road_seed_error_px: float = 0.35  # "very low" homography error that seeds the road
    # -- step 5: clustering ------------------------------------------------------------------
    cluster_threshold: float = 0.6  # in normalised units (zero mean, unit variance)
    cluster_linkage_k: int = 3  # distance to the k nearest members (0: global centroid)
    error_clip_px: float = 12.0  # homography errors are clipped before normalising
    # highest tyre points carried to seed the next frame: at a low slip and speed the
    # tyre near the contact moves like the road, and the road's cluster grew up over it
    # from below while 6 seeds held the window's top (seed 1029: 77 % valid, now 97.5)
    tyre_seed_count: int = 20
    tyre_seed_range_px: float = 60.0  # first frame: tyre seeds this far above the road
    tyre_seed_speed_tol: float = 0.15  # first frame: |v - v_road| / |v_road| (no slip)
    # -- step 6: contact point ---------------------------------------------------------------
    contact_gain: float = 0.6  # c in eq. 7: the dense edge is precise (~0.5 px), bounce is fast
    contact_max_step_px: float = 3.0  # per frame; a wild estimate cannot throw R_y
    contact_max_innovation_px: float = 15.0  # beyond: the sample is not valid
    # "midpoint" (the paper: halfway between the clusters' centres), "boundary" (the row
    # separating tyre from road points) or "changepoint" (where the velocity profile
    # changes from the tyre's line to the road's: see contact.changepoint_row)
    # or "dense" (every pixel near the tyre's lower edge compared with the road's and the
    # tyre's motion models: see contact.dense_contact; the default)
    contact_method: str = "dense"
    dense_block_px: int = 16  # column blocks of the dense edge search
    dense_chord_tol_px: float = 3.0  # blocks this close to the lowest edge form the chord
    # -- steps 7, 8: velocities ----------------------------------------------------------------
    line_ransac_rel: float = 0.02  # inlier band of the velocity lines, relative to |v|
    line_ransac_min_px_s: float = 8.0  # ... but never narrower than this
    line_ransac_iterations: int = 60
    gradient_t_min: float = 4.0  # tyre gradient is used when its t-statistic exceeds this
    # "line": the paper's parallax line (road) and mean / gradient line (tyre) against the
    # row; "homography": each surface's fitted plane motion evaluated at the contact point
    # (x and y), central difference (see motion.py). The lines are fitted either way.
    velocity_method: str = "homography"
    motion_ransac_px: float = 0.6  # inlier threshold of the surfaces' homographies (k=1)
    # rows just above the edge whose residual motion against the tyre's homography is
    # measured densely and extrapolated to the contact (0: off); see quality.edge_shift_profile
    edge_rows_px: int = 32
    # the bulge changes the tyre's speed at the edge by a small fraction (~1 % on the
    # synthetic tyres); a correction beyond this means the tyre's motion model does not
    # describe the edge (too few or wrong points): the sample is not valid
    max_edge_correction: float = 0.03
    # the correction (a fraction of the tyre's speed) averaged over the pairs with this
    # gain: it is geometry, slow, and one pair's measurement is noisy (1: per pair)
    edge_correction_gain: float = 0.2
    recruit_by_motion: bool = True  # surface models take every match they explain
    compensate_motion: bool = True  # LK on frame t+k warped back by the predicted motion
    # -- step 9: slip, variable frequency sampling ------------------------------------------------
    # pair frames further apart when the road moves less: a match's noise (~0.05 px) stays
    # well below a slip point of the displacement
    min_displacement_px: float = 12.0
    max_interval_frames: int = 8
    max_pair_dt_s: float = 0.2  # older partners are a gap, not a measurement
    # the slip's rate (which carries a pair's mean slip to its later frame) is fitted to
    # the well-measured pairs of at most this long ago (the ICI rule picks how many)
    slip_rate_window_s: float = 0.2
    # -- step 10: validity ------------------------------------------------------------
    min_matches: int = 20
    min_road: int = 10
    min_tyre: int = 8
    min_motion_inliers: int = 16  # a homography has 8 parameters: twice that many points
    # a tyre motion that predicts its own points as the road's does, to within this
    # fraction of the road's displacement (90 % of them), is road: the tyre was not found
    min_tyre_road_difference: float = 0.05
    # a tyre whose points move less than this fraction of the road's displacement stands
    # still: believed only when the previous pair's tyre nearly did too (see estimator)
    max_static_fraction: float = 0.08
    max_slip_sigma: float = 0.01  # standard error of the slip above this: not valid
    # a pair's mean carried further than this to its frame (its rate times half the
    # pair) is not valid: the carry is a forecast, and a rate that stopped at its start
    # (a release ending) would leave the sample that far off, and its noise on top
    max_slip_carry: float = 0.04
    slip_range: tuple[float, float] = (-1.6, 0.8)  # physically plausible

    @property
    def low_speed_px(self) -> float:
        """A pair whose road moves less than this (px) is LOW_SPEED: too short a baseline
        for a slip, or for the quantities measured relative to the speed."""
        return 0.5 * self.min_displacement_px

    def __post_init__(self) -> None:
        self._check_numbers()
        if self.tracker not in TRACKERS:
            raise ValueError(f"tracker must be one of {TRACKERS}, not {self.tracker!r}")
        if self.contact_method not in CONTACT_METHODS:
            raise ValueError(f"contact_method must be one of {CONTACT_METHODS}")
        if self.velocity_method not in VELOCITY_METHODS:
            raise ValueError(f"velocity_method must be one of {VELOCITY_METHODS}")
        if not 0.0 < self.contact_gain <= 1.0:
            raise ValueError("contact_gain (eq. 7's c) must be in (0, 1]")
        if not 0.0 < self.slip_rate_window_s <= 0.5:
            raise ValueError("slip_rate_window_s must be in (0, 0.5] s")
        if not 0.0 < self.edge_correction_gain <= 1.0:
            raise ValueError("edge_correction_gain must be in (0, 1]")
        if self.locate_attempts < 0 or self.locate_retry_s < 0:
            raise ValueError("locate_attempts and locate_retry_s must be >= 0")
        if not 0.0 <= self.min_tyre_road_difference < 1.0:
            raise ValueError("min_tyre_road_difference must be in [0, 1)")

    def _check_numbers(self) -> None:
        """Every number finite and in its domain (a window of 0 px, NaN for a limit or a
        slip range of text would fail every frame or pass everything)."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or value is None or isinstance(value, str):
                continue
            if f.name == "slip_range":
                if not (len(value) == 2 and all(_is_number(v) for v in value)
                        and math.isfinite(value[0]) and math.isfinite(value[1])
                        and value[0] < value[1]):
                    raise MeasureFieldError(f.name, "must be [low, high], two numbers, "
                                            f"low < high, not {list(value)!r}")
                continue
            lowest = _MIN_INT.get(f.name, 0)
            if not (_is_number(value) and math.isfinite(value) and value >= lowest):
                raise MeasureFieldError(f.name, f"must be a finite number >= {lowest}, "
                                        f"not {value!r}")
        if not 0.0 < self.sift_ratio <= 1.0:
            raise MeasureFieldError("sift_ratio", "must be in (0, 1]")
        if not self.max_slip_sigma > 0.0:
            raise MeasureFieldError("max_slip_sigma", "must be > 0")
        if not self.max_slip_carry > 0.0:
            raise MeasureFieldError("max_slip_carry", "must be > 0")

    @classmethod
    def from_mapping(cls, values: dict[str, Any], file: str = "<config>",
                     section: str = "measure") -> MeasureConfig:
        """Build from a TOML table; unknown keys and bad values name the file and key."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in values.items():
            if key not in fields:
                known = ", ".join(fields)
                raise ConfigError(file, f"{section}.{key}", f"unknown key (known: {known})")
            default = getattr(cls(), key)
            if isinstance(default, tuple):
                value = tuple(value)
            elif isinstance(default, float) and isinstance(value, int):
                value = float(value)
            elif default is not None and not isinstance(value, type(default)):
                raise ConfigError(file, f"{section}.{key}",
                                  f"expected {type(default).__name__}, got {type(value).__name__}")
            kwargs[key] = value
        try:
            return cls(**kwargs)
        except MeasureFieldError as err:
            raise ConfigError(file, f"{section}.{err.field}", err.reason) from err
        except ValueError as err:
            raise ConfigError(file, section, str(err)) from err


class MeasureFieldError(ValueError):
    """A `MeasureConfig` field out of its domain (`field`: its name)."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field} {reason}")
        self.field = field
        self.reason = reason


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


# integer fields whose smallest sensible value is not 0 (OpenCV's LK needs a window of
# at least 3 px; a homography 4 points; the others count things the method needs one of)
_MIN_INT = {"max_keypoints": 1, "lk_window_px": 3, "lk_comp_iterations": 1,
            "window_half_height_px": 1, "window_half_width_px": 1, "road_height_px": 1,
            "tyre_seed_count": 1, "dense_block_px": 2,
            "line_ransac_iterations": 1, "edge_rows_px": 1, "max_interval_frames": 1,
            "min_matches": 1, "min_road": 1, "min_tyre": 1, "min_motion_inliers": 4}

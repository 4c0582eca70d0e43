"""Plain data passed between the measurement steps and out to the publishers."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class Reason(enum.IntEnum):
    """Why a sample is not valid. `OK` is the only reason of a valid sample.

    The numbers are on CAN (configs/rigd.dbc, `SlipReason`): never renumber, only append.
    """

    OK = 0
    STARTING = 1  # no previous frame to pair with yet
    TOO_FEW_MATCHES = 2  # the tracker found too few correspondences
    NO_ROAD_PLANE = 3  # road-plane homography could not be estimated
    TOO_FEW_ROAD = 4  # too few points in the road cluster
    TOO_FEW_TYRE = 5  # too few points in the tyre cluster
    ROAD_FIT_FAILED = 6  # parallax line through the road points failed or is too noisy
    LOW_SPEED = 7  # road displacement too small to measure, even over the longest interval
    FRAME_GAP = 8  # the frames of the pair are too far apart in time (drops, stall)
    CAMERA_STALLED = 9  # no frame arrived in time (trigger stopped?)
    CAMERA_DISCONNECTED = 10
    BAD_FRAME = 11  # incomplete or corrupt image
    INCONSISTENT = 12  # fit residuals too large or slip outside the physical range
    STALE = 13  # the value is older than the receiver's freshness limit
    BOOTSTRAPPING = 14  # sent unmeasured, on time, while the tyre's first motion is found
    OVERLOAD = 15  # sent unmeasured, at once: the frame waited too long for the measurement
    RATE_UNKNOWN = 16  # a run's first pairs: the slip's rate and its change not yet measured,
    #                   so the pair's mean cannot be carried to its frame; or carried further
    #                   than max_slip_carry (a forecast that large is not a measurement)


@dataclass(frozen=True, slots=True)
class SlipSample:
    """One measurement from a frame pair; image quantities in px, px/s, times in s/ns."""

    frame: int  # index (or sequence number) of the later frame of the pair
    t_ns: int  # timestamp of the later frame
    dt_s: float  # true time between the two frames of the pair
    slip: float  # (V_tyre - V_road) / V_road, SAE sign; NaN when not measured
    v_tyre_px_s: float
    v_road_px_s: float
    contact_y_px: float  # filtered contact-point row (eq. 7): the rolling-radius signal
    n_tyre: int
    n_road: int
    n_outlier: int
    road_fit_rms_px_s: float  # RMS residual of the road parallax line fit
    tyre_fit_rms_px_s: float  # RMS residual of the tyre velocity model
    tyre_gradient_px_s_per_px: float  # d v_tyre / d row used (0 when averaged)
    valid: bool
    reason: Reason

    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9

    @classmethod
    def unmeasured(cls, t_ns: int, frame: int, reason: Reason,
                   contact_y_px: float = math.nan) -> SlipSample:
        """The sample of a frame not measured, for `reason` (never valid)."""
        nan = math.nan
        return cls(frame=frame, t_ns=t_ns, dt_s=0.0, slip=nan, v_tyre_px_s=nan,
                   v_road_px_s=nan, contact_y_px=contact_y_px, n_tyre=0, n_road=0,
                   n_outlier=0, road_fit_rms_px_s=nan, tyre_fit_rms_px_s=nan,
                   tyre_gradient_px_s_per_px=0.0, valid=False, reason=reason)

"""Step 9: slip ratio from the two velocities at the contact point (eq. 8, SAE sign).

`s = (V_tyre - V_road) / V_road`: braking is negative, a locked wheel -1, a wheel turning
backwards below -1. Image velocities of the tyre and road at the same image point share
the same depth, so the unknown scale (px per metre) cancels.
"""

from __future__ import annotations

import math


def slip_ratio(v_tyre_px_s: float, v_road_px_s: float) -> float:
    if v_road_px_s == 0.0:
        return math.nan
    return (v_tyre_px_s - v_road_px_s) / v_road_px_s


def slip_sigma(v_tyre_px_s: float, se_tyre_px_s: float, v_road_px_s: float,
               se_road_px_s: float) -> float:
    """First-order standard error of the slip from the velocities' standard errors."""
    if v_road_px_s == 0.0:
        return math.inf
    a = se_tyre_px_s / v_road_px_s
    b = v_tyre_px_s * se_road_px_s / v_road_px_s**2
    return math.sqrt(a * a + b * b)


def interval_frames(v_road_px_s: float | None, frame_dt_s: float, *, min_displacement_px: float,
                    max_frames: int) -> int:
    """Variable frequency sampling: how many frame intervals to measure over so that the
    road moves at least `min_displacement_px` (low speed needs a longer baseline)."""
    if v_road_px_s is None or not math.isfinite(v_road_px_s) or frame_dt_s <= 0:
        return 1
    per_frame = abs(v_road_px_s) * frame_dt_s
    if per_frame <= 0:
        return max_frames
    return max(1, min(max_frames, math.ceil(min_displacement_px / per_frame)))

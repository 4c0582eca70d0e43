"""Encoding sensor frames with the DBC: what the rig's sensors send (used by the twins)."""

from __future__ import annotations

import math

import can
import cantools.database

from drivers.can_sensors.types import WftReading

TWO_PI = 2.0 * math.pi
_ANGLE_MAX = 6.2831  # the DBC's WFT_WheelAngle maximum


def _frame(db: cantools.database.Database, name: str, values: dict[str, float]) -> can.Message:
    m = db.get_message_by_name(name)
    return can.Message(arbitration_id=m.frame_id, data=m.encode(values, strict=True),
                       is_extended_id=False)


def _clamp(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


def wft_frames(db: cantools.database.Database, reading: WftReading) -> list[can.Message]:
    """WFT_Forces, WFT_Moments, WFT_Angle for one sample (values saturate at the DBC's
    limits; the angle is split into revolutions (int16, wrapping) and 0..2 pi)."""
    seq = reading.seq % 256
    revs = math.floor(reading.wheel_angle_rad / TWO_PI)
    within = reading.wheel_angle_rad - revs * TWO_PI
    within = round(within, 4)
    if within > _ANGLE_MAX:  # rounds up to a full turn
        within = 0.0
        revs += 1
    revs = (revs + 32768) % 65536 - 32768
    f = 32767.0
    mm = 6553.4
    return [
        _frame(db, "WFT_Forces", {"WFT_Fx": _clamp(reading.fx_n, -f, f),
                                  "WFT_Fy": _clamp(reading.fy_n, -f, f),
                                  "WFT_Fz": _clamp(reading.fz_n, -f, f),
                                  "WFT_ForcesSeq": seq}),
        _frame(db, "WFT_Moments", {"WFT_Mx": _clamp(reading.mx_nm, -mm, mm),
                                   "WFT_My": _clamp(reading.my_nm, -mm, mm),
                                   "WFT_Mz": _clamp(reading.mz_nm, -mm, mm),
                                   "WFT_MomentsSeq": seq}),
        _frame(db, "WFT_Angle", {"WFT_WheelAngle": within, "WFT_Revolutions": revs,
                                 "WFT_SampleTime": (reading.device_time_us or 0) % 65536,
                                 "WFT_AngleSeq": seq}),
    ]


def gnss_frame(db: cantools.database.Database, speed_m_s: float, fix_quality: int,
               valid: bool, seq: int) -> can.Message:
    return _frame(db, "GNSS_Speed", {"GNSS_SpeedOverGround": _clamp(speed_m_s, 0.0, 65.535),
                                     "GNSS_FixQuality": fix_quality, "GNSS_Valid": int(valid),
                                     "GNSS_Seq": seq % 256})


def laser_frame(db: cantools.database.Database, distance_m: float | None,
                seq: int) -> can.Message:
    """None: the laser reports no valid distance."""
    d = 0.0 if distance_m is None else _clamp(distance_m, 0.0, 16.777215)
    return _frame(db, "Laser_Distance", {"Laser_Distance": d,
                                         "Laser_Valid": int(distance_m is not None),
                                         "Laser_Seq": seq % 256})

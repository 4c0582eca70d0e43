"""GPS readings, the same type from every source (NMEA, UBX, CAN)."""

from __future__ import annotations

import enum
from dataclasses import dataclass

KNOT_M_S = 1852.0 / 3600.0  # one knot in m/s


class FixQuality(enum.IntEnum):
    """NMEA GGA fix quality (also on CAN, GNSS_FixQuality)."""

    INVALID = 0
    GPS = 1
    DGPS = 2
    PPS = 3
    RTK_FIXED = 4
    RTK_FLOAT = 5
    ESTIMATED = 6  # dead reckoning
    MANUAL = 7
    SIMULATION = 8


class GpsSource(enum.IntEnum):
    NMEA_RMC = 1
    NMEA_VTG = 2
    UBX_NAV_PVT = 3
    CAN = 4


@dataclass(frozen=True, slots=True)
class GpsReading:
    """One speed report.

    `t_ns` is the host monotonic time the message was received. `speed_m_s` is NaN when
    the message carried no speed; `valid` is True only with a finite speed from a fix the
    receiver itself reports as valid. `seq` numbers the messages the parser accepted
    (all types, checksum good), so gaps are visible. `utc_tod_s` is the receiver's UTC
    time of day in seconds when the message has one.
    """

    t_ns: int
    speed_m_s: float
    fix_quality: FixQuality
    valid: bool
    source: GpsSource
    seq: int
    utc_tod_s: float | None = None
    course_deg: float | None = None
    speed_acc_m_s: float | None = None  # 1-sigma speed accuracy (UBX NAV-PVT sAcc)

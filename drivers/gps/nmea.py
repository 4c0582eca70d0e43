"""NMEA 0183 sentences: checksum, and the RMC/VTG/GGA fields rigd uses (via pynmea2)."""

from __future__ import annotations

import datetime
import enum
import math
from dataclasses import dataclass

import pynmea2

from drivers.gps.types import KNOT_M_S, FixQuality

#: RMC/VTG mode indicator (NMEA 2.3+) -> fix quality, used until a GGA has been seen
_MODE_QUALITY = {
    "A": FixQuality.GPS,
    "D": FixQuality.DGPS,
    "P": FixQuality.PPS,
    "R": FixQuality.RTK_FIXED,
    "F": FixQuality.RTK_FLOAT,
    "E": FixQuality.ESTIMATED,
    "M": FixQuality.MANUAL,
    "S": FixQuality.SIMULATION,
    "N": FixQuality.INVALID,
}
# a speed from these qualities is a measurement; estimated/manual/simulated ones are not
GOOD_QUALITIES = frozenset(
    {FixQuality.GPS, FixQuality.DGPS, FixQuality.PPS, FixQuality.RTK_FIXED,
     FixQuality.RTK_FLOAT}
)


class Check(enum.IntEnum):
    OK = 0
    MISSING = 1  # no "*hh" at the end (NMEA makes it optional; we require it)
    BAD = 2


def checksum(body: str) -> int:
    """XOR of the characters between '$' and '*'."""
    value = 0
    for ch in body.encode("ascii"):
        value ^= ch
    return value


def verify(line: str) -> Check:
    """Checksum check of a complete sentence ``$...*hh`` (no line terminator)."""
    star = line.rfind("*")
    if star < 0 or len(line) - star != 3:
        return Check.MISSING
    try:
        given = int(line[star + 1 :], 16)
    except ValueError:
        return Check.BAD
    return Check.OK if given == checksum(line[1:star]) else Check.BAD


def with_checksum(body: str) -> str:
    """``$body*hh`` for a sentence body without '$' (used by the simulated twin)."""
    return f"${body}*{checksum(body):02X}"


def sentence_type(line: str) -> str:
    """'RMC' for '$GNRMC,...'; '' for proprietary ($P...) or malformed addresses."""
    comma = line.find(",")
    address = line[1:comma] if comma > 0 else line[1:]
    if len(address) != 5 or address.startswith("P") or not address.isalpha():
        return ""
    return address[2:]


@dataclass(frozen=True, slots=True)
class SpeedFields:
    speed_m_s: float  # NaN if absent
    course_deg: float | None
    utc_tod_s: float | None
    mode_quality: FixQuality | None  # from the status/mode fields, None if not given
    status_ok: bool  # the sentence itself does not say "invalid"


def _tod(t: object) -> float | None:
    if isinstance(t, datetime.time):
        return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond * 1e-6
    return None


def _float(value: object) -> float | None:
    if value is None or value == "":
        return None
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def parse_speed(line: str, kind: str) -> SpeedFields:
    """Speed from an RMC or VTG sentence (checksum already verified).

    VTG: the knots field is used when present (as gpsd does: it has more digits than the
    km/h field on many receivers), else km/h. Raises `pynmea2.ParseError`/`ValueError`
    on malformed fields.
    """
    msg = pynmea2.parse(line, check=False)
    if kind == "RMC":
        knots = _float(getattr(msg, "spd_over_grnd", None))
        speed = knots * KNOT_M_S if knots is not None else math.nan
        mode = getattr(msg, "mode_indicator", None) or None
        quality = _MODE_QUALITY.get(mode) if mode else None
        status_ok = getattr(msg, "status", "") == "A" and quality is not FixQuality.INVALID
        return SpeedFields(speed, _float(getattr(msg, "true_course", None)),
                           _tod(getattr(msg, "timestamp", None)), quality, status_ok)
    knots = _float(getattr(msg, "spd_over_grnd_kts", None))
    kmh = _float(getattr(msg, "spd_over_grnd_kmph", None))
    if knots is not None:
        speed = knots * KNOT_M_S
    elif kmh is not None:
        speed = kmh / 3.6
    else:
        speed = math.nan
    mode = getattr(msg, "faa_mode", None) or None
    quality = _MODE_QUALITY.get(mode) if mode else None
    return SpeedFields(speed, _float(getattr(msg, "true_track", None)), None, quality,
                       quality is not FixQuality.INVALID)


def parse_gga_quality(line: str) -> FixQuality:
    """The fix quality of a GGA sentence (unknown numbers count as INVALID)."""
    msg = pynmea2.parse(line, check=False)
    q = getattr(msg, "gps_qual", None)
    try:
        return FixQuality(int(q)) if q not in (None, "") else FixQuality.INVALID
    except (TypeError, ValueError):
        return FixQuality.INVALID

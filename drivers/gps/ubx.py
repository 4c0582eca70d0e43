"""u-blox UBX frames: framing constants, checksum, and NAV-PVT decoding (via pyubx2)."""

from __future__ import annotations

from dataclasses import dataclass

from pyubx2 import UBXReader

from drivers.gps.types import FixQuality

SYNC = b"\xb5\x62"
NAV_PVT = (0x01, 0x07)
NAV_PVT_LEN = 92
#: the message classes u-blox receivers use; a "sync" followed by another class byte is
#: taken as binary noise at once instead of waiting for a frame of its claimed length
CLASSES = frozenset({0x01, 0x02, 0x04, 0x05, 0x06, 0x09, 0x0A, 0x0B, 0x0D, 0x10, 0x13,
                     0x21, 0x27, 0x28, 0x29})


def ubx_checksum(body: bytes) -> bytes:
    """8-bit Fletcher over class, id, length and payload."""
    a = b = 0
    for byte in body:
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return bytes((a, b))


@dataclass(frozen=True, slots=True)
class PvtFields:
    speed_m_s: float
    speed_acc_m_s: float
    course_deg: float
    fix_quality: FixQuality
    valid: bool
    utc_tod_s: float | None


def fix_quality(fix_type: int, fix_ok: bool, diff: bool, carrier: int) -> FixQuality:
    """NAV-PVT fixType/flags -> the NMEA quality scale (carrSoln 2 fixed, 1 float)."""
    if not fix_ok or fix_type in (0, 5):  # no fix, time only
        return FixQuality.INVALID
    if fix_type == 1:  # dead reckoning only
        return FixQuality.ESTIMATED
    if carrier == 2:
        return FixQuality.RTK_FIXED
    if carrier == 1:
        return FixQuality.RTK_FLOAT
    return FixQuality.DGPS if diff else FixQuality.GPS


def parse_nav_pvt(frame: bytes) -> PvtFields:
    """Decode a complete, checksum-verified NAV-PVT frame (sync to checksum)."""
    msg = UBXReader.parse(frame, validate=0)
    quality = fix_quality(int(msg.fixType), bool(msg.gnssFixOk), bool(msg.diffSoln),
                          int(msg.carrSoln))
    tod: float | None = None
    if msg.validTime:
        tod = msg.hour * 3600.0 + msg.min * 60.0 + msg.second + msg.nano * 1e-9
    # gSpeed is 2D ground speed; a 2D/3D (or GNSS+DR) fix is a measurement
    valid = quality in (FixQuality.GPS, FixQuality.DGPS, FixQuality.RTK_FIXED,
                        FixQuality.RTK_FLOAT) and int(msg.fixType) in (2, 3, 4)
    return PvtFields(
        speed_m_s=msg.gSpeed / 1000.0,
        speed_acc_m_s=msg.sAcc / 1000.0,
        course_deg=float(msg.headMot),
        fix_quality=quality,
        valid=valid,
        utc_tod_s=tod,
    )

"""An incremental GPS byte-stream parser: NMEA 0183 and UBX, mixed, with resync.

Receivers interleave NMEA text with binary protocols (UBX, and on other receivers SiRF or
TSIP, which this parser does not decode). The parser looks for '$' (NMEA) and 0xB5 0x62
(UBX); everything else is counted as garbage and skipped. NMEA lines are bounded
(`max_line_bytes`), must be printable ASCII, and must carry a good checksum; UBX payloads
are bounded (`max_ubx_payload`), must be of a known message class, and are checked with
their Fletcher checksum (a false sync in binary data of another protocol can delay the
parsing of what follows by up to its claimed length, never lose or corrupt it). A sentence or
frame cut by a binary byte or by a new '$' is dropped and counted. Nothing raises.

Readings: one `GpsReading` per RMC, VTG and NAV-PVT message; GGA updates the fix quality
that is stamped on the following speed readings.
"""

from __future__ import annotations

import logging
import math
import re

import pynmea2

from drivers.gps import nmea, ubx
from drivers.gps.types import FixQuality, GpsReading, GpsSource

log = logging.getLogger(__name__)

# '$' followed by printable ASCII except '$' (a second '$' starts the next sentence)
_NMEA_RUN = re.compile(rb"\$[\x20-\x23\x25-\x7e]*")
_KEEP_MAX = 1 << 16  # the buffer never grows beyond this (bounded)

_COUNTER_NAMES = (
    "sentences",  # NMEA sentences with a good checksum
    "bad_checksum",  # NMEA sentences whose checksum did not match
    "no_checksum",  # NMEA sentences without "*hh"
    "broken_lines",  # NMEA lines cut by a binary byte or another '$'
    "too_long",  # NMEA lines longer than max_line_bytes
    "parse_errors",  # good checksum but malformed fields
    "other_sentences",  # good sentences of types rigd does not use (GSV, GSA, ...)
    "ubx_frames",  # UBX frames with a good checksum
    "ubx_bad_checksum",
    "ubx_too_long",
    "ubx_other",  # good UBX frames other than NAV-PVT
    "garbage_bytes",  # bytes outside any sentence or frame (other protocols, noise)
    "readings",
)


class GpsParser:
    """Feed bytes, get `GpsReading`s. One instance per stream; not thread-safe."""

    def __init__(self, max_line_bytes: int = 128, max_ubx_payload: int = 4096) -> None:
        self.max_line_bytes = max_line_bytes
        self.max_ubx_payload = max_ubx_payload
        self._buf = bytearray()
        self._counts = dict.fromkeys(_COUNTER_NAMES, 0)
        self._seq = 0
        self._gga_quality: FixQuality | None = None

    def counters(self) -> dict[str, int]:
        return dict(self._counts)

    def feed(self, data: bytes, t_ns: int) -> list[GpsReading]:
        self._buf += data
        out: list[GpsReading] = []
        buf = self._buf
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b == 0x24:  # '$'
                step = self._nmea_at(buf, i, t_ns, out)
            elif b == 0xB5:
                step = self._ubx_at(buf, i, t_ns, out)
            else:
                if b not in (0x0D, 0x0A):
                    self._counts["garbage_bytes"] += 1
                step = 1
            if step == 0:  # incomplete: wait for more bytes
                break
            i += step
        del buf[:i]
        if len(buf) > _KEEP_MAX:  # cannot happen with sane bounds; keeps memory bounded
            self._counts["garbage_bytes"] += len(buf)
            buf.clear()
        self._counts["readings"] += len(out)
        return out

    # -- NMEA --------------------------------------------------------------------------
    def _nmea_at(self, buf: bytearray, i: int, t_ns: int, out: list[GpsReading]) -> int:
        m = _NMEA_RUN.match(buf, i)
        assert m is not None  # buf[i] is '$'
        end = m.end()
        length = end - i
        if length > self.max_line_bytes:
            self._counts["too_long"] += 1
            return length
        if end == len(buf):
            return 0  # no terminator yet
        if buf[end] not in (0x0D, 0x0A):
            self._counts["broken_lines"] += 1
            return length  # resume at the offending byte (may be '$' or a UBX sync)
        line = buf[i:end].decode("ascii").rstrip()
        self._sentence(line, t_ns, out)
        return length

    def _sentence(self, line: str, t_ns: int, out: list[GpsReading]) -> None:
        check = nmea.verify(line)
        if check is nmea.Check.MISSING:
            self._counts["no_checksum"] += 1
            return
        if check is nmea.Check.BAD:
            self._counts["bad_checksum"] += 1
            return
        self._counts["sentences"] += 1
        seq = self._seq
        self._seq += 1
        kind = nmea.sentence_type(line)
        try:
            if kind in ("RMC", "VTG"):
                out.append(self._speed_reading(line, kind, seq, t_ns))
            elif kind == "GGA":
                self._gga_quality = nmea.parse_gga_quality(line)
            else:
                self._counts["other_sentences"] += 1
        except (pynmea2.ParseError, ValueError, TypeError, AttributeError) as err:
            self._counts["parse_errors"] += 1
            log.debug("malformed NMEA sentence %r: %s", line, err)

    def _speed_reading(self, line: str, kind: str, seq: int, t_ns: int) -> GpsReading:
        f = nmea.parse_speed(line, kind)
        if not f.status_ok:
            quality = FixQuality.INVALID
        elif self._gga_quality is not None:
            quality = self._gga_quality
        else:
            quality = f.mode_quality if f.mode_quality is not None else FixQuality.GPS
        valid = (
            f.status_ok and quality in nmea.GOOD_QUALITIES and math.isfinite(f.speed_m_s)
            and f.speed_m_s >= 0.0
        )
        source = GpsSource.NMEA_RMC if kind == "RMC" else GpsSource.NMEA_VTG
        return GpsReading(t_ns=t_ns, speed_m_s=f.speed_m_s, fix_quality=quality, valid=valid,
                          source=source, seq=seq, utc_tod_s=f.utc_tod_s,
                          course_deg=f.course_deg)

    # -- UBX ---------------------------------------------------------------------------
    def _ubx_at(self, buf: bytearray, i: int, t_ns: int, out: list[GpsReading]) -> int:
        n = len(buf)
        if n - i < 2:
            return 0
        if buf[i + 1] != 0x62:
            self._counts["garbage_bytes"] += 1
            return 1
        if n - i < 3:
            return 0
        if buf[i + 2] not in ubx.CLASSES:
            self._counts["garbage_bytes"] += 1
            return 1
        if n - i < 6:
            return 0
        length = buf[i + 4] | (buf[i + 5] << 8)
        if length > self.max_ubx_payload:
            self._counts["ubx_too_long"] += 1
            self._counts["garbage_bytes"] += 1
            return 1  # a false sync: rescan from the next byte
        total = 8 + length
        if n - i < total:
            return 0
        frame = bytes(buf[i : i + total])
        if ubx.ubx_checksum(frame[2:-2]) != frame[-2:]:
            self._counts["ubx_bad_checksum"] += 1
            self._counts["garbage_bytes"] += 1
            return 1  # maybe a false sync inside other data: rescan
        self._counts["ubx_frames"] += 1
        seq = self._seq
        self._seq += 1
        if (frame[2], frame[3]) == ubx.NAV_PVT and length == ubx.NAV_PVT_LEN:
            try:
                f = ubx.parse_nav_pvt(frame)
            except Exception as err:  # pyubx2 raises several types on odd content
                self._counts["parse_errors"] += 1
                log.debug("undecodable NAV-PVT: %s", err)
                return total
            out.append(GpsReading(t_ns=t_ns, speed_m_s=f.speed_m_s, fix_quality=f.fix_quality,
                                  valid=f.valid, source=GpsSource.UBX_NAV_PVT, seq=seq,
                                  utc_tod_s=f.utc_tod_s, course_deg=f.course_deg,
                                  speed_acc_m_s=f.speed_acc_m_s))
        else:
            self._counts["ubx_other"] += 1
        return total

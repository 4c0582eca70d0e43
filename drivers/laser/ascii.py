"""The ASCII line format of the road laser (rigd's own simple convention).

One reading per line, terminated by CR, LF or CR LF; values in metres:

    D 0.3125      a distance (the "D " tag is optional: a bare "0.3125" is accepted)
    E 3           the sensor reports an error (code optional): an invalid reading

Lines are bounded (`max_line_bytes`); unparseable, non-ASCII, non-finite or negative
values are counted and skipped. Nothing raises.
"""

from __future__ import annotations

import math

from drivers.laser.types import LaserReading

_TERMINATORS = (0x0D, 0x0A)


class LaserAsciiParser:
    def __init__(self, max_line_bytes: int = 32) -> None:
        self.max_line_bytes = max_line_bytes
        self._line = bytearray()
        self._overflow = False
        self._counts = {"readings": 0, "errors_reported": 0, "bad_lines": 0, "too_long": 0}

    def counters(self) -> dict[str, int]:
        return dict(self._counts)

    def feed(self, data: bytes, t_ns: int) -> list[LaserReading]:
        out: list[LaserReading] = []
        for b in data:
            if b in _TERMINATORS:
                if self._overflow:
                    self._overflow = False
                elif self._line:
                    reading = self._parse(bytes(self._line), t_ns)
                    if reading is not None:
                        out.append(reading)
                self._line.clear()
            elif not self._overflow:
                if len(self._line) >= self.max_line_bytes:
                    self._counts["too_long"] += 1
                    self._overflow = True  # skip to the next terminator
                    self._line.clear()
                else:
                    self._line.append(b)
        self._counts["readings"] += len(out)
        return out

    def _parse(self, line: bytes, t_ns: int) -> LaserReading | None:
        try:
            text = line.decode("ascii").strip()
        except UnicodeDecodeError:
            self._counts["bad_lines"] += 1
            return None
        if not text.isprintable() or not text:
            self._counts["bad_lines"] += 1
            return None
        if text[0] == "E" and (len(text) == 1 or text[1] == " "):
            self._counts["errors_reported"] += 1
            return LaserReading(t_ns, math.nan, False)
        if text[0] == "D":
            text = text[1:].lstrip()
        try:
            value = float(text)
        except ValueError:
            self._counts["bad_lines"] += 1
            return None
        if not math.isfinite(value) or value < 0.0:
            self._counts["bad_lines"] += 1
            return None
        return LaserReading(t_ns, value, True)


def format_ascii(distance_m: float | None, tagged: bool = True) -> bytes:
    """One line of the format (None: an error line), as the simulated twin sends it."""
    if distance_m is None:
        return b"E 1\r\n"
    return (f"D {distance_m:.6f}" if tagged else f"{distance_m:.6f}").encode() + b"\r\n"

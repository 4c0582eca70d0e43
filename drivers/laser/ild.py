"""Micro-Epsilon optoNCDT ILD1320/ILD1420-style binary output on RS422.

Each value is 18 bits in 3 bytes, low part first; the top two bits of each byte mark its
place, which is how the frame start is found in a stream:

    L-byte 00 D5..D0,   M-byte 01 D11..D6,   H-byte 10 D17..D12

A byte with marker 11, or a byte out of that order, is garbage: counted, and the parser
resynchronises on the next 00-marked byte. (Random garbage can, rarely, form a valid
triple; that is inherent in the format.)

Distance (the ILD1420 manual's formula for 16-bit distance values, without mastering):

    d [mm] = (x * 102 / 65520 - 1) * MR [mm] / 100        for x in 0..65520

which spans -1 % .. +101 % of the measuring range MR (x = 643 is the start of the
range, 64877 its end). Values above 65520 are the sensor's error codes (no target,
too close/far, ...) and give an invalid reading. The reported distance is from the
sensor's reference: distance_m = start_of_range_m + d / 1000.
"""

from __future__ import annotations

import math

from drivers.laser.types import LaserReading

X_MAX_VALID = 65520  # largest value that is a distance; above: error codes
ERROR_NO_TARGET = 262075  # an example error value (the 18-bit range's reserved top)


def value_to_distance_m(x: int, measuring_range_m: float, start_of_range_m: float) -> float:
    d_mm = (x * 102.0 / 65520.0 - 1.0) * (measuring_range_m * 1000.0) / 100.0
    return start_of_range_m + d_mm / 1000.0


def distance_to_value(distance_m: float, measuring_range_m: float,
                      start_of_range_m: float) -> int:
    """The digital value nearest to `distance_m` (inverse of `value_to_distance_m`)."""
    d_mm = (distance_m - start_of_range_m) * 1000.0
    x = round((d_mm * 100.0 / (measuring_range_m * 1000.0) + 1.0) * 65520.0 / 102.0)
    return max(0, min(x, X_MAX_VALID))


def encode_value(x: int) -> bytes:
    """The 3-byte frame of an 18-bit value."""
    if not 0 <= x < 1 << 18:
        raise ValueError(f"ILD values are 18 bit, got {x}")
    return bytes((x & 0x3F, 0x40 | ((x >> 6) & 0x3F), 0x80 | ((x >> 12) & 0x3F)))


class IldParser:
    """Feed bytes, get `LaserReading`s. Parameters are the sensor's: MR and SMR in m."""

    def __init__(self, measuring_range_m: float, start_of_range_m: float) -> None:
        if not measuring_range_m > 0.0:
            raise ValueError("measuring_range_m must be positive")
        self.measuring_range_m = measuring_range_m
        self.start_of_range_m = start_of_range_m
        self._part: list[int] = []
        self._counts = {"readings": 0, "errors_reported": 0, "garbage_bytes": 0}

    def counters(self) -> dict[str, int]:
        return dict(self._counts)

    def feed(self, data: bytes, t_ns: int) -> list[LaserReading]:
        out: list[LaserReading] = []
        part = self._part
        for b in data:
            marker = b >> 6
            if marker == len(part):  # 0, 1, 2 in order
                part.append(b & 0x3F)
                if len(part) == 3:
                    out.append(self._reading(part[0] | part[1] << 6 | part[2] << 12, t_ns))
                    part.clear()
            else:
                self._counts["garbage_bytes"] += len(part)  # the unfinished frame
                part.clear()
                if marker == 0:
                    part.append(b & 0x3F)  # a new frame starts here
                else:
                    self._counts["garbage_bytes"] += 1
        self._counts["readings"] += len(out)
        return out

    def _reading(self, x: int, t_ns: int) -> LaserReading:
        if x > X_MAX_VALID:
            self._counts["errors_reported"] += 1
            return LaserReading(t_ns, math.nan, False)
        return LaserReading(
            t_ns, value_to_distance_m(x, self.measuring_range_m, self.start_of_range_m), True
        )

"""Laser distance readings, the same type from every source (ASCII, ILD binary, CAN)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class LaserReading:
    """Distance from the laser's reference to the road, in m.

    `t_ns` is the host monotonic receive time. `valid` False: the sensor reported an
    error (no target, out of range); `distance_m` is then NaN.
    """

    t_ns: int
    distance_m: float
    valid: bool

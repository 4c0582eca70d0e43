"""Simulated road laser: ASCII lines or ILD 3-byte binary from the wheel-centre height."""

from __future__ import annotations

import random
from collections.abc import Callable

from drivers.laser.ascii import format_ascii
from drivers.laser.ild import ERROR_NO_TARGET, distance_to_value, encode_value
from drivers.sim_sensors.truth import TruthFn


class SimLaser:
    """`emit(t_s)` -> the bytes of one measurement.

    The mount's height relative to the wheel centre is given so that
    R_e = distance + mount_offset_m (the convention of rigd.reference): the laser reports
    distance = wheel-centre height - mount_offset_m. For "ild" the distance must lie in
    the sensor's range (SMR .. SMR + MR), else the sensor's error value is sent.
    `garbage_every`: every n-th measurement is preceded by junk bytes (ASCII: one bad
    line; ILD: bytes with the 11 marker and a cut frame), counted in `garbage_injected`.
    """

    def __init__(self, truth_at: TruthFn, write: Callable[[bytes], object], *,
                 protocol: str = "ascii", rate_hz: float = 100.0, mount_offset_m: float = 0.0,
                 measuring_range_m: float = 0.5, start_of_range_m: float = 0.1,
                 noise_m: float = 0.0, garbage_every: int = 0, seed: int = 0) -> None:
        if protocol not in ("ascii", "ild"):
            raise ValueError(f"laser protocol must be 'ascii' or 'ild', got {protocol!r}")
        self.truth_at = truth_at
        self.write = write
        self.protocol = protocol
        self.rate_hz = rate_hz
        self.mount_offset_m = mount_offset_m
        self.measuring_range_m = measuring_range_m
        self.start_of_range_m = start_of_range_m
        self.noise_m = noise_m
        self.garbage_every = garbage_every
        self._rng = random.Random(seed)
        self._n = 0
        self.garbage_injected = 0
        self.garbage_bytes = 0

    def distance_at(self, t_s: float) -> float:
        d = self.truth_at(t_s).wheel_centre_height_m - self.mount_offset_m
        if self.noise_m > 0.0:
            d += self._rng.gauss(0.0, self.noise_m)
        return d

    def emit(self, t_s: float) -> bytes:
        d = self.distance_at(t_s)
        if self.protocol == "ascii":
            data = format_ascii(d if d >= 0.0 else None)
        else:
            lo, hi = self.start_of_range_m, self.start_of_range_m + self.measuring_range_m
            x = (distance_to_value(d, self.measuring_range_m, self.start_of_range_m)
                 if lo <= d <= hi else ERROR_NO_TARGET)
            data = encode_value(x)
        self._n += 1
        if self.garbage_every and self._n % self.garbage_every == 0:
            junk = b"\xfe\x00\x07?\r\n" if self.protocol == "ascii" else (
                b"\xff\xd3" + encode_value(1234)[:2]
            )
            self.garbage_injected += 1
            self.garbage_bytes += len(junk)
            data = junk + data
        self.write(data)
        return data

"""Simulated GPS receiver: NMEA (RMC, VTG, GGA) or UBX NAV-PVT bytes from the truth."""

from __future__ import annotations

import random
from collections.abc import Callable

from pyubx2 import UBXMessage

from drivers.gps.nmea import with_checksum
from drivers.gps.types import KNOT_M_S
from drivers.sim_sensors.truth import TruthFn

_LAT = "3354.9120,S"  # somewhere flat; the position is not what rigd uses
_LON = "01851.8120,E"


def _tod_fields(t_s: float) -> tuple[str, int, int, float]:
    tod = t_s % 86400.0
    hh = int(tod // 3600)
    mm = int(tod % 3600 // 60)
    ss = tod - hh * 3600 - mm * 60
    return f"{hh:02d}{mm:02d}{ss:05.2f}", hh, mm, ss


class SimGps:
    """`emit(t_s)` -> the bytes the receiver sends for the epoch at `t_s`.

    protocol "nmea": RMC + VTG + GGA (RTK fixed), speed with 4 decimals in knots;
    "ubx": one NAV-PVT (gSpeed in mm/s). `noise_m_s`: Gaussian speed noise.
    `garbage_every`: every n-th epoch also carries a corrupted sentence/frame and some
    binary noise (counted in `garbage_injected`, sentences+frames only).
    """

    def __init__(self, truth_at: TruthFn, write: Callable[[bytes], object], *,
                 protocol: str = "nmea", rate_hz: float = 10.0, noise_m_s: float = 0.0,
                 garbage_every: int = 0, seed: int = 0) -> None:
        if protocol not in ("nmea", "ubx"):
            raise ValueError(f"GPS protocol must be 'nmea' or 'ubx', got {protocol!r}")
        self.truth_at = truth_at
        self.write = write
        self.protocol = protocol
        self.rate_hz = rate_hz
        self.noise_m_s = noise_m_s
        self.garbage_every = garbage_every
        self._rng = random.Random(seed)
        self._epoch = 0
        self.garbage_injected = 0

    def speed_at(self, t_s: float) -> float:
        v = self.truth_at(t_s).vehicle_speed_m_s
        if self.noise_m_s > 0.0:
            v += self._rng.gauss(0.0, self.noise_m_s)
        return max(v, 0.0)

    def emit(self, t_s: float) -> bytes:
        speed = self.speed_at(t_s)
        data = self._nmea(t_s, speed) if self.protocol == "nmea" else self._ubx(t_s, speed)
        self._epoch += 1
        if self.garbage_every and self._epoch % self.garbage_every == 0:
            data = self._garbage() + data
        self.write(data)
        return data

    def _nmea(self, t_s: float, speed: float) -> bytes:
        hhmmss, *_ = _tod_fields(t_s)
        knots = speed / KNOT_M_S
        lines = [
            with_checksum(f"GNRMC,{hhmmss},A,{_LAT},{_LON},{knots:.4f},90.0,141226,,,R"),
            with_checksum(f"GNVTG,90.0,T,,M,{knots:.4f},N,{speed * 3.6:.4f},K,R"),
            with_checksum(f"GNGGA,{hhmmss},{_LAT},{_LON},4,14,0.6,12.0,M,30.0,M,1.0,0000"),
        ]
        return "".join(line + "\r\n" for line in lines).encode()

    def _ubx(self, t_s: float, speed: float) -> bytes:
        _, hh, mm, ss = _tod_fields(t_s)
        msg = UBXMessage(
            "NAV", "NAV-PVT", 0, iTOW=round(t_s * 1000) % 604_800_000, year=2026, month=12,
            day=14, hour=hh, min=mm, second=int(ss), nano=round((ss - int(ss)) * 1e9),
            validDate=1, validTime=1, fixType=3, gnssFixOk=1, diffSoln=1, carrSoln=2,
            numSV=14, gSpeed=round(speed * 1000), sAcc=20, headMot=90.0,
        )
        return bytes(msg.serialize())

    def _garbage(self) -> bytes:
        self.garbage_injected += 1
        noise = bytes(self._rng.randrange(0x80, 0xB5) for _ in range(5))
        if self.protocol == "nmea":
            bad = with_checksum("GNRMC,000000.00,A,,,,,99.0,,,,,A")
            bad = bad[:-2] + f"{(int(bad[-2:], 16) ^ 0x5A):02X}"  # wrong checksum
            return noise + bad.encode() + b"\r\n"
        frame = bytearray(self._ubx(0.0, 99.0))
        frame[-1] ^= 0xFF  # wrong checksum
        return noise + bytes(frame)


def expected_speed_resolution_m_s(protocol: str) -> float:
    """Half the quantisation step of the twin's speed output."""
    return 0.5e-4 * KNOT_M_S if protocol == "nmea" else 0.5e-3


__all__ = ["SimGps", "expected_speed_resolution_m_s"]

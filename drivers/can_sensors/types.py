"""Wheel force transducer readings (the GPS and laser types live with their drivers)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class WftReading:
    """One WFT sample: forces in N, moments in N·m, wheel frame.

    `wheel_angle_rad` is continuous: revolutions * 2 pi + angle in the revolution (it
    jumps only when the transducer's int16 revolution counter wraps, so differentiate it
    modulo 2 pi). `t_ns` is the host monotonic time the sample's last frame arrived;
    `seq` the transducer's 8-bit sample counter; `device_time_us` its 16-bit microsecond
    sample clock (wraps at 65536; None if the source has none).
    """

    t_ns: int
    fx_n: float
    fy_n: float
    fz_n: float
    mx_nm: float
    my_nm: float
    mz_nm: float
    wheel_angle_rad: float
    seq: int = 0
    device_time_us: int | None = None

"""The traditional slip ratio (the paper's eq. 1-2) from the reference sensors.

    s = (omega * R_e - V) / V        SAE/ISO sign, as in docs RIG.md (braking negative)

- omega: wheel angular velocity from the WFT wheel angle. Consecutive angles are
  differenced modulo 2 pi into (-pi, pi] (so the 0/2 pi wrap of a within-revolution angle
  and the jump of a wrapped revolution counter both vanish; this needs |omega| * dt < pi,
  i.e. up to 314 rad/s at 100 Hz WFT rate) and divided by the true time between the
  readings: the transducer's own sample clock (`WftReading.device_time_us`, 16-bit
  microseconds) when it has one and the readings are less than 60 ms apart by the host
  clock (inside the counter's 65 ms wrap), else the host receive times, whose jitter
  would otherwise show up as omega noise. The raw derivative is smoothed by a causal
  first-order low-pass with cutoff
  `omega_cutoff_hz` (time constant tau = 1 / (2 pi f_c), its coefficient adapted to each
  reading's dt). Its delay for signals well below the cutoff is tau: 32 ms at 5 Hz. A gap
  in WFT readings longer than `max_wft_gap_s` restarts the derivative and the filter.
- R_e: the rolling radius is the wheel-centre height over the road. The laser measures
  from its mount to the road; the mount sits at a known height relative to the wheel
  centre, so R_e = distance + `laser_offset_m` (negative if the mount is above the centre).
- V: vehicle speed, the latest valid GPS reading. GPS speed lags (the paper notes up to
  150 ms); this is not compensated.

A sample is invalid when an input is missing, invalid or older than its age limit at the
evaluation time, when omega has not settled after a (re)start, or when V is below
`min_speed_m_s` (eq. 1 divides by V).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from drivers.can_sensors.types import WftReading
from drivers.gps.types import GpsReading
from drivers.laser.types import LaserReading

TWO_PI = 2.0 * math.pi
_DEVICE_CLOCK_SPAN_S = 0.060  # the WFT's 16-bit us clock wraps after 65.5 ms


class ReferenceReason(enum.IntEnum):
    OK = 0
    NO_WFT = 1
    WFT_STALE = 2
    OMEGA_SETTLING = 3  # too few WFT readings since the (re)start of the derivative
    NO_LASER = 4
    LASER_STALE = 5
    LASER_INVALID = 6
    NO_GPS = 7
    GPS_STALE = 8
    GPS_INVALID = 9
    LOW_SPEED = 10
    IMPLAUSIBLE = 11  # |slip| beyond `max_abs_slip`: inputs that do not fit together


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    laser_offset_m: float = 0.0  # R_e = laser distance + this
    omega_cutoff_hz: float = 5.0
    angle_sign: float = 1.0  # -1 if the WFT angle decreases when the wheel rolls forward
    wft_max_age_s: float = 0.1
    laser_max_age_s: float = 0.2
    gps_max_age_s: float = 0.5  # GPS arrives at 10-20 Hz
    max_wft_gap_s: float = 0.1
    settle_samples: int = 3  # derivative samples before omega is trusted
    min_speed_m_s: float = 0.5
    # Plausibility: a reading beyond these is a sensor's or a line's fault (a laser
    # reading 1e9 m, a GPS 5e7 m/s with a good checksum), never a valid reference.
    max_speed_m_s: float = 100.0  # GPS speeds above: GPS_INVALID
    max_rolling_radius_m: float = 2.0  # R_e (laser + offset) above: LASER_INVALID
    max_abs_slip: float = 2.0  # above: IMPLAUSIBLE (a locked wheel is -1, backwards -1.1)

    def __post_init__(self) -> None:
        if not self.omega_cutoff_hz > 0.0:
            raise ValueError("omega_cutoff_hz must be positive")
        for name in ("max_speed_m_s", "max_rolling_radius_m", "max_abs_slip"):
            if not getattr(self, name) > 0.0:  # (NaN too)
                raise ValueError(f"{name} must be positive")
        if self.angle_sign not in (1.0, -1.0):
            raise ValueError("angle_sign must be 1 or -1")

    @property
    def omega_delay_s(self) -> float:
        """Delay of the omega low-pass for slow signals (its time constant)."""
        return 1.0 / (TWO_PI * self.omega_cutoff_hz)


@dataclass(frozen=True, slots=True)
class ReferenceSample:
    t_ns: int  # evaluation time (host monotonic)
    slip: float  # NaN when not valid
    omega_rad_s: float  # NaN before the first derivative
    r_e_m: float  # NaN without a laser distance
    speed_m_s: float  # NaN without a GPS speed
    valid: bool
    reason: ReferenceReason = ReferenceReason.OK


def wrap_pi(angle_rad: float) -> float:
    """`angle_rad` mapped into (-pi, pi]."""
    out = math.remainder(angle_rad, TWO_PI)
    return math.pi if out == -math.pi else out


class ReferenceSlip:
    """Feed WFT, laser and GPS readings in arrival order; `sample(t_ns)` gives eq. 1.

    Not thread-safe: feed and sample from one thread (the daemon's reference stage).
    """

    def __init__(self, config: ReferenceConfig | None = None) -> None:
        self.config = config or ReferenceConfig()
        self._tau_s = self.config.omega_delay_s
        self._angle_rad: float | None = None
        self._angle_t_ns = 0
        self._angle_dev_us: int | None = None
        self._omega: float = math.nan
        self._omega_n = 0
        self._wft_t_ns: int | None = None
        self._laser: LaserReading | None = None
        self._gps: GpsReading | None = None
        self.counts = {"wft": 0, "laser": 0, "gps": 0, "out_of_order": 0, "restarts": 0}

    # -- inputs ------------------------------------------------------------------------
    def add(self, reading: WftReading | LaserReading | GpsReading) -> None:
        if isinstance(reading, WftReading):
            self.add_wft(reading)
        elif isinstance(reading, LaserReading):
            self.add_laser(reading)
        else:
            self.add_gps(reading)

    def add_wft(self, r: WftReading) -> None:
        self.counts["wft"] += 1
        angle = self.config.angle_sign * r.wheel_angle_rad
        if not math.isfinite(angle):
            return
        if self._angle_rad is None:
            self._restart(angle, r.t_ns, r.device_time_us)
            return
        host_dt_s = (r.t_ns - self._angle_t_ns) * 1e-9
        if host_dt_s > self.config.max_wft_gap_s:
            self.counts["restarts"] += 1
            self._restart(angle, r.t_ns, r.device_time_us)
            return
        if (r.device_time_us is not None and self._angle_dev_us is not None
                and host_dt_s < _DEVICE_CLOCK_SPAN_S):
            dt_s = ((r.device_time_us - self._angle_dev_us) % 65536) * 1e-6
        else:
            dt_s = host_dt_s
        if dt_s <= 0.0:
            self.counts["out_of_order"] += 1
            return
        raw = wrap_pi(angle - self._angle_rad) / dt_s
        if self._omega_n == 0:
            self._omega = raw  # start from the first derivative, not from zero
        else:
            alpha = 1.0 - math.exp(-dt_s / self._tau_s)
            self._omega += alpha * (raw - self._omega)
        self._omega_n += 1
        self._angle_rad = angle
        self._angle_t_ns = r.t_ns
        self._angle_dev_us = r.device_time_us
        self._wft_t_ns = r.t_ns

    def _restart(self, angle: float, t_ns: int, dev_us: int | None) -> None:
        self._angle_rad = angle
        self._angle_t_ns = t_ns
        self._angle_dev_us = dev_us
        self._wft_t_ns = t_ns
        self._omega = math.nan
        self._omega_n = 0

    def add_laser(self, r: LaserReading) -> None:
        self.counts["laser"] += 1
        self._laser = r

    def add_gps(self, r: GpsReading) -> None:
        self.counts["gps"] += 1
        self._gps = r

    # -- output ------------------------------------------------------------------------
    @property
    def omega_rad_s(self) -> float:
        return self._omega

    def sample(self, t_ns: int) -> ReferenceSample:
        """Eq. 1 from the latest inputs, judged for staleness at `t_ns`."""
        c = self.config
        laser, gps = self._laser, self._gps
        omega = self._omega
        r_e = laser.distance_m + c.laser_offset_m if laser is not None and laser.valid else (
            math.nan
        )
        speed = gps.speed_m_s if gps is not None and gps.valid else math.nan
        reason = self._reason(t_ns, laser, gps)
        if reason is not ReferenceReason.OK:
            return ReferenceSample(t_ns, math.nan, omega, r_e, speed, False, reason)
        slip = (omega * r_e - speed) / speed
        if not math.isfinite(slip):
            return ReferenceSample(t_ns, math.nan, omega, r_e, speed, False,
                                   ReferenceReason.LOW_SPEED)
        if abs(slip) > c.max_abs_slip:
            return ReferenceSample(t_ns, math.nan, omega, r_e, speed, False,
                                   ReferenceReason.IMPLAUSIBLE)
        return ReferenceSample(t_ns, slip, omega, r_e, speed, True, ReferenceReason.OK)

    def _reason(self, t_ns: int, laser: LaserReading | None,
                gps: GpsReading | None) -> ReferenceReason:
        c = self.config

        def stale(t: int, max_age_s: float) -> bool:
            return (t_ns - t) * 1e-9 > max_age_s

        if self._wft_t_ns is None:
            return ReferenceReason.NO_WFT
        if stale(self._wft_t_ns, c.wft_max_age_s):
            return ReferenceReason.WFT_STALE
        if self._omega_n < c.settle_samples or not math.isfinite(self._omega):
            return ReferenceReason.OMEGA_SETTLING
        if laser is None:
            return ReferenceReason.NO_LASER
        if stale(laser.t_ns, c.laser_max_age_s):
            return ReferenceReason.LASER_STALE
        if not laser.valid or not math.isfinite(laser.distance_m) or not (
            0.0 < laser.distance_m + c.laser_offset_m <= c.max_rolling_radius_m
        ):
            return ReferenceReason.LASER_INVALID
        if gps is None:
            return ReferenceReason.NO_GPS
        if stale(gps.t_ns, c.gps_max_age_s):
            return ReferenceReason.GPS_STALE
        if not gps.valid or not math.isfinite(gps.speed_m_s) or gps.speed_m_s > c.max_speed_m_s:
            return ReferenceReason.GPS_INVALID
        if gps.speed_m_s < c.min_speed_m_s:
            return ReferenceReason.LOW_SPEED
        return ReferenceReason.OK

"""Speed, slip and bounce profiles -> the wheel's state at any time.

The wheel centre moves forward at the vehicle speed V(t); the tyre's loaded radius
R_e(t) = h(t) (wheel-centre height above the road) drifts with load transfer and
bounces. With the SAE slip ratio ``s = (V_x - V) / V`` and tread speed ``V_x = omega R_e``
(RIG.md), ``omega(t) = V(t) (1 + s(t)) / R_e(t)``. The wheel angle theta and the road
distance are integrals, computed once on a fine grid (trapezoid) and interpolated;
past the end of the profiles the last speed and slip are held (bounce continues), so a
live camera can run forever without a jump.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

#: integration step of theta and road distance; 0.1 ms keeps the trapezoid error far
#: below a micro-radian for the bounce frequencies used
_DT_GRID_S = 1e-4


@dataclass(frozen=True, slots=True)
class Profile:
    """Piecewise-linear keyframes ``(t_s, value)`` plus an optional sine.

    Before the first keyframe the first value holds, after the last the last value.
    """

    keyframes: tuple[tuple[float, float], ...]
    sine_amplitude: float = 0.0
    sine_freq_hz: float = 0.0
    sine_phase_rad: float = 0.0

    def __call__(self, t_s: F64 | float) -> F64:
        t = np.asarray(t_s, dtype=np.float64)
        ts = np.array([k[0] for k in self.keyframes])
        vs = np.array([k[1] for k in self.keyframes])
        out: F64 = np.interp(t, ts, vs)
        if self.sine_amplitude:
            out = out + self.sine_amplitude * np.sin(
                2.0 * math.pi * self.sine_freq_hz * t + self.sine_phase_rad
            )
        return out

    def at(self, t_s: float) -> float:
        """`self(t_s)` for one time, in plain floats (~20x cheaper than numpy on a 0-d
        array; the sensor twins ask 100 times a second). The interpolation is np.interp's
        (the same expression); the sine math.sin's, within an ulp of numpy's."""
        t = float(t_s)
        keys = self.keyframes
        # np.interp's cases in its order: one keyframe, outside, the last, on a keyframe
        # (the last of equal times), between
        if len(keys) == 1:
            out = float(keys[0][1])
        elif t != t:
            out = t
        elif t < keys[0][0]:
            out = float(keys[0][1])
        elif t > keys[-1][0]:
            out = float(keys[-1][1])
        else:
            j = bisect.bisect_right(keys, t, key=lambda k: k[0]) - 1
            if j == len(keys) - 1 or keys[j][0] == t:
                out = float(keys[j][1])
            else:
                (x0, y0), (x1, y1) = keys[j], keys[j + 1]
                out = float((y1 - y0) / (x1 - x0) * (t - x0) + y0)
        if self.sine_amplitude:
            out = out + self.sine_amplitude * math.sin(
                2.0 * math.pi * self.sine_freq_hz * t + self.sine_phase_rad)
        return out

    @staticmethod
    def constant(value: float) -> Profile:
        return Profile(((0.0, value),))


@dataclass(frozen=True, slots=True)
class Bounce:
    """One sinusoidal component of the wheel-centre height (rig bounce)."""

    amplitude_m: float
    freq_hz: float
    phase_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class TyreForces:
    """A Magic-Formula-like longitudinal force model, Fx = Fz D sin(C atan(B s - E(B s -
    atan(B s)))); braking (s < 0) gives Fx < 0. Fz follows the radius: stiffer load, lower
    wheel centre."""

    fz_nominal_n: float = 4000.0
    vertical_stiffness_n_m: float = 200_000.0
    b: float = 10.0
    c: float = 1.65
    d: float = 0.95
    e: float = 0.97


@dataclass(frozen=True, slots=True)
class KinematicsConfig:
    speed_m_s: Profile
    slip: Profile
    height_nominal_m: float = 0.300  # wheel-centre height at nominal load (loaded radius)
    # slow height change (load transfer), metres
    drift: Profile = field(default_factory=lambda: Profile.constant(0.0))
    bounce: tuple[Bounce, ...] = ()
    forces: TyreForces = TyreForces()


@dataclass(frozen=True, slots=True)
class WheelState:
    t_s: float
    speed_m_s: float  # vehicle speed V (road speed relative to the hub)
    slip: float
    height_m: float  # wheel-centre height = loaded / effective rolling radius R_e
    height_rate_m_s: float
    omega_rad_s: float  # positive: rolling forwards
    theta_rad: float  # integral of omega since t = 0
    road_distance_m: float  # integral of V since t = 0
    tread_speed_m_s: float  # omega * R_e
    fz_n: float
    fx_n: float


class Kinematics:
    """The wheel's state at any time, from a `KinematicsConfig` over `duration_s`."""

    def __init__(self, config: KinematicsConfig, duration_s: float) -> None:
        self.config = config
        self.duration_s = float(duration_s)
        n = max(2, math.ceil(self.duration_s / _DT_GRID_S) + 2)
        self._t: F64 = np.arange(n, dtype=np.float64) * _DT_GRID_S
        omega = self.omega_rad_s(self._t)
        speed = config.speed_m_s(self._t)
        self._theta = _cumtrapz(omega, _DT_GRID_S)
        self._dist = _cumtrapz(speed, _DT_GRID_S)
        self._t_end = float(self._t[-1])
        self._anchors: dict[int, tuple[float, float]] = {}  # see _integral

    # -- instantaneous quantities (vectorised) -----------------------------------------
    def height_m(self, t_s: F64 | float) -> F64:
        c = self.config
        t = np.asarray(t_s, dtype=np.float64)
        h: F64 = c.height_nominal_m + c.drift(np.minimum(t, self.duration_s))
        for b in c.bounce:
            h = h + b.amplitude_m * np.sin(2.0 * math.pi * b.freq_hz * t + b.phase_rad)
        return h

    def height_rate_m_s(self, t_s: F64 | float) -> F64:
        dt = 1e-5
        t = np.asarray(t_s, dtype=np.float64)
        rate: F64 = (self.height_m(t + dt) - self.height_m(t - dt)) / (2.0 * dt)
        return rate

    def _held(self, t: F64) -> F64:
        """Speed and slip hold their final value past the end of the profiles."""
        out: F64 = np.minimum(t, self.duration_s)
        return out

    def speed_m_s(self, t_s: F64 | float) -> F64:
        return self.config.speed_m_s(self._held(np.asarray(t_s, dtype=np.float64)))

    def slip(self, t_s: F64 | float) -> F64:
        return self.config.slip(self._held(np.asarray(t_s, dtype=np.float64)))

    def omega_rad_s(self, t_s: F64 | float) -> F64:
        t = np.asarray(t_s, dtype=np.float64)
        out: F64 = self.speed_m_s(t) * (1.0 + self.slip(t)) / self.height_m(t)
        return out

    # -- integrals ---------------------------------------------------------------------
    def theta_rad(self, t_s: F64 | float) -> F64:
        return self._integral(np.asarray(t_s, dtype=np.float64), self._theta, self.omega_rad_s)

    def road_distance_m(self, t_s: F64 | float) -> F64:
        return self._integral(np.asarray(t_s, dtype=np.float64), self._dist, self.speed_m_s)

    def _integral(self, t: F64, table: F64, rate: object) -> F64:
        inside: F64 = np.interp(t, self._t, table)
        beyond = t > self._t_end
        if np.any(beyond):
            # omega past the grid varies only through the bounce of R_e; integrate that
            # span on a fine grid so theta stays continuous and exact. A live camera asks
            # for ever later times, so integrate on from the last answer (an anchor per
            # table) instead of from the end of the grid: constant cost, no growing table.
            assert callable(rate)
            key = id(table)
            tb = np.atleast_1d(t)[np.atleast_1d(beyond)]
            vals = []
            for tt in tb:
                t0, v0 = self._anchors.get(key, (self._t_end, float(table[-1])))
                if tt < t0:
                    t0, v0 = self._t_end, float(table[-1])
                n = max(2, math.ceil((tt - t0) / _DT_GRID_S) + 1)
                grid = np.linspace(t0, tt, n)
                value = v0 + float(np.trapezoid(rate(grid), grid))
                self._anchors[key] = (float(tt), value)
                vals.append(value)
            out = np.atleast_1d(inside).copy()
            out[np.atleast_1d(beyond)] = vals
            return out.reshape(np.shape(t))
        return inside

    # -- forces ------------------------------------------------------------------------
    def forces_n(self, t_s: F64 | float) -> tuple[F64, F64]:
        f = self.config.forces
        t = np.asarray(t_s, dtype=np.float64)
        dh = self.height_m(t) - self.config.height_nominal_m
        fz: F64 = np.maximum(0.0, f.fz_nominal_n - f.vertical_stiffness_n_m * dh)
        bs = f.b * self.slip(t)
        fx: F64 = fz * f.d * np.sin(f.c * np.arctan(bs - f.e * (bs - np.arctan(bs))))
        return fx, fz

    # -- one instant, in plain floats ----------------------------------------------------
    def _height_at(self, t: float) -> float:
        c = self.config
        h = c.height_nominal_m + c.drift.at(min(t, self.duration_s))
        for b in c.bounce:
            h = h + b.amplitude_m * math.sin(2.0 * math.pi * b.freq_hz * t + b.phase_rad)
        return h

    def state(self, t_s: float) -> WheelState:
        """Everything at one time: the vectorised methods' values, computed in floats
        (0.4 ms of numpy calls on 0-d arrays before; the sensor twins ask at 100 Hz in the
        daemon's process, holding its GIL) but for the integrals, which keep their table."""
        t = float(t_s)
        c = self.config
        held = min(t, self.duration_s)
        speed = c.speed_m_s.at(held)
        slip = c.slip.at(held)
        h = self._height_at(t)
        omega = speed * (1.0 + slip) / h
        dt = 1e-5
        f = c.forces
        fz = max(0.0, f.fz_nominal_n - f.vertical_stiffness_n_m * (h - c.height_nominal_m))
        bs = f.b * slip
        fx = fz * f.d * math.sin(f.c * math.atan(bs - f.e * (bs - math.atan(bs))))
        return WheelState(
            t_s=t,
            speed_m_s=speed,
            slip=slip,
            height_m=h,
            height_rate_m_s=(self._height_at(t + dt) - self._height_at(t - dt)) / (2.0 * dt),
            omega_rad_s=omega,
            theta_rad=float(self.theta_rad(t)),
            road_distance_m=float(self.road_distance_m(t)),
            tread_speed_m_s=omega * h,
            fz_n=fz,
            fx_n=fx,
        )


def _cumtrapz(y: F64, dx: float) -> F64:
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * dx)
    return out

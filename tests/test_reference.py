"""The traditional slip (eq. 1) from synthetic WFT, laser and GPS readings."""

from __future__ import annotations

import math

import pytest

from drivers.can_sensors.types import WftReading
from drivers.gps.types import FixQuality, GpsReading, GpsSource
from drivers.laser.types import LaserReading
from rigd.reference import ReferenceConfig, ReferenceReason, ReferenceSlip, wrap_pi

TWO_PI = 2.0 * math.pi
MS = 1_000_000


def _wft(t_ns: int, angle: float) -> WftReading:
    return WftReading(t_ns, -3000.0, 0.0, 4000.0, 0.0, 0.0, 0.0, angle)


def _gps(t_ns: int, v: float, valid: bool = True) -> GpsReading:
    return GpsReading(t_ns, v, FixQuality.RTK_FIXED, valid, GpsSource.NMEA_RMC, 0)


def _run(omega: float, v: float, distance: float, offset: float, *, wrap: str,
         n: int = 400, dt_ms: int = 5) -> tuple[ReferenceSlip, int]:
    ref = ReferenceSlip(ReferenceConfig(laser_offset_m=offset))
    t = 0
    for k in range(n):
        t = k * dt_ms * MS
        theta = 1.0 + omega * t * 1e-9
        if wrap == "within":  # 0..2 pi, as a within-revolution angle
            angle = theta % TWO_PI
        elif wrap == "counter":  # continuous, but the int16 revolution counter wraps
            revs = (math.floor(theta / TWO_PI) + 32760 + 32768) % 65536 - 32768
            angle = revs * TWO_PI + theta % TWO_PI
        else:
            angle = theta
        ref.add(_wft(t, angle))
        if k % 10 == 0:
            ref.add(LaserReading(t, distance, True))
        if k % 20 == 0:
            ref.add(_gps(t, v))
    return ref, t


@pytest.mark.parametrize("wrap", ["none", "within", "counter"])
@pytest.mark.parametrize(
    ("omega", "expected"),
    [(40.0, 0.0), (32.0, -0.2), (0.0, -1.0), (-2.0, -1.05), (44.0, 0.1)],
)
def test_known_slip(wrap: str, omega: float, expected: float) -> None:
    ref, t = _run(omega, 12.0, 0.25, 0.05, wrap=wrap)
    s = ref.sample(t)
    assert s.valid and s.reason is ReferenceReason.OK
    assert s.r_e_m == pytest.approx(0.30)
    assert s.speed_m_s == 12.0
    assert s.omega_rad_s == pytest.approx(omega, abs=1e-6)
    assert s.slip == pytest.approx(expected, abs=1e-6)


def test_filter_delay_is_tau_on_a_ramp() -> None:
    cfg = ReferenceConfig(laser_offset_m=0.0, omega_cutoff_hz=5.0)
    ref = ReferenceSlip(cfg)
    a = -20.0  # rad/s^2: braking ramp
    w0 = 40.0
    dt = 0.002
    for k in range(1000):  # 2 s
        t_s = k * dt
        ref.add(_wft(round(t_s * 1e9), (w0 * t_s + 0.5 * a * t_s**2) % TWO_PI))
    t_end = 999 * dt
    # a first-order low-pass follows a ramp with a lag equal to its time constant
    # (the two-point derivative adds dt/2)
    expected = w0 + a * (t_end - cfg.omega_delay_s - dt / 2)
    assert ref.omega_rad_s == pytest.approx(expected, abs=0.02)
    assert cfg.omega_delay_s == pytest.approx(0.0318, abs=1e-4)


def test_stale_and_invalid_inputs() -> None:
    ref, t = _run(40.0, 12.0, 0.25, 0.05, wrap="within")
    assert ref.sample(t).valid
    # WFT silent for longer than its age limit
    assert ref.sample(t + 150 * MS).reason is ReferenceReason.WFT_STALE
    assert not ref.sample(t + 150 * MS).valid
    # GPS: the last one came at a multiple of 20 samples; 0.5 s later it is stale
    ref2, t2 = _run(40.0, 12.0, 0.25, 0.05, wrap="within")
    for k in range(1, 120):
        tk = t2 + k * 5 * MS
        ref2.add(_wft(tk, (1.0 + 40.0 * tk * 1e-9) % TWO_PI))
        ref2.add(LaserReading(tk, 0.25, True))
    s = ref2.sample(t2 + 119 * 5 * MS)
    assert s.reason is ReferenceReason.GPS_STALE and not s.valid and math.isnan(s.slip)
    ref2.add(_gps(t2 + 119 * 5 * MS, 12.0, valid=False))
    assert ref2.sample(t2 + 119 * 5 * MS).reason is ReferenceReason.GPS_INVALID
    ref2.add(_gps(t2 + 119 * 5 * MS, 0.3))
    assert ref2.sample(t2 + 119 * 5 * MS).reason is ReferenceReason.LOW_SPEED
    ref2.add(_gps(t2 + 119 * 5 * MS, 12.0))
    assert ref2.sample(t2 + 119 * 5 * MS).valid
    ref2.add(LaserReading(t2 + 119 * 5 * MS, math.nan, False))
    assert ref2.sample(t2 + 119 * 5 * MS).reason is ReferenceReason.LASER_INVALID


def test_missing_inputs_and_settling() -> None:
    ref = ReferenceSlip(ReferenceConfig(laser_offset_m=0.05))
    assert ref.sample(0).reason is ReferenceReason.NO_WFT
    ref.add(_wft(0, 0.0))
    ref.add(_wft(5 * MS, 0.2))
    assert ref.sample(5 * MS).reason is ReferenceReason.OMEGA_SETTLING
    ref.add(_wft(10 * MS, 0.4))
    ref.add(_wft(15 * MS, 0.6))
    assert ref.sample(15 * MS).reason is ReferenceReason.NO_LASER
    ref.add(LaserReading(15 * MS, 0.25, True))
    assert ref.sample(15 * MS).reason is ReferenceReason.NO_GPS
    ref.add(_gps(15 * MS, 12.0))
    s = ref.sample(15 * MS)
    assert s.valid and s.omega_rad_s == pytest.approx(40.0)
    # a gap in WFT readings restarts the derivative: settling again, never a wild value
    ref.add(_wft(400 * MS, 3.0))
    assert ref.sample(400 * MS).reason is ReferenceReason.OMEGA_SETTLING
    assert ref.counts["restarts"] == 1
    ref.add(_wft(400 * MS, 3.1))  # same timestamp: ignored, counted
    assert ref.counts["out_of_order"] == 1


def test_wrap_pi() -> None:
    assert wrap_pi(TWO_PI - 0.1) == pytest.approx(-0.1)
    assert wrap_pi(-TWO_PI + 0.1) == pytest.approx(0.1)
    assert wrap_pi(-math.pi) == math.pi
    assert wrap_pi(65536 * TWO_PI + 0.3) == pytest.approx(0.3, abs=1e-9)


def test_device_clock_beats_receive_jitter() -> None:
    """Receive times jittered by +-2 ms; the WFT's us clock gives the true interval."""
    import random

    rng = random.Random(1)
    ref = ReferenceSlip(ReferenceConfig(laser_offset_m=0.0))
    host_only = ReferenceSlip(ReferenceConfig(laser_offset_m=0.0))
    omega = 30.0
    errs_dev: list[float] = []
    errs_host: list[float] = []
    for k in range(300):
        t_true_s = k * 0.01
        t_host = round((t_true_s + rng.uniform(0.0, 0.004)) * 1e9)
        angle = (omega * t_true_s) % TWO_PI
        dev_us = round(t_true_s * 1e6) % 65536
        ref.add(WftReading(t_host, 0, 0, 0, 0, 0, 0, angle, k % 256, dev_us))
        host_only.add(WftReading(t_host, 0, 0, 0, 0, 0, 0, angle, k % 256, None))
        if k > 50:
            errs_dev.append(abs(ref.omega_rad_s - omega))
            errs_host.append(abs(host_only.omega_rad_s - omega))
    assert max(errs_dev) < 1e-6
    assert max(errs_host) > 0.1  # what the device clock is for


@pytest.mark.parametrize(
    ("omega", "v", "distance", "reason"),
    [(40.0, 12.0, 1e9, ReferenceReason.LASER_INVALID),  # a laser line reading 1e9 m
     (40.0, 5.1e7, 0.25, ReferenceReason.GPS_INVALID),  # RMC at 1e8 knots, good checksum
     (40.0, 1.0, 0.25, ReferenceReason.IMPLAUSIBLE)],  # 12 m/s of tread at 1 m/s: slip 11
    ids=["laser-1e9-m", "gps-5e7-m-s", "slip-11"])
def test_implausible_inputs_never_give_a_valid_reference(omega: float, v: float,
                                                         distance: float,
                                                         reason: ReferenceReason) -> None:
    """Recorded failure: a laser reading 1e9 m and a GPS at 99999999 knots (both well
    formed) gave `slip 255.6, valid True` on the reference topic."""
    ref, t = _run(omega, v, distance, 0.05, wrap="none")
    s = ref.sample(t)
    assert not s.valid and math.isnan(s.slip)
    assert s.reason is reason

"""Kinematics of the simulated wheel: slip, omega, theta, forces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.kinematics import Bounce, Kinematics, KinematicsConfig, Profile
from drivers.sim.scenarios import SCENARIOS, get_scenario


def test_profiles_interpolate_and_hold() -> None:
    p = Profile(((1.0, 0.0), (3.0, -0.3)))
    assert float(p(0.0)) == 0.0
    assert float(p(2.0)) == pytest.approx(-0.15)
    assert float(p(10.0)) == pytest.approx(-0.3)
    s = Profile(((0.0, 0.1),), sine_amplitude=0.05, sine_freq_hz=2.0)
    assert float(s(0.125)) == pytest.approx(0.15)


@pytest.mark.parametrize("name", SCENARIOS)
def test_slip_is_reproduced_by_omega_re_over_v(name: str) -> None:
    cfg = get_scenario(name)
    kin = Kinematics(cfg.kinematics, cfg.duration_s)
    t = np.linspace(0.0, cfg.duration_s, 57)
    for ti in t:
        st = kin.state(float(ti))
        assert st.tread_speed_m_s == pytest.approx(st.omega_rad_s * st.height_m, rel=1e-12)
        slip = (st.tread_speed_m_s - st.speed_m_s) / st.speed_m_s
        assert slip == pytest.approx(float(cfg.kinematics.slip(ti)), abs=1e-12)
        assert st.slip == pytest.approx(slip, abs=1e-12)


def test_lockup_reaches_locked_and_backwards_turning_wheel() -> None:
    cfg = get_scenario("lockup")
    kin = Kinematics(cfg.kinematics, cfg.duration_s)
    locked = kin.state(1.8)
    assert locked.slip == pytest.approx(-1.0)
    assert abs(locked.omega_rad_s) < 1e-12
    back = kin.state(cfg.duration_s)
    assert back.slip == pytest.approx(-1.1)
    assert back.omega_rad_s < 0  # wheel turning backwards
    assert back.fx_n < 0 and locked.fx_n < 0


def test_theta_and_distance_are_integrals() -> None:
    cfg = KinematicsConfig(
        speed_m_s=Profile(((0.0, 3.0), (2.0, 5.0))),
        slip=Profile(((0.0, 0.0), (2.0, -0.4))),
        bounce=(Bounce(0.004, 3.0, 0.5),),
    )
    kin = Kinematics(cfg, 2.0)
    # Distance under a linear speed ramp is known in closed form: 3 t + t^2 / 2.
    for t in (0.5, 1.3, 2.0):
        assert float(kin.road_distance_m(t)) == pytest.approx(3 * t + t * t / 2, abs=1e-9)
    # theta against an independent fine Simpson integration of omega.
    t1, t2 = 0.37, 1.91
    grid = np.linspace(t1, t2, 20001)
    w = kin.omega_rad_s(grid)
    h = grid[1] - grid[0]
    simpson = h / 3 * (w[0] + w[-1] + 4 * w[1:-1:2].sum() + 2 * w[2:-1:2].sum())
    assert float(kin.theta_rad(t2) - kin.theta_rad(t1)) == pytest.approx(simpson, abs=1e-7)
    # Past the end of the profiles theta keeps integrating the held speed and slip.
    t3 = 2.5
    grid = np.linspace(2.0, t3, 5001)
    tail = np.trapezoid(kin.omega_rad_s(grid), grid)
    assert float(kin.theta_rad(t3) - kin.theta_rad(2.0)) == pytest.approx(tail, abs=1e-6)


def test_height_bounce_and_forces() -> None:
    cfg = get_scenario("braking-ramp")
    kin = Kinematics(cfg.kinematics, cfg.duration_s)
    t = np.linspace(0, cfg.duration_s, 4001)
    h = kin.height_m(t)
    # Bounce of a few mm plus the load-transfer drift.
    assert 0.003 < float(h.max() - h.min()) < 0.02
    fx, fz = kin.forces_n(t)
    slip = kin.slip(t)
    assert np.all(fx[slip < -0.01] < 0)  # braking force opposes the motion
    assert np.all(fz > 0)
    # Stiffer load where the wheel centre is lower.
    assert np.corrcoef(h, fz)[0, 1] < -0.99
    drive = get_scenario("slow-drive")
    kd = Kinematics(drive.kinematics, drive.duration_s)
    assert kd.state(1.0).fx_n > 0
    assert math.isclose(kd.state(1.0).slip, 0.1 + 0.1 / 3, rel_tol=1e-9)


@pytest.mark.parametrize("name", SCENARIOS)
def test_one_instants_state_is_the_vectorised_values(name: str) -> None:
    """`state(t)` computes in floats (the twins' 100 Hz path); it gives what the
    vectorised methods give, within rounding, inside the profiles and past their end."""
    cfg = get_scenario(name)
    kin = Kinematics(cfg.kinematics, cfg.duration_s)
    for t in np.linspace(0.0, cfg.duration_s + 3.0, 97):
        st = kin.state(float(t))
        fx, fz = kin.forces_n(t)
        for got, want in ((st.speed_m_s, kin.speed_m_s(t)), (st.slip, kin.slip(t)),
                          (st.height_m, kin.height_m(t)), (st.omega_rad_s, kin.omega_rad_s(t)),
                          (st.fx_n, fx), (st.fz_n, fz)):
            assert got == pytest.approx(float(want), rel=1e-12, abs=1e-12)
        assert st.height_rate_m_s == pytest.approx(float(kin.height_rate_m_s(t)), abs=1e-9)


def test_a_profile_at_one_instant_is_np_interp() -> None:
    """`Profile.at` (floats) against `Profile.__call__` (np.interp) where they could part:
    one keyframe, equal keyframe times, on and between keyframes, outside, NaN."""
    profiles = [Profile(((0.0, 2.0),)), Profile(((0.0, 1.0), (0.0, 2.0), (1.0, 3.0))),
                Profile(((0.0, 0), (1.0, 4), (2.5, -1))),
                Profile(((0.5, 0.1), (1.5, -0.2)), sine_amplitude=0.05, sine_freq_hz=2.0)]
    for p in profiles:
        for t in (-1.0, 0.0, 0.25, 0.5, 1.0, 1.2, 1.5, 2.5, 3.0, float("nan")):
            want = float(p(t))
            got = p.at(t)
            assert type(got) is float
            assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(
                want, rel=1e-15, abs=1e-15), (p, t, got, want)

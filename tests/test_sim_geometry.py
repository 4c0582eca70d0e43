"""Camera model and scene geometry of the simulator: known answers, no rendering shortcuts."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from drivers.sim import geometry as geo
from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene

STRONG = geo.Intrinsics(
    640, 480, 380.0, 381.0, 321.0, 238.0, (-0.30, 0.10, 0.0005, -0.0003, -0.012)
)


@pytest.fixture(scope="module", params=[1, -1], ids=["inboard", "outboard"])
def constant_scene(request: pytest.FixtureRequest) -> Scene:
    return Scene(get_scenario("constant", noise_sigma_dn=0.0, vignetting=0.0,
                              contact_shadow=0.0, side=request.param))


@pytest.fixture(scope="module")
def ramp_scene() -> Scene:
    return Scene(get_scenario("braking-ramp"))


def test_distortion_matches_opencv_and_round_trips() -> None:
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.4, 0.4, 200),
                           rng.uniform(0.3, 2.0, 200)])
    mine = geo.project(STRONG, pts, distorted=True)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), STRONG.camera_matrix,
                               STRONG.dist_array)
    np.testing.assert_allclose(mine, ref.reshape(-1, 2), atol=1e-9)
    back = geo.undistort_pixels(STRONG, mine)
    np.testing.assert_allclose(back, pts[:, :2] / pts[:, 2:], atol=1e-8)
    # Every pixel of the image (corners included) inverts to a ray that re-projects onto it.
    rays = geo.pixel_rays(STRONG)
    again = geo.project(STRONG, rays.reshape(-1, 3), distorted=True).reshape(480, 640, 2)
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    assert np.max(np.abs(again[..., 0] - u)) < 1e-6
    assert np.max(np.abs(again[..., 1] - v)) < 1e-6


def test_camera_looks_down_and_contact_is_mid_image(ramp_scene: Scene) -> None:
    axis = ramp_scene.pose.rotation[2]  # optical axis in hub coordinates
    assert axis[1] < -0.9 and axis[2] < 0  # towards the tyre, pitched down
    row = ramp_scene.truth(0)
    assert 0.4 * 480 < row.contact_y_px < 0.6 * 480
    assert 0.3 * 640 < row.contact_x_px < 0.7 * 640


def test_road_image_speed_grows_towards_the_bottom(ramp_scene: Scene) -> None:
    sc = ramp_scene
    h0 = sc.config.kinematics.height_nominal_m
    cy = sc.truth(0).contact_y_px
    speeds = []
    for v in np.linspace(cy + 5, 479, 12):
        p = sc.road_point_hub(320.0, float(v), h0)
        speeds.append(geo.image_velocity_px_s(sc.intrinsics, sc.pose, p,
                                              np.array([-1.0, 0.0, 0.0]))[0])
    assert np.all(np.diff(speeds) > 0)  # parallax: nearer road moves faster
    assert speeds[-1] > 2.0 * speeds[0]
    # The envelope: 0.5 m/s at the contact >= 2 px/frame, 15 m/s at the bottom <= ~300.
    assert 0.5 * speeds[0] / 100 >= 2.0
    assert 15.0 * speeds[-1] / 100 < 320.0


def test_truth_speeds_are_finite_differences_of_surface_points(ramp_scene: Scene) -> None:
    """Move material points with the integrated kinematics and project them: their image
    velocity at the contact point must equal the truth row (computed analytically)."""
    sc = ramp_scene
    kin = sc.kinematics
    dt = 1e-4
    for t0 in (0.7, 2.0, 3.2):
        row = sc.truth_at(t0)
        h0 = float(kin.height_m(t0))
        # Road: the material point at the contact at t0 stays at world X, road height.
        xw = float(kin.road_distance_m(t0))
        y_c = float(sc.contact_point_hub(h0)[1])  # on the (bulged) sidewall face

        def road_px(t: float, xw: float = xw, y_c: float = y_c) -> np.ndarray:
            p = np.array([xw - float(kin.road_distance_m(t)), y_c, -float(kin.height_m(t))])
            return geo.project(sc.intrinsics, sc.pose.to_camera(p))

        # Tyre: the material point at the contact at t0 rotates rigidly with theta.
        th0 = float(kin.theta_rad(t0))

        def tyre_px(t: float, th0: float = th0, h0: float = h0, y_c: float = y_c) -> np.ndarray:
            a = float(kin.theta_rad(t)) - th0
            x, z = 0.0, -h0
            p = np.array([x * np.cos(a) + z * np.sin(a), y_c,
                          -x * np.sin(a) + z * np.cos(a)])
            return geo.project(sc.intrinsics, sc.pose.to_camera(p))

        v_road = (road_px(t0 + dt) - road_px(t0 - dt)) / (2 * dt)
        v_tyre = (tyre_px(t0 + dt) - tyre_px(t0 - dt)) / (2 * dt)
        assert v_road[0] == pytest.approx(row.v_road_contact_px_s, rel=1e-4)
        assert v_tyre[0] == pytest.approx(row.v_tyre_contact_px_s, rel=1e-4)
        np.testing.assert_allclose(road_px(t0), [row.contact_x_px, row.contact_y_px], atol=1e-9)
        # Forward driving moves the road towards +x (documented convention).
        assert row.v_road_contact_px_s > 0


def test_outboard_camera_mirrors_the_motion() -> None:
    sc = Scene(get_scenario("braking-ramp", side=-1))
    row = sc.truth(150)
    ref = Scene(get_scenario("braking-ramp")).truth(150)
    assert row.v_road_contact_px_s < 0 and row.v_tyre_contact_px_s < 0  # towards -x
    assert row.v_road_contact_px_s == pytest.approx(-ref.v_road_contact_px_s, rel=0.02)
    assert row.slip == ref.slip
    assert sc.pose.rotation[2][1] > 0.9  # looking along +Y at the outer sidewall


def _shift_px(a: np.ndarray, b: np.ndarray, y0: int, y1: int, x0: int, x1: int,
              search: int, min_corr: float = 0.75) -> tuple[float, float]:
    """Displacement (dx, dy) of patch a[y0:y1, x0:x1] in b (sub-pixel, parabola fits)."""
    sy = 10
    tpl = a[y0:y1, x0:x1].astype(np.float32)
    strip = b[y0 - sy:y1 + sy, x0 - search:x1 + search].astype(np.float32)
    res = cv2.matchTemplate(strip, tpl, cv2.TM_CCOEFF_NORMED)
    ky, kx = np.unravel_index(int(np.argmax(res)), res.shape)
    assert res[ky, kx] > min_corr

    def vertex(left: float, c: float, right: float) -> float:
        return float(0.5 * (left - right) / (left - 2 * c + right))

    ox = vertex(*res[ky, kx - 1:kx + 2]) if 0 < kx < res.shape[1] - 1 else 0.0
    oy = vertex(*res[ky - 1:ky + 2, kx]) if 0 < ky < res.shape[0] - 1 else 0.0
    return kx + ox - search, ky + oy - sy


def test_rendered_motion_matches_the_geometry(constant_scene: Scene) -> None:
    """Patches of consecutive rendered frames move as the geometry predicts: road below the
    contact (parallax), tyre above it (slower higher up)."""
    sc = constant_scene
    a, b = sc.render(10), sc.render(11)
    row = sc.truth(10)
    cy = round(row.contact_y_px)
    st = sc.kinematics.state(sc.time_s(10))
    dt = sc.time_s(11) - sc.time_s(10)
    for dy in (30, 90, 150):  # road rows below the contact
        v = cy + dy
        p = sc.road_point_hub(300.0, float(v), st.height_m)
        p1 = p + np.array([-st.speed_m_s * dt, 0.0, 0.0])
        du, dv = (geo.project(sc.intrinsics, sc.pose.to_camera(p1))
                  - geo.project(sc.intrinsics, sc.pose.to_camera(p)))
        got = _shift_px(a, b, v - 4, v + 5, 270, 330, 160)
        assert got[0] == pytest.approx(du, abs=0.25), (dy, got, du)
        assert got[1] == pytest.approx(dv, abs=0.25), (dy, got, dv)
    for dy in (-20, -60, -100):  # tyre rows above the contact
        v = cy + dy
        p = sc.sidewall_point_hub(300.0, float(v))
        assert np.hypot(p[0], p[2]) < sc.config.tyre.outer_radius_m  # on the sidewall
        ang = st.omega_rad_s * dt
        p1 = np.array([p[0] * np.cos(ang) + p[2] * np.sin(ang), p[1],
                       -p[0] * np.sin(ang) + p[2] * np.cos(ang)])
        du, dv = (geo.project(sc.intrinsics, sc.pose.to_camera(p1))
                  - geo.project(sc.intrinsics, sc.pose.to_camera(p)))
        # The wheel turns ~7.6 degrees per frame here: turn the first patch by the wheel's
        # angle (the sidewall is nearly fronto-parallel; mirrored for the outboard camera).
        rot = cv2.getRotationMatrix2D((300.0, float(v)), float(np.degrees(ang)) * sc.side, 1.0)
        a_rot = cv2.warpAffine(a, rot, (a.shape[1], a.shape[0]), flags=cv2.INTER_CUBIC)
        got = _shift_px(a_rot, b, v - 10, v + 11, 290, 311, 60, min_corr=0.8)
        assert got[0] == pytest.approx(du, abs=0.4), (dy, got, du)
        assert got[1] == pytest.approx(dv, abs=0.4), (dy, got, dv)


@pytest.mark.parametrize("px_per_frame", [30.0, 150.0, 200.0])
def test_a_scene_scaled_to_a_road_displacement_moves_the_road_that_far(
        px_per_frame: float) -> None:
    """`at_road_displacement`: the road's displacement at the contact is the one asked for,
    the speed no more than 15 m/s (the rest by the lens), the slip untouched."""
    from drivers.sim.scenarios import at_road_displacement

    base = get_scenario("random", seed=11)
    cfg = at_road_displacement(base, px_per_frame)
    truth = Scene(cfg).truth(0)
    assert abs(truth.v_road_contact_px_s) / cfg.fps == pytest.approx(px_per_frame, rel=0.01)
    assert cfg.kinematics.speed_m_s(0.0) <= 15.0 + 1e-9
    assert truth.slip == pytest.approx(Scene(base).truth(0).slip, abs=1e-9)
    if px_per_frame == 30.0:  # seed 11: 2.1 m/s through fx 451 px; 30 px by speed alone
        assert cfg.camera.fx_px == base.camera.fx_px
    else:  # at 15 m/s, and a longer lens
        assert cfg.kinematics.speed_m_s(0.0) == pytest.approx(15.0)
        assert cfg.camera.fx_px > base.camera.fx_px

"""Named, deterministic scene presets (used by the accuracy tests and the sim camera).

    constant      4 m/s, no slip: quick sanity check
    braking-ramp  4 m/s, slip 0 -> -0.30 over 3 s, bounce 2.3 + 4.1 Hz, load-transfer drift
    lockup        4 m/s, braking to s = -1 (locked) then -1.1 (wheel turning backwards)
    slow-drive    1 m/s, driving slip +0.1 .. +0.2
    fast-blur     13-14 m/s, 0.5 ms exposure (motion blur 4-13 px), JPEG quality 70, mild lens
    distorted     4 m/s, slip sine, strong barrel lens k1 = -0.3 (writes 15 checkerboards)
    sine-slip     6 m/s, slip oscillating -0.15 +- 0.1 at 1.5 Hz, speed ramp 6 -> 5 m/s,
                  another camera placement (yawed back, rolled, lower and closer)
    random        everything drawn from the seed within the rig's envelope: speed, slip
                  profile, bounce, camera placement and side (a third outboard, road
                  moving to -x), lens, exposure, compression, textures
                  (``get_scenario("random", seed=N)``), for robustness tests
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.sim.config import (
    CameraConfig,
    ImagingConfig,
    SceneConfig,
    TextureConfig,
    TyreConfig,
)
from drivers.sim.kinematics import Bounce, KinematicsConfig, Profile
from drivers.sim.world import World


def _bounce(seed_phase: float, amp_m: float = 0.004) -> tuple[Bounce, ...]:
    return (
        Bounce(amplitude_m=amp_m, freq_hz=2.3, phase_rad=seed_phase),
        Bounce(amplitude_m=0.4 * amp_m, freq_hz=4.1, phase_rad=1.7 + seed_phase),
    )


def _constant() -> SceneConfig:
    return SceneConfig(
        name="constant",
        duration_s=1.0,
        kinematics=KinematicsConfig(speed_m_s=Profile.constant(4.0), slip=Profile.constant(0.0)),
    )


def _braking_ramp() -> SceneConfig:
    return SceneConfig(
        name="braking-ramp",
        duration_s=4.0,
        kinematics=KinematicsConfig(
            speed_m_s=Profile(((0.0, 4.0), (4.0, 3.9))),
            slip=Profile(((0.0, 0.0), (0.5, 0.0), (3.5, -0.30))),
            # Braking unloads this wheel: the loaded radius grows by ~6 mm (paper, Fig. 7).
            drift=Profile(((0.5, 0.0), (3.5, 0.006))),
            bounce=_bounce(0.3),
        ),
    )


def _lockup() -> SceneConfig:
    return SceneConfig(
        name="lockup",
        duration_s=3.0,
        kinematics=KinematicsConfig(
            speed_m_s=Profile(((0.0, 4.0), (3.0, 3.8))),
            slip=Profile(((0.0, -0.05), (0.4, -0.05), (1.6, -1.0), (2.0, -1.0), (2.6, -1.1))),
            drift=Profile(((0.4, 0.0), (2.0, 0.008))),
            bounce=_bounce(1.1, 0.003),
        ),
    )


def _slow_drive() -> SceneConfig:
    return SceneConfig(
        name="slow-drive",
        duration_s=3.0,
        kinematics=KinematicsConfig(
            speed_m_s=Profile.constant(1.0),
            slip=Profile(((0.0, 0.1), (3.0, 0.2))),
            drift=Profile(((0.0, 0.0), (3.0, -0.003))),  # driving loads the wheel
            bounce=_bounce(2.0, 0.002),
        ),
    )


def _fast_blur() -> SceneConfig:
    return SceneConfig(
        name="fast-blur",
        duration_s=2.0,
        kinematics=KinematicsConfig(
            speed_m_s=Profile(((0.0, 13.0), (2.0, 14.0))),
            slip=Profile(((0.0, -0.02), (2.0, -0.12))),
            drift=Profile(((0.0, 0.0), (2.0, 0.003))),
            bounce=_bounce(0.7, 0.005),
        ),
        camera=CameraConfig(dist_coeffs=(-0.08, 0.02, 0.0, 0.0, 0.0)),
        imaging=ImagingConfig(exposure_s=0.0005, noise_sigma_dn=3.0, jpeg_quality=70),
    )


def _distorted() -> SceneConfig:
    return SceneConfig(
        name="distorted",
        duration_s=2.0,
        kinematics=KinematicsConfig(
            speed_m_s=Profile.constant(4.0),
            slip=Profile(((0.0, -0.1),), sine_amplitude=0.08, sine_freq_hz=1.0),
            bounce=_bounce(0.2),
        ),
        camera=CameraConfig(dist_coeffs=(-0.30, 0.10, 0.0005, -0.0003, -0.012)),
        checkerboards=15,
    )


def _sine_slip() -> SceneConfig:
    return SceneConfig(
        name="sine-slip",
        duration_s=3.0,
        kinematics=KinematicsConfig(
            speed_m_s=Profile(((0.0, 6.0), (3.0, 5.0))),
            slip=Profile(((0.0, -0.15),), sine_amplitude=0.1, sine_freq_hz=1.5),
            bounce=_bounce(0.9),
        ),
        camera=CameraConfig(yaw_deg=-6.0, roll_deg=-1.0, height_m=0.16, lateral_m=0.5),
    )


def _random(seed: int) -> SceneConfig:
    """A scene drawn from `seed`, kept inside the envelope of RIG.md: road displacement
    at the contact point of about 2.5-110 px per frame, slip in [-1.1, +0.3]."""
    rng = np.random.default_rng([seed, 99])
    u = rng.uniform
    cam = CameraConfig(
        fx_px=float(u(300, 470)),
        fy_px=0.0,  # set below (square pixels, within 0.5 %)
        lateral_m=float(u(0.40, 0.80)),
        height_m=float(u(0.12, 0.26)),
        forward_m=float(u(-0.06, 0.06)),
        yaw_deg=float(u(-10, 10)),
        roll_deg=float(u(-2.5, 2.5)),
        dist_coeffs=(float(u(-0.32, 0.0)), 0.0, float(u(-1e-3, 1e-3)), float(u(-1e-3, 1e-3)),
                     0.0),
        side=int(rng.choice([1, 1, -1])),  # a third of them outboard: road moves to -x
    )
    k1 = cam.dist_coeffs[0]
    # Keep the lens invertible over the image (k2 ~ k1^2 as in real wide-angle lenses).
    cam = dataclasses.replace(cam, fy_px=cam.fx_px * float(u(0.995, 1.005)),
                              dist_coeffs=(k1, k1 * k1 * 1.1, *cam.dist_coeffs[2:]))
    scale_px_m = cam.fx_px / math.hypot(cam.lateral_m, cam.height_m)
    v_lo, v_hi = 2.5 * 100 / scale_px_m, 110 * 100 / scale_px_m
    v_lo, v_hi = max(0.5, v_lo), min(15.0, v_hi)
    speed = float(math.exp(u(math.log(v_lo), math.log(v_hi))))
    dur = 2.0
    kind = int(rng.integers(5))
    if kind == 0:  # braking ramp
        s_end = float(u(-0.5, -0.05))
        slip = Profile(((0.0, 0.0), (0.3, 0.0), (dur, s_end)))
    elif kind == 1:  # oscillating brake
        slip = Profile(((0.0, float(u(-0.3, -0.05))),), sine_amplitude=float(u(0.02, 0.1)),
                       sine_freq_hz=float(u(0.5, 3.0)))
    elif kind == 2:  # lock-up and backwards turning
        slip = Profile(((0.0, -0.05), (0.8, -1.0), (1.2, -1.0), (1.8, float(u(-1.1, -1.0)))))
    elif kind == 3:  # driving
        slip = Profile(((0.0, float(u(0.0, 0.1))), (dur, float(u(0.1, 0.3)))))
    else:  # free rolling
        slip = Profile.constant(float(u(-0.02, 0.02)))
    kin = KinematicsConfig(
        speed_m_s=Profile(((0.0, speed), (dur, speed * float(u(0.9, 1.05))))),
        slip=slip,
        height_nominal_m=float(u(0.28, 0.31)),
        drift=Profile(((0.0, 0.0), (dur, float(u(-0.004, 0.008))))),
        bounce=(Bounce(float(u(0.001, 0.006)), float(u(1.0, 5.0)), float(u(0, 6.3))),
                Bounce(float(u(0.0, 0.002)), float(u(3.0, 5.0)), float(u(0, 6.3)))),
    )
    imaging = ImagingConfig(
        exposure_s=float(rng.choice([0.0, u(0.0001, 0.0006)])),
        noise_sigma_dn=float(u(1.0, 4.0)),
        jpeg_quality=int(rng.choice([0, int(u(60, 95))])),
        gain=float(u(0.8, 1.2)),
        vignetting=float(u(0.0, 0.4)),
        contact_shadow=float(u(0.0, 0.5)),
    )
    texture = TextureConfig(
        road_stones_per_m2=float(u(8000, 30000)),
        road_stone_grey_std=float(u(20, 50)),
        road_binder_grey=float(u(70, 120)),
        road_max_stone_mm=float(u(6, 20)),
        tyre_lettering=float(u(0.3, 1.2)),
        tyre_dust=float(u(0.2, 1.5)),
    )
    tyre = TyreConfig(outer_radius_m=kin.height_nominal_m + float(u(0.012, 0.022)),
                      rim_radius_m=float(u(0.17, 0.215)))
    return SceneConfig(name="random", duration_s=dur, kinematics=kin, seed=seed, camera=cam,
                       imaging=imaging, texture=texture, tyre=tyre)


_BUILDERS: dict[str, Callable[[], SceneConfig]] = {
    "constant": _constant,
    "braking-ramp": _braking_ramp,
    "lockup": _lockup,
    "slow-drive": _slow_drive,
    "fast-blur": _fast_blur,
    "distorted": _distorted,
    "sine-slip": _sine_slip,
    "random": lambda: _random(1),
}

SCENARIOS: tuple[str, ...] = tuple(_BUILDERS)


def at_road_displacement(cfg: SceneConfig, px_per_frame: float,
                         max_speed_m_s: float = 15.0) -> SceneConfig:
    """`cfg` with the road moving `px_per_frame` at the contact point at its first frame:
    the speed profile scaled, up to `max_speed_m_s` at the start, and the rest by a longer
    lens (the focal length scaled, the field of view narrowed). RIG.md's envelope reaches
    200 px a frame at up to 15 m/s: a close camera or a long lens at speed; the random
    scenes draw up to 110 px."""
    now = abs(World(cfg).truth(0).v_road_contact_px_s) / cfg.fps
    if now <= 0 or px_per_frame <= 0:
        raise ValueError(f"at_road_displacement: the road moves {now:.3g} px a frame, asked "
                         f"for {px_per_frame:.3g}")
    factor = px_per_frame / now
    speed = cfg.kinematics.speed_m_s
    v0 = abs(speed.keyframes[0][1])
    by_speed = min(factor, max_speed_m_s / v0) if v0 > 0 else 1.0
    by_lens = factor / by_speed
    kin = dataclasses.replace(cfg.kinematics, speed_m_s=dataclasses.replace(
        speed, keyframes=tuple((t, v * by_speed) for t, v in speed.keyframes),
        sine_amplitude=speed.sine_amplitude * by_speed))
    cam = dataclasses.replace(cfg.camera, fx_px=cfg.camera.fx_px * by_lens,
                              fy_px=cfg.camera.fy_px * by_lens)
    out = dataclasses.replace(cfg, kinematics=kin, camera=cam)
    out.validate()
    return out

_SIZE_KEYS = {"width_px", "height_px"}


def get_scenario(name: str, **overrides: Any) -> SceneConfig:
    """A named preset with overrides: top-level `SceneConfig` fields (duration_s, fps,
    seed, jitter_s), `width_px`/`height_px` (the focal length and centre scale with the
    width, keeping the field of view), any `ImagingConfig` or `CameraConfig` field by
    name, or whole `camera=`/`tyre=`/`imaging=`/`kinematics=` objects or dicts."""
    if name == "random":
        cfg = _random(int(overrides.get("seed", 1)))
    else:
        try:
            cfg = _BUILDERS[name]()
        except KeyError:
            raise KeyError(
                f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})"
            ) from None
    top = {f.name for f in dataclasses.fields(SceneConfig)}
    cam_fields = {f.name for f in dataclasses.fields(CameraConfig)}
    img_fields = {f.name for f in dataclasses.fields(ImagingConfig)}
    tyre_fields = {f.name for f in dataclasses.fields(TyreConfig)}
    tex_fields = {f.name for f in dataclasses.fields(TextureConfig)}
    tex_over: dict[str, Any] = {}
    cam_over: dict[str, Any] = {}
    img_over: dict[str, Any] = {}
    tyre_over: dict[str, Any] = {}
    top_over: dict[str, Any] = {}
    for key, value in overrides.items():
        if key in ("camera", "imaging", "tyre", "texture") and isinstance(value, dict):
            {"camera": cam_over, "imaging": img_over, "tyre": tyre_over,
             "texture": tex_over}[key].update(value)
        elif key in top:
            top_over[key] = value
        elif key in cam_fields:
            cam_over[key] = value
        elif key in img_fields:
            img_over[key] = value
        elif key in tyre_fields:
            tyre_over[key] = value
        elif key in tex_fields:
            tex_over[key] = value
        else:
            raise KeyError(f"scenario {name!r}: unknown override {key!r}")
    cfg = dataclasses.replace(cfg, **top_over)
    if cam_over:
        cam = cfg.camera
        if "width_px" in cam_over and "fx_px" not in cam_over:
            k = float(cam_over["width_px"]) / cam.width_px
            cam_over.setdefault("fx_px", cam.fx_px * k)
            cam_over.setdefault("fy_px", cam.fy_px * k)
            if cam.cx_px is not None:
                cam_over.setdefault("cx_px", cam.cx_px * k)
            if cam.cy_px is not None:
                cam_over.setdefault("cy_px", cam.cy_px * k)
        if "dist_coeffs" in cam_over:
            cam_over["dist_coeffs"] = tuple(float(c) for c in cam_over["dist_coeffs"])
        cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cam, **cam_over))
    if img_over:
        cfg = dataclasses.replace(cfg, imaging=dataclasses.replace(cfg.imaging, **img_over))
    if tyre_over:
        cfg = dataclasses.replace(cfg, tyre=dataclasses.replace(cfg.tyre, **tyre_over))
    if tex_over:
        cfg = dataclasses.replace(cfg, texture=dataclasses.replace(cfg.texture, **tex_over))
    cfg.validate()
    return cfg

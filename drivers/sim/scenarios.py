"""Named, deterministic scene presets (used by the accuracy tests and the sim camera).

    constant      4 m/s, no slip: quick sanity check
    braking-ramp  4 m/s, slip 0 -> -0.30 over 3 s, bounce 2.3 + 4.1 Hz, load-transfer drift
    lockup        4 m/s, braking to s = -1 (locked) then -1.1 (wheel turning backwards)
    slow-drive    1 m/s, driving slip +0.1 .. +0.2
    fast-blur     13-14 m/s, 0.5 ms exposure (motion blur 4-13 px), JPEG quality 70, mild lens
    distorted     4 m/s, slip sine, strong barrel lens k1 = -0.3 (with checkerboards)
    sine-slip     6 m/s, slip oscillating -0.15 +- 0.1 at 1.5 Hz, speed ramp 6 -> 5 m/s
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

from drivers.sim.config import CameraConfig, ImagingConfig, SceneConfig, TyreConfig
from drivers.sim.kinematics import Bounce, KinematicsConfig, Profile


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


_BUILDERS: dict[str, Callable[[], SceneConfig]] = {
    "constant": _constant,
    "braking-ramp": _braking_ramp,
    "lockup": _lockup,
    "slow-drive": _slow_drive,
    "fast-blur": _fast_blur,
    "distorted": _distorted,
    "sine-slip": _sine_slip,
}

SCENARIOS: tuple[str, ...] = tuple(_BUILDERS)

_SIZE_KEYS = {"width_px", "height_px"}


def get_scenario(name: str, **overrides: Any) -> SceneConfig:
    """A named preset with overrides: top-level `SceneConfig` fields (duration_s, fps,
    seed, jitter_s), `width_px`/`height_px` (the focal length and centre scale with the
    width, keeping the field of view), any `ImagingConfig` or `CameraConfig` field by
    name, or whole `camera=`/`tyre=`/`imaging=`/`kinematics=` objects or dicts."""
    try:
        cfg = _BUILDERS[name]()
    except KeyError:
        raise KeyError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})") from None
    top = {f.name for f in dataclasses.fields(SceneConfig)}
    cam_fields = {f.name for f in dataclasses.fields(CameraConfig)}
    img_fields = {f.name for f in dataclasses.fields(ImagingConfig)}
    tyre_fields = {f.name for f in dataclasses.fields(TyreConfig)}
    cam_over: dict[str, Any] = {}
    img_over: dict[str, Any] = {}
    tyre_over: dict[str, Any] = {}
    top_over: dict[str, Any] = {}
    for key, value in overrides.items():
        if key in ("camera", "imaging", "tyre") and isinstance(value, dict):
            {"camera": cam_over, "imaging": img_over, "tyre": tyre_over}[key].update(value)
        elif key in top:
            top_over[key] = value
        elif key in cam_fields:
            cam_over[key] = value
        elif key in img_fields:
            img_over[key] = value
        elif key in tyre_fields:
            tyre_over[key] = value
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
    if not (cfg.duration_s > 0 and math.isfinite(cfg.duration_s)):
        raise ValueError(f"scenario {name!r}: duration_s must be > 0, got {cfg.duration_s}")
    if not cfg.fps > 0:
        raise ValueError(f"scenario {name!r}: fps must be > 0, got {cfg.fps}")
    return cfg

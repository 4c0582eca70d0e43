"""The parameters of one simulated scene (all of them end up in scene.json)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from drivers.sim.kinematics import Bounce, KinematicsConfig, Profile, TyreForces


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """Pinhole + OpenCV lens, mounted on the hub, inboard of the tyre, looking outboard.

    `lateral_m` is the distance from the camera centre to the sidewall face plane along
    the axle, `height_m` the camera's height above the road at nominal load, `forward_m`
    its offset along X from below the hub. `pitch_deg=None` aims the optical axis at the
    contact point, so the contact sits mid-image.
    """

    width_px: int = 640
    height_px: int = 480
    fx_px: float = 380.0
    fy_px: float = 380.0
    cx_px: float | None = None  # None: image centre
    cy_px: float | None = None
    dist_coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    lateral_m: float = 0.55
    height_m: float = 0.18
    forward_m: float = 0.0
    pitch_deg: float | None = None
    yaw_deg: float = 4.0
    roll_deg: float = 0.5
    #: +1: inboard, looking outboard at the inner sidewall (road moves towards +x);
    #: -1: outboard, looking inboard at the outer sidewall (road moves towards -x)
    side: int = 1

    def resolved_pitch_deg(self) -> float:
        if self.pitch_deg is not None:
            return self.pitch_deg
        return math.degrees(math.atan2(self.height_m, math.hypot(self.lateral_m, self.forward_m)))


@dataclass(frozen=True, slots=True)
class TyreConfig:
    outer_radius_m: float = 0.315  # unloaded
    rim_radius_m: float = 0.205
    shoulder_m: float = 0.022  # outer band where the rounded shoulder/tread shows
    sidewall_y_m: float = 0.10  # the visible (inner) sidewall face plane, hub frame
    #: the sidewall bulges towards the camera between rim and tread (a sine profile in the
    #: radius, zero at the rim and at the outer radius), so tyre depth varies with radius
    bulge_m: float = 0.010


@dataclass(frozen=True, slots=True)
class ImagingConfig:
    exposure_s: float = 0.0  # > 0: motion blur by averaging sub-frames over the exposure
    blur_subframes: int = 0  # 0: chosen so a sub-frame step is <= ~2 px
    max_blur_subframes: int = 12
    noise_sigma_dn: float = 2.0  # sensor read noise, grey levels (std)
    jpeg_quality: int = 0  # 1..100: compress every frame as a JPEG (0: no)
    gain: float = 1.0
    vignetting: float = 0.25  # relative darkening at the image corners
    contact_shadow: float = 0.25  # darkening of the road beside the tyre (its shadow)


@dataclass(frozen=True, slots=True)
class TextureConfig:
    """Looks of the procedural textures (positions come from the seed)."""

    road_stones_per_m2: float = 22000.0
    road_stone_grey_std: float = 38.0
    road_binder_grey: float = 95.0
    road_max_stone_mm: float = 14.0
    tyre_lettering: float = 1.0  # contrast of the raised lettering (0: none)
    tyre_dust: float = 1.0  # amount of dust and mud specks on the sidewall


@dataclass(frozen=True, slots=True)
class SceneConfig:
    name: str
    duration_s: float
    kinematics: KinematicsConfig
    fps: float = 100.0
    seed: int = 1
    jitter_s: float = 0.0  # std of the trigger time around k/fps (truth has the real time)
    checkerboards: int = 0  # calibration images `write_scene` adds by default
    camera: CameraConfig = field(default_factory=CameraConfig)
    tyre: TyreConfig = field(default_factory=TyreConfig)
    imaging: ImagingConfig = field(default_factory=ImagingConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)

    @property
    def n_frames(self) -> int:
        return max(1, math.floor(self.duration_s * self.fps + 1e-9))

    def validate(self) -> None:
        """Raise ValueError naming the first parameter that makes no physical sense."""
        c, t, im, k = self.camera, self.tyre, self.imaging, self.kinematics
        checks: list[tuple[bool, str, object]] = [
            (self.duration_s > 0 and math.isfinite(self.duration_s), "duration_s",
             self.duration_s),
            (self.fps > 0, "fps", self.fps),
            (self.jitter_s >= 0, "jitter_s", self.jitter_s),
            (self.checkerboards >= 0, "checkerboards", self.checkerboards),
            (16 <= c.width_px <= 8192 and 16 <= c.height_px <= 8192, "camera.width_px/height_px",
             (c.width_px, c.height_px)),
            (c.fx_px > 0 and c.fy_px > 0, "camera.fx_px/fy_px", (c.fx_px, c.fy_px)),
            (len(c.dist_coeffs) == 5, "camera.dist_coeffs", c.dist_coeffs),
            (c.lateral_m > 0, "camera.lateral_m", c.lateral_m),
            (0 < c.height_m < k.height_nominal_m, "camera.height_m", c.height_m),
            (c.side in (1, -1), "camera.side", c.side),
            (0 < t.rim_radius_m < t.outer_radius_m - t.shoulder_m, "tyre.rim_radius_m",
             t.rim_radius_m),
            (0 < k.height_nominal_m < t.outer_radius_m, "kinematics.height_nominal_m",
             k.height_nominal_m),
            (0 <= im.exposure_s < 1.0 / self.fps, "imaging.exposure_s", im.exposure_s),
            (im.noise_sigma_dn >= 0, "imaging.noise_sigma_dn", im.noise_sigma_dn),
            (0 <= im.jpeg_quality <= 100, "imaging.jpeg_quality", im.jpeg_quality),
            (im.blur_subframes >= 0 and im.max_blur_subframes >= 1, "imaging.blur_subframes",
             im.blur_subframes),
        ]
        for ok, key, value in checks:
            if not ok:
                raise ValueError(f"scene {self.name!r}: {key} = {value!r} is not valid")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SceneConfig:
        """Inverse of `to_dict` (e.g. to rebuild a scene from scene.json)."""
        k = d["kinematics"]

        def prof(p: dict[str, Any]) -> Profile:
            return Profile(
                keyframes=tuple((float(a), float(b)) for a, b in p["keyframes"]),
                sine_amplitude=float(p.get("sine_amplitude", 0.0)),
                sine_freq_hz=float(p.get("sine_freq_hz", 0.0)),
                sine_phase_rad=float(p.get("sine_phase_rad", 0.0)),
            )

        kin = KinematicsConfig(
            speed_m_s=prof(k["speed_m_s"]),
            slip=prof(k["slip"]),
            height_nominal_m=float(k["height_nominal_m"]),
            drift=prof(k["drift"]),
            bounce=tuple(Bounce(**b) for b in k["bounce"]),
            forces=TyreForces(**k["forces"]),
        )
        cam = dict(d["camera"])
        cam["dist_coeffs"] = tuple(cam["dist_coeffs"])
        return SceneConfig(
            name=d["name"],
            duration_s=float(d["duration_s"]),
            kinematics=kin,
            fps=float(d["fps"]),
            seed=int(d["seed"]),
            jitter_s=float(d["jitter_s"]),
            checkerboards=int(d.get("checkerboards", 0)),
            camera=CameraConfig(**cam),
            tyre=TyreConfig(**d["tyre"]),
            imaging=ImagingConfig(**d["imaging"]),
            texture=TextureConfig(**d.get("texture", {})),
        )

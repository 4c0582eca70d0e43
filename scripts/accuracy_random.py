"""Accuracy of the slip estimator on scenes drawn at random within the rig's envelope.

    python scripts/accuracy_random.py [--seeds 1-30] [--max-keypoints N]
                                      [--set FIELD=VALUE] [--road-px-per-frame PX]
                                      [--scene SECTION.FIELD=VALUE]

Each seed is `get_scenario("random", seed=N)` (lens, camera placement and side, speed,
slip profile, bounce, textures, exposure, JPEG; drivers/sim/scenarios.py), rendered and
measured frame by frame with the scene's own lens as calibration (what a good
checkerboard calibration of that camera gives). Prints one line per seed (the scene's
main parameters, valid fraction, RMS and max error of the valid samples in slip points)
and a summary: the method is judged on scenes it was not tuned on, and a valid sample
more than 5 points off would be a defect (the summary counts them). `--scene` sets a
scene parameter outside the drawn ranges (e.g. texture.road_stone_grey_std=10, a road of
low contrast; imaging.exposure_s=0.001): how the method fares on scenes unlike its own.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim.config import SceneConfig
from drivers.sim.scenarios import at_road_displacement, get_scenario
from drivers.sim.scene import Scene
from rigd.measure.config import MeasureConfig
from rigd.sim_accuracy import measure_scene


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def scene_override(cfg: SceneConfig, item: str) -> SceneConfig:
    """`cfg` with one SECTION.FIELD=VALUE set (section: camera, tyre, imaging, texture);
    ValueError naming the item when there is no such field."""
    path, _, text = item.partition("=")
    section, _, name = path.partition(".")
    part = getattr(cfg, section, None)
    if not text or not dataclasses.is_dataclass(part) or name not in {
            f.name for f in dataclasses.fields(part)}:
        raise ValueError(f"--scene {item!r}: expected SECTION.FIELD=VALUE, e.g. "
                         "texture.road_stone_grey_std=10")
    current = getattr(part, name)  # None: a derived default (camera.pitch_deg), a float
    try:
        value = (float if current is None else type(current))(float(text))
    except ValueError:
        raise ValueError(f"--scene {item!r}: {text!r} is not a number") from None
    return dataclasses.replace(cfg, **{section: dataclasses.replace(part, **{name: value})})


def measure(seed: int, config: MeasureConfig, road_px_per_frame: float | None = None,
            scene_items: tuple[str, ...] = ()) -> tuple[float, float, float, str]:
    """(valid fraction, RMS points, max points, a description of the scene)."""
    cfg = get_scenario("random", seed=seed)
    for item in scene_items:
        cfg = scene_override(cfg, item)
    if road_px_per_frame is not None:
        cfg = at_road_displacement(cfg, road_px_per_frame)
    scene = Scene(cfg)
    cfg, cam = scene.config, scene.config.camera
    result = measure_scene(scene, config)
    what = (f"speed {cfg.kinematics.speed_m_s(0.0):5.2f} m/s, side {cam.side:+d}, "
            f"fx {cam.fx_px:3.0f} px, k1 {cam.dist_coeffs[0]:+.2f}, yaw {cam.yaw_deg:+5.1f} deg, "
            f"exposure {cfg.imaging.exposure_s * 1e3:.2f} ms, jpeg {cfg.imaging.jpeg_quality:2d}")
    return result.valid_fraction, result.rms_points, result.max_points, what


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="1-30", help="seeds, e.g. 1-30 or 3,7,11")
    p.add_argument("--max-keypoints", type=int, default=None,
                   help="override [measure] max_keypoints (corner density)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a MeasureConfig field (repeatable), e.g. lk_window_px=15")
    p.add_argument("--road-px-per-frame", type=float, default=None, metavar="PX",
                   help="scale each scene so the road moves PX a frame at the contact "
                        "(speed up to 15 m/s, then a longer lens): the envelope's fast end")
    p.add_argument("--scene", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="set a scene parameter (repeatable), e.g. "
                        "texture.road_stone_grey_std=10 or imaging.exposure_s=0.001")
    args = p.parse_args()
    try:
        for item in args.scene:
            scene_override(get_scenario("random", seed=1), item)
    except ValueError as err:
        print(f"accuracy_random: {err}", file=sys.stderr)
        return 2
    try:
        seeds = _seeds(args.seeds)
    except ValueError:
        print(f"accuracy_random: --seeds {args.seeds!r}: expected e.g. 1-30 or 3,7,11",
              file=sys.stderr)
        return 2
    overrides: dict[str, object] = {}
    if args.max_keypoints is not None:
        overrides["max_keypoints"] = args.max_keypoints
    fields = {f.name: f for f in dataclasses.fields(MeasureConfig)}
    for item in args.set:
        name, _, text = item.partition("=")
        if name not in fields or not text:
            print(f"accuracy_random: --set {item!r}: expected FIELD=VALUE with a MeasureConfig "
                  f"field", file=sys.stderr)
            return 2
        default = getattr(MeasureConfig(), name)
        if isinstance(default, bool):
            overrides[name] = text.lower() in ("1", "true", "yes")
        elif default is None:
            overrides[name] = float(text)
        else:
            overrides[name] = type(default)(text)
    config = MeasureConfig(**overrides)  # type: ignore[arg-type]
    rows = []
    for seed in seeds:
        valid, rms, worst, what = measure(seed, config, args.road_px_per_frame,
                                          tuple(args.scene))
        rows.append((valid, rms, worst))
        print(f"seed {seed:3d}: {what}: valid {100 * valid:5.1f} %, RMS {rms:.2f}, "
              f"max {worst:.2f} points", flush=True)
    a = np.asarray(rows)
    print(f"{len(rows)} scenes: median valid {100 * np.median(a[:, 0]):.1f} % (lowest "
          f"{100 * a[:, 0].min():.1f} %), median RMS {np.nanmedian(a[:, 1]):.2f} points, "
          f"worst max {np.nanmax(a[:, 2]):.2f} points, scenes with a valid sample more than "
          f"5 points off: {int((a[:, 2] > 5).sum())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

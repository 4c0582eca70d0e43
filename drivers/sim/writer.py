"""Write a scene to disk: video, truth.csv, scene.json, optional checkerboards.

Codecs: ``ffv1`` (lossless, default; OpenCV's FFmpeg backend writes and reads it here),
``mjpg`` (lossy, like a USB camera's compressed stream) and ``png`` (a folder
``frames/000000.png``...). If the video writer cannot open the chosen codec the writer
falls back to ``png`` and records that in scene.json (`codec`) and the log.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.sim.checkerboard import render_checkerboards
from drivers.sim.config import SceneConfig
from drivers.sim.scene import Scene
from drivers.sim.truth import FIELDS, write_truth

log = logging.getLogger(__name__)

CODECS: dict[str, str] = {"ffv1": "FFV1", "mjpg": "MJPG"}
CHECKERBOARD = (9, 6)  # inner corners (cols, rows)
CHECKER_SQUARE_M = 0.03


def scene_metadata(scene: Scene, codec: str, checkerboards: int) -> dict[str, Any]:
    intr = scene.intrinsics
    return {
        "config": scene.config.to_dict(),
        "n_frames": scene.n_frames,
        "fps": scene.fps,
        "codec": codec,
        "camera_matrix": intr.camera_matrix.tolist(),
        "dist_coeffs": list(intr.dist_coeffs),
        "image_size": [intr.width_px, intr.height_px],
        "camera_pose": {
            "rotation_cam_from_hub": scene.pose.rotation.tolist(),
            "centre_hub_m": scene.pose.centre_m.tolist(),
            "pitch_deg": scene.config.camera.resolved_pitch_deg(),
        },
        "checkerboards": {
            "count": checkerboards,
            "board_inner_corners": list(CHECKERBOARD),
            "square_m": CHECKER_SQUARE_M,
        },
        "conventions": {
            "truth_image_coordinates": "undistorted image, same camera matrix (px)",
            "road_motion": ("+x (left to right) when the vehicle drives forward"
                            if scene.side == 1 else
                            "-x (right to left) when the vehicle drives forward"),
            "slip": "(tread - vehicle) / vehicle, SAE sign; braking < 0",
            "frame_time": "t_s is the trigger time = centre of the exposure",
            "truth_columns": list(FIELDS),
        },
        "displacement": scene.displacement_summary(),
    }


def write_scene(config: SceneConfig, out_dir: Path | str, codec: str = "ffv1",
                checkerboards: int | None = None, progress: bool = True) -> Path:
    """Render the whole scene into `out_dir`; returns the video path (or frames folder).
    `checkerboards=None` takes the scenario's default (`config.checkerboards`)."""
    if checkerboards is None:
        checkerboards = config.checkerboards
    if codec not in (*CODECS, "png"):
        raise ValueError(f"unknown codec {codec!r} (known: ffv1, mjpg, png)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = Scene(config)
    size = (scene.intrinsics.width_px, scene.intrinsics.height_px)
    writer = None
    target = out / "video.avi"
    if codec in CODECS:
        writer = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*CODECS[codec]),
                                 scene.fps, size, isColor=False)
        if not writer.isOpened():
            log.warning("OpenCV cannot write %s video here; writing PNG frames instead", codec)
            writer = None
            codec = "png"
    if writer is None:
        target = out / "frames"
        target.mkdir(exist_ok=True)

    frames = range(scene.n_frames)
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=scene.n_frames, unit="frame", desc=f"simulate {config.name}")
    rows = []
    try:
        for i in frames:
            img = scene.render(i)
            if writer is not None:
                writer.write(img)
            else:
                cv2.imwrite(str(target / f"{i:06d}.png"), img)
            rows.append(scene.truth(i))
            if bar is not None:
                bar.update(1)
    finally:
        if writer is not None:
            writer.release()
        if bar is not None:
            bar.close()
    write_truth(out / "truth.csv", rows)
    if checkerboards > 0:
        cb_dir = out / "checkerboards"
        cb_dir.mkdir(exist_ok=True)
        boards = render_checkerboards(scene.intrinsics, checkerboards, CHECKERBOARD,
                                      CHECKER_SQUARE_M, config.seed)
        for k, im in enumerate(boards):
            cv2.imwrite(str(cb_dir / f"board_{k:03d}.png"), im)
    meta = scene_metadata(scene, codec, checkerboards)
    (out / "scene.json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
    return target


def _json_default(o: object) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")

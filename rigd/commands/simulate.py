"""`rigd simulate`: render a synthetic contact-patch scene with ground truth."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rigd.commands._args import DURATION_S, count, number

NAME = "simulate"
HELP = "render a synthetic tyre/road scene: video, truth.csv, scene.json, checkerboards"


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size out of range: {text!r}")
    return w, h


def add_arguments(p: argparse.ArgumentParser) -> None:
    from drivers.sim.scenarios import SCENARIOS

    p.add_argument("-o", "--output", type=Path, required=True, help="folder to write")
    p.add_argument("--scenario", default="braking-ramp", choices=SCENARIOS,
                   help="named preset (default braking-ramp)")
    p.add_argument("--duration", type=DURATION_S, help="seconds (default: the scenario's)")
    # a video's frame rate is stored as a ratio its readers take up to ~1000 (3000 came
    # back as 600 frames/s, a fifth of the frames)
    p.add_argument("--fps", type=number(0.0, 1000.0, lo_open=True),
                   help="frame rate, at most 1000 (default 100)")
    p.add_argument("--size", type=_size, help="WIDTHxHEIGHT (default 640x480; the field "
                   "of view is kept)")
    p.add_argument("--codec", default="ffv1", choices=("ffv1", "mjpg", "png"),
                   help="ffv1 = lossless video (default), mjpg = lossy, png = image folder")
    p.add_argument("--checkerboards", type=count(0, 1000), metavar="N",
                   help="also write N checkerboard images through the same lens "
                   "(default: the scenario's, 15 for distorted, else 0)")
    p.add_argument("--seed", type=count(0, 2**31), help="texture/noise seed (default 1)")


def run(args: argparse.Namespace) -> int:
    from drivers.sim.scenarios import get_scenario
    from drivers.sim.writer import write_scene

    overrides: dict[str, object] = {}
    if args.duration is not None:
        if not args.duration > 0:
            print("rigd simulate: --duration must be > 0", file=sys.stderr)
            return 2
        overrides["duration_s"] = args.duration
    if args.fps is not None:
        if not args.fps > 0:
            print("rigd simulate: --fps must be > 0", file=sys.stderr)
            return 2
        overrides["fps"] = args.fps
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.size is not None:
        overrides["width_px"], overrides["height_px"] = args.size
    if args.checkerboards is not None and args.checkerboards < 0:
        print("rigd simulate: --checkerboards must be >= 0", file=sys.stderr)
        return 2
    try:
        config = get_scenario(args.scenario, **overrides)
    except (KeyError, ValueError) as err:
        print(f"rigd simulate: {err}", file=sys.stderr)
        return 2
    try:
        target = write_scene(config, args.output, codec=args.codec,
                             checkerboards=args.checkerboards, progress=True)
    except OSError as err:
        print(f"rigd simulate: {args.output}: {err}", file=sys.stderr)
        return 2
    import json

    meta = json.loads((args.output / "scene.json").read_text())
    disp = meta["displacement"]
    n_boards = meta["checkerboards"]["count"]
    fallback = "" if meta["codec"] == args.codec else f" (codec {args.codec} unavailable)"
    print(
        f"{config.name}: {meta['n_frames']} frames {meta['image_size'][0]}x"
        f"{meta['image_size'][1]} @ {config.fps:g} Hz -> {target}{fallback}; road "
        f"{disp['road_contact_px_per_frame_min']:.1f}-{disp['road_contact_px_per_frame_max']:.1f}"
        f" px/frame at the contact, up to {disp['road_bottom_px_per_frame_max']:.1f} at the "
        f"bottom; truth.csv, scene.json"
        + (f", {n_boards} checkerboards" if n_boards else "")
    )
    return 0

"""`rigd calibrate`: camera matrix and lens distortion from checkerboard images."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

NAME = "calibrate"
HELP = "calibrate the lens from checkerboard images; write a calibration JSON"


def _board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"board must be COLSxROWS inner corners, got {text!r}") from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(f"board needs at least 2x2 inner corners: {text!r}")
    return cols, rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", type=Path, nargs="+", help="checkerboard images (or folders)")
    p.add_argument("--board", type=_board, required=True,
                   help="inner corners COLSxROWS, e.g. 9x6")
    p.add_argument("--square", type=float, required=True, help="square size in metres")
    p.add_argument("-o", "--output", type=Path, required=True, help="calibration JSON to write")


def run(args: argparse.Namespace) -> int:
    from rigd.errors import RigdError
    from rigd.measure.undistort import calibrate_from_images

    paths: list[Path] = []
    for p in args.images:
        if p.is_dir():
            found = sorted(q for q in p.iterdir()
                           if q.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".pgm",
                                                   ".tif", ".tiff"))
            if not found:
                print(f"rigd calibrate: {p}: folder holds no images", file=sys.stderr)
                return 2
            paths.extend(found)
        elif not p.exists():
            print(f"rigd calibrate: {p}: no such file", file=sys.stderr)
            return 2
        else:
            paths.append(p)
    try:
        cal = calibrate_from_images(paths, args.board, args.square)
        cal.save(args.output)
    except RigdError as err:
        print(f"rigd calibrate: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"rigd calibrate: {args.output}: {err}", file=sys.stderr)
        return 2
    k, d = cal.camera_matrix, cal.dist_coeffs
    for r in cal.rejected:
        print(f"rigd calibrate: board not found in {r} (skipped)", file=sys.stderr)
    for r in cal.repeated:
        print(f"rigd calibrate: {r} shows the same view as an earlier image (skipped)",
              file=sys.stderr)
    print(f"calibrated from {cal.n_images} of {len(paths)} images, "
          f"{cal.image_size[0]}x{cal.image_size[1]}, RMS reprojection error {cal.rms_px:.3f} px")
    print(f"  fx {k[0, 0]:.2f}  fy {k[1, 1]:.2f}  cx {k[0, 2]:.2f}  cy {k[1, 2]:.2f} px")
    print("  dist (k1 k2 p1 p2 k3) " + " ".join(f"{v:+.5f}" for v in d.ravel()))
    print(f"wrote {args.output}")
    return 0

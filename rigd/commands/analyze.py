"""`rigd analyze`: the paper's offline workflow on a video, image folder or recording."""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

from rigd.commands._args import FPS, count

NAME = "analyze"
HELP = "measure slip offline from a video, an image folder or a recording; write CSV"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", type=Path, help="video (.avi/.mp4/.mkv), image folder or .mcap")
    p.add_argument("-o", "--output", type=Path, required=True, help="CSV file to write")
    p.add_argument("--fps", type=FPS, help="frame rate when the input has none (default 100)")
    p.add_argument("--calibration", type=Path, help="camera calibration (rigd calibrate)")
    p.add_argument("--config", type=Path, help="TOML file; its [measure] table is used")
    p.add_argument("--tracker", choices=("lk", "sift"), help="override the tracker")
    p.add_argument("--plot", type=Path, help="PNG: slip and contact height, and Figure 3")
    p.add_argument("--truth", type=Path, help="truth.csv of a simulated scene, for the plot "
                   "and an error summary (default: truth.csv beside the input)")
    p.add_argument("--view", nargs="?", const="", default=None, metavar="FILE.rrd",
                   help="live view with rerun: save to FILE.rrd, or with no FILE serve on "
                   "gRPC port 9876 for `rerun rerun+http://127.0.0.1:9876/proxy`")
    p.add_argument("--view-every", type=count(1), default=5, metavar="N",
                   help="with --view: show every N-th image (default 5)")


def run(args: argparse.Namespace) -> int:
    from rigd.errors import RigdError

    try:
        return _run(args)
    except RigdError as err:
        print(f"rigd analyze: {err}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    import dataclasses
    import math

    from rigd.analysis import analyze, write_csv
    from rigd.errors import ConfigError, InputError
    from rigd.measure.config import MeasureConfig
    from rigd.measure.estimator import SlipEstimator

    # what is written and read besides the input, checked before the (long) analysis
    _check_writable(args.output, "-o")
    if args.plot is not None:
        _check_writable(args.plot, "--plot")
    if args.truth is not None and not args.truth.is_file():
        raise InputError(f"--truth {args.truth}: no such file")
    beside = args.input.parent if args.input.is_file() else args.input
    truth = _load_truth(args.truth or beside / "truth.csv")

    config = MeasureConfig()
    if args.config is not None:
        try:
            table = tomllib.loads(args.config.read_text()).get("measure", {})
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(str(args.config), "-", str(err)) from err
        config = MeasureConfig.from_mapping(table, file=str(args.config))
    if args.tracker:
        config = dataclasses.replace(config, tracker=args.tracker)
    calibration = None
    if args.calibration is not None:
        try:
            from rigd.measure.undistort import Calibration
        except ImportError as err:
            raise InputError(f"calibration support missing: {err}") from err
        calibration = Calibration.load(args.calibration)
    if args.view is None:
        estimator = SlipEstimator(config, calibration)
        result = analyze(args.input, estimator, fps=args.fps)
    else:
        from rigd.view import LiveView, TappedEstimator

        tapped = TappedEstimator(config, calibration)
        view = LiveView.from_option(args.view, "rigd-analyze", every_n=args.view_every)
        try:
            result = analyze(args.input, tapped, fps=args.fps, on_sample=lambda s: view.log_sample(
                s, tapped.last_debug, tapped.last_image))
        finally:
            view.close()
        print(f"live view: {view.target}")
    write_csv(result.samples, args.output)

    n = len(result.samples)
    valid = [s for s in result.samples if s.valid]
    line = (f"{args.input}: {result.frames} frames, {n} samples, {len(valid)} valid "
            f"({100 * result.valid_fraction:.1f} %)")
    if valid:
        mean_slip = sum(s.slip for s in valid) / len(valid)
        line += f", mean slip {100 * mean_slip:+.2f} %"
    if truth is not None and valid:
        errors = [s.slip - truth[s.frame][1] for s in valid if s.frame in truth]
        if errors:
            rms = math.sqrt(sum(e * e for e in errors) / len(errors))
            worst = max(abs(e) for e in errors)
            line += f", vs truth RMS {100 * rms:.2f} points, max {100 * worst:.2f}"
    print(line)
    print(f"wrote {args.output}")
    if args.plot is not None:
        from rigd.plots import plot_analysis

        t_truth = s_truth = None
        if truth is not None:
            keys = sorted(truth)
            t_truth = [truth[k][0] for k in keys]
            s_truth = [truth[k][1] for k in keys]
        plot_analysis(result.samples, args.plot, pair=result.figure3,
                      image=result.figure3_image, truth_t_s=t_truth, truth_slip=s_truth)
        print(f"wrote {args.plot}")
    return 0


def _check_writable(path: Path, option: str) -> None:
    """InputError naming `option` unless `path` can be written (its folder made)."""
    import os

    from rigd.errors import InputError

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{option} {path}: cannot make its folder: {err.strerror}") from err
    if path.is_dir() or not os.access(path.parent, os.W_OK):
        raise InputError(f"{option} {path}: cannot write there")


def _load_truth(path: Path | None) -> dict[int, tuple[float, float]] | None:
    """frame -> (t_s, slip) from a simulated scene's truth.csv, if there is one;
    InputError naming it if it is not one."""
    import csv

    from rigd.errors import InputError

    if path is None or not path.is_file():
        return None
    try:
        with path.open(newline="") as fh:
            return {int(row["frame"]): (float(row["t_s"]), float(row["slip"]))
                    for row in csv.DictReader(fh)}
    except (OSError, KeyError, ValueError, TypeError, csv.Error) as err:
        raise InputError(f"{path}: not a truth.csv (columns frame, t_s, slip): "
                         f"{type(err).__name__}: {err}") from err

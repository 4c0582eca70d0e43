"""`rigd analyze`: the paper's offline workflow on a video, image folder or recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rigd.commands._args import FPS, count

NAME = "analyze"
HELP = "measure slip offline from a video, an image folder or a recording; write CSV"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", type=Path, help="video (.avi/.mp4/.mkv), image folder or .mcap")
    p.add_argument("-o", "--output", type=Path, required=True, help="CSV file to write")
    p.add_argument("--fps", type=FPS, help="frame rate when the input has none (default 100)")
    p.add_argument("--calibration", type=Path, help="camera calibration (rigd calibrate; "
                   "default: the --config's [calibration], or a recording's own)")
    p.add_argument("--config", type=Path, help="rigd configuration (TOML); its [measure] and "
                   "[calibration] are used (default for a recording: the one it was made with)")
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
    from rigd.errors import InputError
    from rigd.measure.estimator import SlipEstimator

    # what is written and read besides the input, checked before the (long) analysis
    for option, out in (("-o", args.output), ("--plot", args.plot)):
        if out is None:
            continue
        if args.input.exists() and out.resolve() == args.input.resolve():
            raise InputError(f"{option} {out}: is the input; write the results elsewhere")
        _check_writable(out, option)
    if args.truth is not None and not args.truth.is_file():
        raise InputError(f"--truth {args.truth}: no such file")
    beside = args.input.parent if args.input.is_file() else args.input
    truth = _load_truth(args.truth or beside / "truth.csv")

    config, calibration, source = _measurement_setup(args)
    if args.tracker:
        config = dataclasses.replace(config, tracker=args.tracker)
    if calibration is None:
        # a distorted lens left uncalibrated makes valid samples points wrong: say so
        print(f"rigd analyze: no calibration ({source}): frames measured without "
              "undistortion; give --calibration for a real lens", file=sys.stderr)
    else:
        print(f"calibration: {source}")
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
    if result.bad_frames:
        print(f"rigd analyze: {result.bad_frames} frames could not be measured (BAD_FRAME: "
              "empty, or another size than the frames before)", file=sys.stderr)
    if result.declared_frames is not None and result.frames < result.declared_frames:
        # a decoder skips what it cannot decode: the frames after a loss are numbered and
        # timed as if none was lost
        print(f"rigd analyze: {args.input} declares {result.declared_frames} frames, "
              f"{result.frames} were read: a damaged or truncated file; after a loss the "
              "frames' numbers and times are shifted", file=sys.stderr)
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


def _measurement_setup(args: argparse.Namespace) -> tuple[Any, Any, str]:
    """(MeasureConfig, calibration or None, where the calibration came from): from
    --config (validated as `rigd run` validates it: errors name the file and key) and
    --calibration, which wins; with neither, a recording's own (as it was measured live;
    `rigd replay` does the same)."""
    from rigd.config import load_config
    from rigd.errors import InputError
    from rigd.measure.config import MeasureConfig
    from rigd.measure.undistort import Calibration
    from rigd.runtime.daemon import load_calibration

    config = MeasureConfig()
    calibration: Any = None
    source = "none given"
    if args.config is not None:
        cfg = load_config(args.config)
        config = MeasureConfig.from_mapping(dict(cfg.measure.overrides), cfg.source, "measure")
        if cfg.calibration.file and args.calibration is None:
            calibration = load_calibration(cfg)
            source = f"{cfg.calibration.file}, from {args.config} [calibration] file"
    elif args.input.suffix.lower() == ".mcap" and args.input.is_file():
        from rigd.record.reader import open_recording

        recorded = open_recording(args.input).recorded_config() or {}
        measure = recorded.get("measure")
        if isinstance(measure, dict):
            config = MeasureConfig.from_mapping(dict(measure), f"{args.input} (its config)",
                                                "measure")
        calib = recorded.get("calibration")
        file = calib.get("file") if isinstance(calib, dict) else None
        if isinstance(file, str) and file and args.calibration is None:
            try:
                calibration = Calibration.load(Path(file))
            except (OSError, ValueError, KeyError, InputError) as err:
                raise InputError(f"{args.input}: the calibration it was recorded with, "
                                 f"{file}: {err}; give --calibration") from err
            source = f"{file}, as recorded in {args.input}"
    if args.calibration is not None:
        calibration = Calibration.load(args.calibration)
        source = str(args.calibration)
    return config, calibration, source


def _check_writable(path: Path, option: str) -> None:
    """InputError naming `option` unless `path` can be written (its folder made): tried by
    opening it, so a file that exists read-only, or a folder that takes no files (/proc),
    is found before the analysis, not after it."""
    from rigd.errors import InputError

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{option} {path}: cannot make its folder: {err.strerror}") from err
    if path.is_dir():
        raise InputError(f"{option} {path}: is a folder")
    existed = path.exists()
    try:
        with path.open("a"):
            pass
    except OSError as err:
        raise InputError(f"{option} {path}: cannot write there: {err.strerror}") from err
    if not existed:
        path.unlink()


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

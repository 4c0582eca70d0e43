"""`rigd replay REC.mcap`: a recording through the same pipeline and publishers again."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rigd.commands._view_option import add_view_argument, apply_view_option

NAME = "replay"
HELP = "feed a recording's frames and sensor messages through the pipeline; new recording"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC.mcap", help="a rigd recording")
    parser.add_argument("--fast", action="store_true",
                        help="as fast as possible, never dropping a frame (deterministic)")
    parser.add_argument("-o", "--output", metavar="DIR", default=None,
                        help="directory of the new recording (default: ./replays)")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="configuration for CAN, pipeline and recording (default: the "
                             "embedded simulated rig, with the recording's [measure] and "
                             "[calibration])")
    parser.add_argument("--can-log", metavar="FILE", default=None,
                        help="log every CAN frame sent and received (.asc, .blf, ...)")
    add_view_argument(parser)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from rigd.config import CalibrationConfig, MeasureSection, load_config, log_resolved
    from rigd.errors import RigdError
    from rigd.runtime.daemon import Daemon, format_summary
    from rigd.runtime.replay import ReplayCamera

    path = Path(args.recording)
    holder: list[Daemon] = []

    def forward(topic: str, log_ns: int, pub_ns: int, obj: object) -> None:
        if holder:
            holder[0].replay_message(topic, obj)

    try:
        cfg = load_config(args.config)
        camera = ReplayCamera(path, fast=args.fast, on_message=forward)
        recorded = camera.recorded_config()
        if args.config is None and recorded:
            # the measurement as it was configured when the file was recorded (its errors
            # name the recording, not the default configuration)
            cfg = dataclasses.replace(cfg, source=f"{path} (the configuration recorded in it)")
            if isinstance(recorded.get("measure"), dict):
                cfg = dataclasses.replace(cfg, measure=MeasureSection(dict(recorded["measure"])))
            calib = recorded.get("calibration")
            if isinstance(calib, dict) and isinstance(calib.get("file"), str):
                cfg = dataclasses.replace(
                    cfg, calibration=CalibrationConfig(file=calib["file"]))
        cfg = dataclasses.replace(
            cfg, recording=dataclasses.replace(cfg.recording, enabled=True, image_every_n=1))
        cfg = apply_view_option(cfg, args.view)
        log_resolved(cfg)
        daemon = Daemon(cfg, camera=camera, can_log=args.can_log,
                        record_dir=args.output or "replays", record_prefix="replay",
                        lossless=args.fast, readout=sys.stdout)
        holder.append(daemon)
        summary = daemon.run()
    except RigdError as err:
        print(f"rigd replay: {err}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    if summary.error:
        return 1  # a pipeline thread died: systemd's Restart=on-failure must see it
    n = daemon.replay_counts
    print(f"replayed {camera.frames_read} frames and {n['readings']} sensor readings from "
          f"{path} (reference slip recomputed: {daemon.sensors.references} samples; "
          f"{n['recorded_references']} recorded ones left out; {n['malformed']} malformed "
          f"and {camera.undecodable} undecodable messages skipped)")
    if camera.skipped_unframed or camera.gaps_shortened:  # wild times (ReplayCamera's doc)
        print(f"{camera.skipped_unframed} sensor messages recorded more than "
              f"{camera.max_gap_s:g} s from every frame skipped; {camera.gaps_shortened} "
              f"longer recorded silences replayed as {camera.max_gap_s:g} s")
    if camera.corrupt is not None:
        print(f"rigd replay: stopped early: {camera.corrupt}", file=sys.stderr)
        return 2
    return 0

"""`rigd run`: the daemon (with no --config, the simulated rig)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from types import FrameType

from rigd.commands._args import DURATION_S
from rigd.commands._view_option import add_view_argument, apply_view_option

NAME = "run"
HELP = "run the daemon: camera -> slip on CAN and MCAP (default: the simulated rig)"

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE",
                        help="TOML configuration (default: the embedded simulated rig)")
    parser.add_argument("--duration", metavar="S", type=DURATION_S, default=None,
                        help="stop cleanly after S seconds (default: until SIGINT/SIGTERM)")
    parser.add_argument("--can-log", metavar="FILE", default=None,
                        help="log every CAN frame sent and received (.asc, .blf, ...)")
    parser.add_argument("--record-dir", metavar="DIR", default=None,
                        help="override recording.directory")
    parser.add_argument("--no-record", action="store_true", help="do not record MCAP")
    add_view_argument(parser)


def install_stop_handlers(stop: object) -> dict[int, object]:
    """SIGINT/SIGTERM call `stop()` (which only sets an Event); returns the old handlers."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        log.warning("%s: stopping", signal.Signals(signum).name)
        stop()  # type: ignore[operator]

    old: dict[int, object] = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, handler)
    return old


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from rigd.config import load_config, log_resolved
    from rigd.errors import RigdError
    from rigd.runtime.daemon import Daemon, format_summary, with_sim_duration

    try:
        cfg = load_config(args.config)
        if args.no_record:
            cfg = dataclasses.replace(
                cfg, recording=dataclasses.replace(cfg.recording, enabled=False))
        cfg = apply_view_option(cfg, args.view)
    except RigdError as err:
        print(f"rigd run: {err}", file=sys.stderr)
        return 2
    cfg = with_sim_duration(cfg, args.duration)
    # the one-line-per-second status goes to the log when stdout is not a terminal
    logging.getLogger("rigd.status").setLevel(logging.INFO)
    log_resolved(cfg)
    daemon = Daemon(cfg, can_log=args.can_log, record_dir=args.record_dir,
                    readout=sys.stdout)
    old = install_stop_handlers(daemon.request_stop)
    try:
        summary = daemon.run(args.duration)
    except RigdError as err:
        print(f"rigd run: {err}", file=sys.stderr)
        return 2
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)  # type: ignore[arg-type]
    print(format_summary(summary))
    if summary.error:
        return 1  # a pipeline thread died: systemd's Restart=on-failure must see it
    if summary.frames == 0 and cfg.camera.backend == "file":
        # a video or folder of nothing readable: nothing was measured, say so
        print(f"rigd run: camera.options.path {cfg.camera.options.get('path')!r}: no "
              f"readable frame ({summary.camera.get('unreadable', 0)} unreadable)",
              file=sys.stderr)
        return 2
    return 0

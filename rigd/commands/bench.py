"""`rigd bench`: the simulated rig at full rate; throughput, drops, latency, memory."""

from __future__ import annotations

import argparse
import sys

NAME = "bench"
HELP = "run the simulated rig and print sustained fps, drops, frame-to-CAN latency, memory"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", metavar="S", type=float, default=20.0,
                        help="seconds to run (default 20; the target is shown over 60)")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="configuration (default: the embedded simulated rig)")
    parser.add_argument("--no-record", action="store_true",
                        help="without the MCAP recorder (default: record to a temp dir)")
    parser.add_argument("--workers", type=int, default=None, help="override pipeline.workers")


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import tempfile
    import threading
    import uuid

    from rigd.config import load_config
    from rigd.errors import RigdError
    from rigd.runtime.daemon import Daemon, format_summary, rss_bytes, with_sim_duration

    try:
        cfg = load_config(args.config)
    except RigdError as err:
        print(f"rigd bench: {err}", file=sys.stderr)
        return 2
    if args.config is None:
        # a private virtual CAN channel: a bench never talks to a running daemon's bus
        cfg = dataclasses.replace(
            cfg, can=dataclasses.replace(cfg.can, channel=f"bench-{uuid.uuid4().hex[:8]}"))
    if args.workers is not None:
        if args.workers < 1:
            print("rigd bench: --workers must be >= 1", file=sys.stderr)
            return 2
        cfg = dataclasses.replace(
            cfg, pipeline=dataclasses.replace(cfg.pipeline, workers=args.workers))
    if args.no_record:
        cfg = dataclasses.replace(cfg, recording=dataclasses.replace(cfg.recording,
                                                                     enabled=False))
    cfg = with_sim_duration(cfg, args.duration)
    rss: list[int] = []
    cpu_s: dict[str, float] = {}
    stop = threading.Event()

    def sample_rss() -> None:
        while not stop.wait(1.0):
            rss.append(rss_bytes())
            cpu_s.update(_thread_cpu_s())

    with tempfile.TemporaryDirectory(prefix="rigd-bench-") as tmp:
        daemon = Daemon(cfg, record_dir=tmp, readout=None)
        sampler = threading.Thread(target=sample_rss, daemon=True)
        sampler.start()
        try:
            summary = daemon.run(args.duration)
        except RigdError as err:
            print(f"rigd bench: {err}", file=sys.stderr)
            return 2
        finally:
            stop.set()
            sampler.join()
        rec_bytes = summary.recorder.get("bytes", 0)
    mib = 1024 * 1024
    print(format_summary(summary))
    if summary.error:
        return 1  # a pipeline thread died: systemd's Restart=on-failure must see it
    print(f"workers {cfg.pipeline.workers}, queue depth {cfg.pipeline.queue_depth}, "
          f"recording {'off' if args.no_record else f'on ({rec_bytes / mib:.0f} MiB)'}")
    print(f"RSS MiB: start {summary.rss_start_bytes / mib:.1f}, "
          f"end {summary.rss_end_bytes / mib:.1f}", end="")
    growth_mib = float("nan")
    if len(rss) >= 4:
        half = rss[len(rss) // 2:]
        growth_mib = (half[-1] - half[0]) / mib
        print(f"; second half min {min(half) / mib:.1f} max {max(half) / mib:.1f}")
    else:
        print()
    if cpu_s:
        # where the CPU went (two cores shared with everything else on this machine)
        busiest = sorted(cpu_s.items(), key=lambda kv: -kv[1])[:8]
        print("CPU per thread, % of one core: " + ", ".join(
            f"{name} {100 * sec / summary.duration_s:.0f}" for name, sec in busiest))
    # the targets, judged plainly (60 s runs are the reference)
    p99 = summary.latency_ms.p99
    checks = [
        (f"sustained {summary.fps:.1f} fps >= 99", summary.fps >= 99.0),
        (f"dropped frames {summary.drops} == 0", summary.drops == 0),
        (f"latency p99 {p99:.1f} ms <= 20", p99 <= 20.0),
        (f"memory growth in the second half {growth_mib:.1f} MiB < 5", growth_mib < 5.0),
    ]
    print("targets: " + "; ".join(f"{text} {'OK' if ok else 'MISSED'}" for text, ok in checks))
    return 0


def _thread_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) so far of each live Python thread, by thread name.

    Linux only (/proc/self/task/TID/stat); pool threads of one name prefix are summed.
    """
    import os
    import re
    import threading

    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for t in threading.enumerate():
        tid = t.native_id
        if tid is None:
            continue
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        # fields after the command: state is [0], utime [11], stime [12]
        sec = (int(fields[11]) + int(fields[12])) / tick
        name = re.sub(r"_\d+$", "", t.name)  # rigd-extract_0, _1 -> rigd-extract
        out[name] = out.get(name, 0.0) + sec
    return out

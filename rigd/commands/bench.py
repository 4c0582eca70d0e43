"""`rigd bench`: the simulated rig at full rate; throughput, drops, latency, memory."""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from rigd.commands._args import DURATION_S, count
from rigd.commands._proc import cpu_ticks, proc_cpu_s

NAME = "bench"
HELP = "run the simulated rig and print sustained fps, drops, frame-to-CAN latency, memory"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", metavar="S", type=DURATION_S, default=20.0,
                        help="seconds to run (default 20; the target is shown over 60)")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="configuration (default: the embedded simulated rig)")
    parser.add_argument("--no-record", action="store_true",
                        help="without the MCAP recorder (default: record to a temp dir)")
    parser.add_argument("--workers", type=count(1, 64), default=None,
                        help="override pipeline.workers")
    parser.add_argument("--record-dir", metavar="DIR", default=None,
                        help="where the run's recording goes (deleted afterwards; default: "
                             "the system's temp directory; /dev/shm: memory, no disk I/O)")


def run(args: argparse.Namespace) -> int:
    import tempfile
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
        cfg = dataclasses.replace(
            cfg, pipeline=dataclasses.replace(cfg.pipeline, workers=args.workers))
    if args.no_record:
        cfg = dataclasses.replace(cfg, recording=dataclasses.replace(cfg.recording,
                                                                     enabled=False))
    cfg = with_sim_duration(cfg, args.duration)
    if args.record_dir is not None and not os.path.isdir(args.record_dir):
        print(f"rigd bench: --record-dir {args.record_dir}: not a directory", file=sys.stderr)
        return 2
    rss: list[int] = []
    stop = threading.Event()
    cpu = _CpuWindow()

    latencies = _LatencyLog()
    with tempfile.TemporaryDirectory(prefix="rigd-bench-", dir=args.record_dir) as tmp:
        daemon = Daemon(cfg, record_dir=tmp, readout=None, extra_publishers=[latencies])

        def sample() -> None:
            while not stop.wait(1.0):
                rss.append(rss_bytes())
                cpu.sample(daemon)

        sampler = threading.Thread(target=sample, name="bench-sampler", daemon=True)
        sampler.start()
        ticks_before = cpu_ticks()
        try:
            summary = daemon.run(args.duration)
        except RigdError as err:
            print(f"rigd bench: {err}", file=sys.stderr)
            return 2
        finally:
            stop.set()
            sampler.join()
        ticks_after = cpu_ticks()
        rec_bytes = summary.recorder.get("bytes", 0)
    mib = 1024 * 1024
    print(format_summary(summary))
    if summary.error:
        return 1  # a pipeline thread died: systemd's Restart=on-failure must see it
    print(f"workers {cfg.pipeline.workers}, queue depth {cfg.pipeline.queue_depth}, "
          f"recording {'off' if args.no_record else f'on ({rec_bytes / mib:.0f} MiB)'}; "
          f"{summary.cpus or 'every process on every CPU (not isolated)'}")
    print(f"RSS MiB: start {summary.rss_start_bytes / mib:.1f}, "
          f"end {summary.rss_end_bytes / mib:.1f}", end="")
    growth_mib = float("nan")
    if len(rss) >= 4:
        half = rss[len(rss) // 2:]
        growth_mib = (half[-1] - half[0]) / mib
        print(f"; second half min {min(half) / mib:.1f} max {max(half) / mib:.1f}")
    else:
        print()
    for line in cpu.report():
        print(line)
    if ticks_before is not None and ticks_after is not None:
        print(_steal_report(ticks_before, ticks_after))
    print(latencies.startup_report())
    measured = latencies.measured_report()
    if measured is not None:
        print(measured)
    # the targets, judged plainly (60 s runs are the reference)
    p99 = summary.latency_ms.p99
    checks = [
        (f"sustained {summary.fps:.1f} fps >= 99", summary.fps >= 99.0),
        # a frame shed under overload (OVERLOAD) was sent on time but not measured
        (f"frames dropped {summary.drops} + shed {summary.overload} == 0",
         summary.drops + summary.overload == 0),
        (f"latency p99 {p99:.1f} ms <= 20", p99 <= 20.0),
        (f"memory growth in the second half {growth_mib:.1f} MiB < 5", growth_mib < 5.0),
    ]
    print("targets: " + "; ".join(f"{text} {'OK' if ok else 'MISSED'}" for text, ok in checks))
    return 0


def _steal_report(before: tuple[int, int], after: tuple[int, int]) -> str:
    """How much of the machine's CPU time its hypervisor took over the run (a shared VM's
    busy minutes: the same code's p99 then doubles)."""
    # (some kernels' steal counter has stepped back: never a negative share)
    steal, total = max(0, after[0] - before[0]), after[1] - before[1]
    share = 100.0 * steal / total if total > 0 else 0.0
    return (f"host: {share:.1f} % of this machine's CPU time stolen by its hypervisor over "
            f"the run (/proc/stat steal; 0 on bare metal)")


class _LatencyLog:
    """Every frame's receive time and frame-to-CAN latency (a publisher, after CAN), to
    show the start-up apart: the run's first pair bootstraps the tyre's motion by SIFT,
    tens of ms in one update, and the frames behind it are late until the backlog
    drains. The targets are judged over every frame all the same."""

    STARTUP_S = 2.0
    LATE_MS = 20.0

    def __init__(self) -> None:
        self.rows: list[tuple[int, float]] = []  # (t_recv_ns, latency_ms)
        self.measured_ms: list[float] = []  # the frames measured (not shed, OVERLOAD)
        from rigd.measure.types import Reason

        self._shed = Reason.OVERLOAD

    def publish(self, out: Any) -> None:
        if out.times is not None and out.frame is not None:
            self.rows.append((out.frame.t_host_ns, out.times.latency_ms))
            if out.sample.reason is not self._shed:
                self.measured_ms.append(out.times.latency_ms)

    def measured_report(self) -> str | None:
        """The latency of the measured samples apart, when some were shed: a shed frame
        goes out at about `shed_after_s`, a measured one later, and the two mix above."""
        if len(self.measured_ms) == len(self.rows) or not self.measured_ms:
            return None
        from rigd.runtime.health import Percentiles

        p = Percentiles.of(self.measured_ms)
        return (f"measured samples only ({p.n} of {len(self.rows)} frames; the rest shed): "
                f"frame-to-CAN p50 {p.p50:.1f} p99 {p.p99:.1f} max {p.max:.1f} ms")

    def startup_report(self) -> str:
        if not self.rows:
            return "start-up: no frames"
        import numpy as np

        t0 = self.rows[0][0]
        t = np.array([(r[0] - t0) * 1e-9 for r in self.rows])
        lat = np.array([r[1] for r in self.rows])
        first, rest = lat[t < self.STARTUP_S], lat[t >= self.STARTUP_S]
        text = (f"start-up (first {self.STARTUP_S:.0f} s, the SIFT bootstrap): "
                f"{int((first > self.LATE_MS).sum())} of its {first.size} frames over "
                f"{self.LATE_MS:.0f} ms (max {first.max():.1f} ms), of "
                f"{int((lat > self.LATE_MS).sum())} over {self.LATE_MS:.0f} ms in the whole run")
        if rest.size:
            p50, p99 = np.percentile(rest, [50, 99])
            text += (f"; after it: p50 {p50:.1f} p99 {p99:.1f} max {rest.max():.1f} ms "
                     f"({rest.size} frames)")
        return text


@dataclass(frozen=True, slots=True)
class _CpuSample:
    t_s: float  # monotonic
    threads_s: dict[str, float]  # CPU seconds so far per thread name of this process
    process_s: float  # CPU seconds so far of this process (all threads, native ones too)
    children_s: dict[str, float]  # CPU seconds so far per child process label
    frames: int = 0  # frames received so far


class _CpuWindow:
    """CPU per thread and per child process between the first frame and the last sample
    with all of the threads alive then still alive (samples are taken once a second).

    The window starts at the first once-a-second sample after the first frame arrived,
    so the start-up (imports, the simulated scene's textures, child processes starting)
    is shown apart instead of inflating MainThread's share of a run.
    """

    def __init__(self) -> None:
        self.start: _CpuSample | None = None
        self.end: _CpuSample | None = None
        self.startup_main_s = 0.0
        self._child_labels: dict[int, str] = {}

    def sample(self, daemon: Any) -> None:
        frames = daemon.health.snapshot().frames
        now = dataclasses.replace(_take_sample(self._labels(daemon)), frames=frames)
        if self.start is None:
            if frames > 0:
                self.start = now
                self.startup_main_s = now.threads_s.get("MainThread", 0.0)
            return
        if set(self.start.threads_s) <= set(now.threads_s):
            self.end = now  # not once the pipeline's threads are ending (their CPU goes)

    def _labels(self, daemon: Any) -> dict[int, str]:
        """Child pids by role (the measurement and the render process restart with new
        pids after a crash; their CPU is summed per role)."""
        pipeline = getattr(daemon, "pipeline", None)
        for role, pid in (
            ("measure", getattr(getattr(pipeline, "estimator", None), "pid", None)),
            ("render", getattr(getattr(pipeline, "camera", None), "render_pid", None)),
        ):
            if isinstance(pid, int):
                self._child_labels[pid] = role
        return self._child_labels

    def report(self) -> list[str]:
        a, b = self.start, self.end
        if a is None or b is None or b.t_s - a.t_s < 0.5:
            return []
        span_s = b.t_s - a.t_s
        frames = max(1, b.frames - a.frames)

        def pct(sec: float) -> str:
            return f"{100 * sec / span_s:.0f}"

        def per_frame(sec: float) -> str:  # comparable between runs of different fps
            return f"{1000 * sec / frames:.2f}"

        threads = {n: sec - a.threads_s.get(n, 0.0) for n, sec in b.threads_s.items()}
        busiest = sorted(threads.items(), key=lambda kv: -kv[1])[:10]
        children = {n: sec - a.children_s.get(n, 0.0) for n, sec in b.children_s.items()}
        own_s = b.process_s - a.process_s
        lines = [
            f"CPU per thread, % of one core, over {span_s:.0f} s from the first frame "
            "(start-up apart): " + ", ".join(f"{name} {pct(sec)}" for name, sec in busiest),
            f"CPU ms per frame ({frames} frames): " + ", ".join(
                f"{name} {per_frame(sec)}" for name, sec in busiest),
            f"start-up CPU before the first frame: MainThread {self.startup_main_s:.1f} s",
        ]
        parts = [f"daemon process {pct(own_s)} ({per_frame(own_s)} ms/frame)"]
        parts += [f"{name} process {pct(sec)} ({per_frame(sec)} ms/frame)" for name, sec in
                  sorted(children.items(), key=lambda kv: -kv[1])]
        total_s = own_s + sum(children.values())
        cores = os.cpu_count() or 1
        lines.append("CPU per process, % of one core: " + ", ".join(parts)
                     + f"; whole rig {pct(total_s)} of {100 * cores} ({cores} cores)")
        return lines


def _take_sample(labels: dict[int, str]) -> _CpuSample:
    children: dict[str, float] = {}
    for pid in _child_pids():
        sec = proc_cpu_s(f"/proc/{pid}/stat")
        if sec is None:
            continue
        name = labels.get(pid) or _child_name(pid)
        children[name] = children.get(name, 0.0) + sec
    return _CpuSample(time.monotonic(), _thread_cpu_s(),
                      proc_cpu_s("/proc/self/stat") or 0.0, children)


def _child_pids() -> list[int]:
    """This process's live children (Linux /proc: every task's ``children`` list)."""
    pids: list[int] = []
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return pids
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/children", encoding="ascii") as f:
                pids.extend(int(p) for p in f.read().split())
        except (OSError, ValueError):
            continue
    return pids


def _child_name(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return f"child {pid}"
    return "resource-tracker" if "resource_tracker" in cmdline else f"child {pid}"


def _thread_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) so far of each live Python thread, by thread name.

    Linux only (/proc/self/task/TID/stat); pool threads of one name prefix are summed.
    """
    out: dict[str, float] = {}
    for t in threading.enumerate():
        tid = t.native_id
        if tid is None:
            continue
        sec = proc_cpu_s(f"/proc/self/task/{tid}/stat")
        if sec is None:
            continue
        name = re.sub(r"_\d+$", "", t.name)  # rigd-extract_0, _1 -> rigd-extract
        out[name] = out.get(name, 0.0) + sec
    return out

"""`rigd bench-measure`: frames/s and per-step milliseconds of each tracker at 640x480."""

from __future__ import annotations

import argparse

NAME = "bench-measure"
HELP = "benchmark the measurement offline: frames/s and per-step ms for each tracker"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="braking-ramp", help="simulated scene to measure")
    p.add_argument("--frames", type=int, default=200, help="frames per run (rendered first)")
    p.add_argument("--trackers", default="lk,sift", help="comma-separated trackers")
    p.add_argument("--workers", type=int, default=2, help="threads running extract")
    p.add_argument("--repeat", type=int, default=3, help="runs per tracker; medians printed")


def run(args: argparse.Namespace) -> int:
    import os
    import platform
    import statistics
    import time
    from concurrent.futures import ThreadPoolExecutor

    from drivers.sim.scenarios import get_scenario
    from drivers.sim.scene import Scene
    from rigd.measure.config import MeasureConfig
    from rigd.measure.estimator import SlipEstimator

    scene = Scene(get_scenario(args.scenario))
    n = min(args.frames, scene.n_frames)
    images = [scene.render(i) for i in range(n)]
    times_ns = [round(scene.time_s(i) * 1e9) for i in range(n)]
    h, w = images[0].shape
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; scene {args.scenario}, {n} frames {w}x{h}, "
          f"{args.workers} extract workers, median of {args.repeat} runs")
    for name in [t.strip() for t in args.trackers.split(",") if t.strip()]:
        fps_serial: list[float] = []
        fps_pipe: list[float] = []
        extract_ms: list[float] = []
        steps: dict[str, list[float]] = {}
        valid: list[float] = []
        for _ in range(args.repeat):
            est = SlipEstimator(MeasureConfig(tracker=name))
            t0 = time.perf_counter()
            feats = [est.extract(im) for im in images]
            t1 = time.perf_counter()
            samples = [est.update(f, t, i) for i, (f, t) in enumerate(zip(feats, times_ns,
                                                                          strict=True))]
            t2 = time.perf_counter()
            extract_ms.append((t1 - t0) * 1e3 / n)
            steps.setdefault("update", []).append((t2 - t1) * 1e3 / n)
            for k, v in est.times.total_ms.items():
                steps.setdefault(k, []).append(v / max(est.times.count, 1))
            fps_serial.append(n / (t2 - t0))
            valid.append(sum(s.valid for s in samples) / max(len(samples) - 1, 1))
            # Pipelined as in the daemon: extract in a pool, update in frame order.
            est = SlipEstimator(MeasureConfig(tracker=name))
            t0 = time.perf_counter()
            with ThreadPoolExecutor(args.workers) as pool:
                for i, f in enumerate(pool.map(est.extract, images)):
                    est.update(f, times_ns[i], i)
            fps_pipe.append(n / (time.perf_counter() - t0))
        med = statistics.median
        step_text = ", ".join(f"{k} {med(v):.2f}" for k, v in steps.items() if k != "update")
        print(f"{name:5s} pipelined {med(fps_pipe):7.1f} frames/s | serial {med(fps_serial):6.1f}"
              f" frames/s | extract {med(extract_ms):.2f} ms, update {med(steps['update']):.2f}"
              f" ms ({step_text}) | valid {100 * med(valid):.0f} %")
    return 0

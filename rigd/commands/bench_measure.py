"""`rigd bench-measure`: frames/s and per-step milliseconds of each tracker at 640x480."""

from __future__ import annotations

import argparse
import sys

from rigd.commands._args import count, number

NAME = "bench-measure"
HELP = "benchmark the measurement offline: frames/s and per-step ms for each tracker"
_FIRST = 2  # frames before the steady state: the first pair bootstraps the motions


def add_arguments(p: argparse.ArgumentParser) -> None:
    from drivers.sim.scenarios import SCENARIOS

    p.add_argument("--scenario", default="braking-ramp", choices=SCENARIOS,
                   help="simulated scene to measure")
    p.add_argument("--frames", type=count(2), default=400, help="frames per run (rendered first)")
    p.add_argument("--trackers", default="lk,sift", help="comma-separated trackers")
    p.add_argument("--workers", type=count(1, 64), default=2, help="threads running extract")
    p.add_argument("--repeat", type=count(1, 1000), default=3,
                   help="runs per tracker; medians printed")
    p.add_argument("--process-fps", type=number(0.0, 10_000.0), default=100.0,
                   help="also feed the frames at this rate through the measurement process "
                        "as the daemon does (0: skip): its CPU per frame and latency")


def run(args: argparse.Namespace) -> int:
    import os
    import platform
    import statistics
    import time
    from concurrent.futures import ThreadPoolExecutor

    from drivers.sim.scenarios import get_scenario
    from drivers.sim.scene import Scene
    from rigd.measure.config import TRACKERS, MeasureConfig
    from rigd.measure.estimator import SlipEstimator

    trackers = [t.strip() for t in args.trackers.split(",") if t.strip()]
    unknown = [t for t in trackers if t not in TRACKERS]
    if unknown or not trackers:
        print(f"rigd bench-measure: --trackers {args.trackers!r}: expected a comma-separated "
              f"list of {', '.join(TRACKERS)}", file=sys.stderr)
        return 2
    scene = Scene(get_scenario(args.scenario))
    n = min(args.frames, scene.n_frames)
    images = [scene.render(i) for i in range(n)]
    times_ns = [round(scene.time_s(i) * 1e9) for i in range(n)]
    h, w = images[0].shape
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; scene {args.scenario}, {n} frames {w}x{h}, "
          f"{args.workers} extract workers, median of {args.repeat} runs")
    for name in trackers:
        fps_serial: list[float] = []
        fps_pipe: list[float] = []
        cpu_ms: list[float] = []
        first_ms: list[float] = []
        extract_ms: list[float] = []
        steps: dict[str, list[float]] = {}
        valid: list[float] = []
        for _ in range(args.repeat):
            est = SlipEstimator(MeasureConfig(tracker=name))
            t0 = time.perf_counter()
            feats = [est.extract(im) for im in images]
            t1 = time.perf_counter()
            # The first pair bootstraps the motions (SIFT on the tyre, once per run and
            # after a loss of track): timed apart from the steady state that follows.
            samples = [est.update(f, t, i) for i, (f, t) in enumerate(zip(feats[:_FIRST],
                                                                          times_ns[:_FIRST],
                                                                          strict=True))]
            t2, c2 = time.perf_counter(), time.process_time()
            samples += [est.update(f, t, i) for i, (f, t) in enumerate(
                zip(feats[_FIRST:], times_ns[_FIRST:], strict=True), start=_FIRST)]
            t3, c3 = time.perf_counter(), time.process_time()
            extract_ms.append((t1 - t0) * 1e3 / n)
            first_ms.append((t2 - t1) * 1e3)
            steady = n - _FIRST
            steps.setdefault("update", []).append((t3 - t2) * 1e3 / steady)
            for k, v in est.times.total_ms.items():
                steps.setdefault(k, []).append(v / max(est.times.count, 1))
            fps_serial.append(steady / ((t3 - t2) + (t1 - t0) * steady / n))
            cpu_ms.append((c3 - c2) * 1e3 / steady)  # every thread of the process
            valid.append(sum(s.valid for s in samples) / max(len(samples) - 1, 1))
            # Pipelined as in the daemon: extract in a pool, update in frame order.
            est = SlipEstimator(MeasureConfig(tracker=name))
            with ThreadPoolExecutor(args.workers) as pool:
                for i, f in enumerate(pool.map(est.extract, images)):
                    if i == _FIRST:
                        t0 = time.perf_counter()
                    est.update(f, times_ns[i], i)
            fps_pipe.append(steady / (time.perf_counter() - t0))
        med = statistics.median
        step_text = ", ".join(f"{k} {med(v):.2f}" for k, v in steps.items() if k != "update")
        print(f"{name:5s} pipelined {med(fps_pipe):7.1f} frames/s | serial {med(fps_serial):6.1f}"
              f" frames/s | extract {med(extract_ms):.2f} ms, update {med(steps['update']):.2f}"
              f" ms ({step_text}) | CPU {med(cpu_ms):.2f} ms/frame (all threads) | first pair"
              f" {med(first_ms):.0f} ms | valid {100 * med(valid):.0f} %")
    if args.process_fps > 0:
        _bench_process(images, times_ns, args)
    return 0


def _bench_process(images: list, times_ns: list[int], args: argparse.Namespace) -> None:
    """The frames paced at `--process-fps` through `MeasureProcess` (the daemon's default
    arrangement), LK tracker: the child's CPU per frame and the extract-to-sample time."""
    import statistics
    import time
    from concurrent.futures import ThreadPoolExecutor

    from rigd.commands._proc import proc_cpu_s
    from rigd.runtime.measure_process import MeasureProcess

    def cpu_s(pid: int) -> float:
        return proc_cpu_s(f"/proc/{pid}/stat") or 0.0

    from rigd.config import PipelineConfig

    period = 1.0 / args.process_fps
    overlap = PipelineConfig().measure_overlap  # as the daemon runs it
    cpu_ms: list[float] = []
    p50: list[float] = []
    p99: list[float] = []
    rates: list[float] = []
    for _ in range(args.repeat):
        with MeasureProcess(workers=args.workers, overlap=overlap) as mp, \
                ThreadPoolExecutor(2) as pool:
            assert mp.pid is not None
            lat: list[float] = []
            c0, t0 = cpu_s(mp.pid), time.monotonic()
            for i, image in enumerate(images):
                delay = t0 + i * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                t_in = time.monotonic()
                token = pool.submit(mp.extract, image).result()
                mp.update(token, times_ns[i], i)
                lat.append((time.monotonic() - t_in) * 1e3)
            elapsed = time.monotonic() - t0
            cpu_ms.append((cpu_s(mp.pid) - c0) * 1e3 / len(images))
        lat.sort()
        p50.append(lat[len(lat) // 2])
        p99.append(lat[min(len(lat) - 1, int(0.99 * len(lat)))])
        rates.append(len(images) / elapsed)
    med = statistics.median
    print(f"lk    measurement process fed at {args.process_fps:.0f} frames/s: "
          f"{med(rates):.1f} frames/s, child CPU {med(cpu_ms):.2f} ms/frame, "
          f"frame to sample p50 {med(p50):.2f} ms, p99 {med(p99):.2f} ms")

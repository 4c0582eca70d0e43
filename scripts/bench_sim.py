"""Render speed of the simulated scene (frames/s, median of runs) per scenario.

    python scripts/bench_sim.py [--runs 5] [--frames 100] [--scenario NAME ...]

Prints one line per scenario, the machine, and each scenario's image displacement
range (road at the contact point, road at the bottom row, tyre at the contact).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim.scenarios import SCENARIOS, get_scenario
from drivers.sim.scene import Scene


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--scenario", nargs="*", default=list(SCENARIOS))
    args = ap.parse_args()
    print(f"machine: {_cpu()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    for name in args.scenario:
        scene = Scene(get_scenario(name))
        n = min(args.frames, scene.n_frames)
        scene.render(0)  # warm-up
        rates = []
        for r in range(args.runs):
            t0 = time.perf_counter()
            for i in range(n):
                scene.render((i + r * 7) % scene.n_frames)
            rates.append(n / (time.perf_counter() - t0))
        d = scene.displacement_summary()
        print(
            f"{name:13s} {statistics.median(rates):7.1f} frames/s (median of {args.runs} x {n}; "
            f"min {min(rates):.1f})  road {d['road_contact_px_per_frame_min']:.1f}-"
            f"{d['road_contact_px_per_frame_max']:.1f} px/frame at contact, "
            f"<= {d['road_bottom_px_per_frame_max']:.1f} at bottom; tyre "
            f"{d['tyre_contact_px_per_frame_min']:.1f}-{d['tyre_contact_px_per_frame_max']:.1f}; "
            f"contact y {d['contact_y_px_min']:.1f}-{d['contact_y_px_max']:.1f} px"
        )
    # The live camera path (render + trigger bookkeeping), on the virtual clock so the
    # figure is the render-limited rate, not the 100 Hz trigger.
    from drivers.camera.sim import SimCamera

    cam = SimCamera(scenario="braking-ramp", realtime=False)
    with cam:
        cam.read_frame(1.0)
        t0 = time.perf_counter()
        for _ in range(args.frames):
            cam.read_frame(1.0)
        rate = args.frames / (time.perf_counter() - t0)
    print(f"SimCamera braking-ramp read_frame: {rate:.1f} frames/s (virtual clock)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Benchmark the USB3 Vision driver against the emulated Flea3 (640x480 Mono8).

Two runs, both through the real driver over pyusb:

1. paced: the emulator's 100 Hz trigger thread, N seconds; prints the sustained frame
   rate, process CPU (process CPU time / wall time, emulator included), the emulator's
   own frame-building CPU (thread CPU time of its trigger thread, measured apart), the
   reader thread's CPU per frame, and trigger-to-delivery latency median/p99;
2. unpaced: trigger and read in one loop as fast as possible, to show the headroom.

The reader's CPU includes the emulator's copy of each transfer into the driver's buffer
(the part a real host controller does by DMA), so it overstates the real driver cost.

    python scripts/bench_u3v.py --seconds 5
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from drivers.camera.u3v import U3VCamera
from drivers.camera.u3v.emulator import EmulatedCamera, EmulatorBackend


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def _camera(emu: EmulatedCamera, args: argparse.Namespace, cache: str) -> U3VCamera:
    cam = U3VCamera(emu.serial, backend=EmulatorBackend(emu), width=args.width,
                    height=args.height, exposure_us=2000.0, cache_dir=cache)
    cam.open()
    return cam


def paced(args: argparse.Namespace, cache: str) -> None:
    emu = EmulatedCamera(queue_frames=8)
    cam = _camera(emu, args, cache)
    read_cpu_ms: list[float] = []
    frames = 0
    try:
        emu.start_trigger(args.fps)
        cam.read_frame(2.0)  # warm up: first frame, first latch
        cpu0, wall0, produce0 = time.process_time(), time.monotonic(), emu.stats.produce_cpu_ns
        received: list[tuple[int, int]] = []
        while time.monotonic() - wall0 < args.seconds:
            c0 = time.thread_time()
            frame = cam.read_frame(1.0)
            read_cpu_ms.append((time.thread_time() - c0) * 1e3)
            received.append((frame.seq, frame.t_host_ns))
            frames += 1
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        produce_s = (emu.stats.produce_cpu_ns - produce0) / 1e9
        # matched afterwards so the bookkeeping does not load the measured loop
        sent = {counter: host for _, counter, _, host in emu.stats.sent}
        latency_ms = [(t - sent[s]) / 1e6 for s, t in received if s in sent]
    finally:
        emu.stop_trigger()
        cam.close()
    c = cam.counters()
    print(f"paced {args.fps:.0f} Hz, {args.width}x{args.height} Mono8, {wall:.1f} s:")
    print(f"  frames/s          {frames / wall:8.1f}   ({frames} frames, "
          f"{frames * args.width * args.height / wall / 1e6:.1f} MB/s)")
    print(f"  process CPU       {100 * cpu / wall:8.1f} % of one core (emulator included)")
    print(f"  emulator build    {100 * produce_s / wall:8.1f} % of one core "
          f"({1e3 * produce_s / max(frames, 1):.3f} ms/frame)")
    print(f"  driver (process - emulator build) {100 * (cpu - produce_s) / wall:5.1f} %")
    print(f"  reader CPU/frame  median {_pct(read_cpu_ms, 50):.3f} ms, "
          f"p99 {_pct(read_cpu_ms, 99):.3f} ms")
    print(f"  trigger->frame    median {_pct(latency_ms, 50):.3f} ms, "
          f"p99 {_pct(latency_ms, 99):.3f} ms")
    print(f"  counters          {c}")


def unpaced(args: argparse.Namespace, cache: str) -> None:
    emu = EmulatedCamera()
    cam = _camera(emu, args, cache)
    read_ms: list[float] = []
    try:
        n = 0
        emu.trigger()
        cam.read_frame(1.0)
        cpu0, wall0, produce0 = time.process_time(), time.monotonic(), emu.stats.produce_cpu_ns
        while time.monotonic() - wall0 < min(args.seconds, 3.0):
            emu.trigger()
            t0 = time.perf_counter()
            cam.read_frame(1.0)
            read_ms.append((time.perf_counter() - t0) * 1e3)
            n += 1
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        produce_s = (emu.stats.produce_cpu_ns - produce0) / 1e9
    finally:
        cam.close()
    print(f"unpaced (trigger+read in one loop), {wall:.1f} s:")
    print(f"  frames/s          {n / wall:8.1f}")
    print(f"  process CPU       {100 * cpu / wall:8.1f} % of one core")
    print(f"  emulator build    {1e3 * produce_s / max(n, 1):8.3f} ms/frame")
    print(f"  read_frame wall   median {_pct(read_ms, 50):.3f} ms, p99 {_pct(read_ms, 99):.3f} ms")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--fps", type=float, default=100.0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    args = p.parse_args()
    print(f"machine: {os.cpu_count()} CPUs (load avg {os.getloadavg()[0]:.2f})")
    with tempfile.TemporaryDirectory() as cache:
        paced(args, cache)
        unpaced(args, cache)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""Benchmark the MCAP Recorder with 640x480 mono8 images (rigd.record.writer).

Two runs per compression (none, lz4), each into a temporary directory on the disk given
by --dir (default: the system temp directory):

1. unpaced: log N frames (plus a /slip and a /camera/frame_info each) as fast as the
   writer takes them: the producer retries when the queue is full, so this measures the
   writer thread's throughput (frames/s, MB/s to disk) and CPU per frame;
2. paced at 100 Hz for --seconds: the daemon's case; prints process CPU (CPU time / wall
   time), drops, the caller's `log_image` time median/p99, and fsyncs.

3. read back: the unpaced file through `open_recording(...).iter()` (images decoded to
   arrays), once indexed (finished file) and once by the salvage scan (as after a crash).

Figures are printed, not asserted (the machine is shared and noisy).

    python scripts/bench_record.py --frames 600 --seconds 5
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.camera.base import Frame
from rigd.measure.types import Reason, SlipSample
from rigd.record.reader import open_recording
from rigd.record.writer import Recorder


def _sample(i: int, t_ns: int) -> SlipSample:
    return SlipSample(i, t_ns, 0.01, 0.02, 1500.0, 1470.0, 400.0, 80, 120, 5, 2.0, 3.0, 0.0,
                      True, Reason.OK)


def _images(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    # random pixels: the worst case for lz4 (incompressible), like sensor noise
    return [rng.integers(0, 256, (480, 640), dtype=np.uint8) for _ in range(n)]


def read_back(path: Path, compression: str) -> None:
    for salvage in (False, True):
        recording = open_recording(path, salvage=salvage)
        t0 = time.perf_counter()
        n = sum(1 for _ in recording.iter(["/camera/image"]))
        wall = time.perf_counter() - t0
        kind = "salvage scan" if salvage else "indexed"
        print(f"read    {compression:4s}: {n / wall:7.1f} frames/s ({kind}, images decoded)")


def unpaced(directory: Path, compression: str, n_frames: int) -> None:
    images = _images(8)
    rec = Recorder(directory, compression=compression, queue_depth=256, rotate_bytes=None,
                   rotate_s=None).start()
    cpu0, t0 = time.process_time(), time.perf_counter()
    retries = 0
    for i in range(n_frames):
        t = time.monotonic_ns()
        frame = Frame(i, t, t, images[i % len(images)])
        while not rec.log("/camera/image", frame, t, t):
            retries += 1  # queue full: wait for the writer (this run measures the writer)
            time.sleep(0.0005)
        rec.log("/camera/frame_info", {"seq": i, "t_device_ns": t, "t_host_ns": t, "status": 0},
                t)
        rec.log("/slip", _sample(i, t), t)
    rec.close(timeout_s=120)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    stats = rec.stats()
    mb = stats.bytes_written / 1e6
    print(f"unpaced {compression:4s}: {n_frames / wall:7.1f} frames/s, {mb / wall:6.1f} MB/s, "
          f"CPU {cpu / n_frames * 1e3:5.2f} ms/frame ({100 * cpu / wall:4.0f}% of a core), "
          f"{mb:.0f} MB in {stats.files} file(s), dropped {stats.dropped - retries}, "
          f"errors {stats.errors}")
    read_back(rec.paths[0], compression)


def paced(directory: Path, compression: str, seconds: float) -> None:
    images = _images(8)
    rec = Recorder(directory, compression=compression, rotate_bytes=None, rotate_s=None).start()
    period_s = 0.01
    n = int(seconds / period_s)
    call_ns = np.empty(n)
    cpu0, t0 = time.process_time(), time.perf_counter()
    next_s = time.monotonic()
    for i in range(n):
        t = time.monotonic_ns()
        frame = Frame(i, t, t, images[i % len(images)])
        c0 = time.perf_counter_ns()
        rec.log_image(frame)
        rec.log("/slip", _sample(i, t), t)
        call_ns[i] = time.perf_counter_ns() - c0
        next_s += period_s
        time.sleep(max(0.0, next_s - time.monotonic()))
    rec.close(timeout_s=120)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    stats = rec.stats()
    print(f"paced   {compression:4s}: {n / wall:6.1f} Hz for {wall:.1f} s, CPU "
          f"{100 * cpu / wall:4.1f}% of a core, {stats.bytes_written / 1e6 / wall:5.1f} MB/s, "
          f"dropped {stats.dropped}, fsyncs {stats.syncs}, log_image+log median "
          f"{np.median(call_ns) / 1e3:.0f} us p99 {np.percentile(call_ns, 99) / 1e3:.0f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=600, help="frames of the unpaced run")
    parser.add_argument("--seconds", type=float, default=5.0, help="length of the paced run")
    parser.add_argument("--dir", type=Path, default=None, help="where to write (temp dir)")
    args = parser.parse_args()
    for compression in ("none", "lz4"):
        with tempfile.TemporaryDirectory(dir=args.dir) as d:
            unpaced(Path(d), compression, args.frames)
        with tempfile.TemporaryDirectory(dir=args.dir) as d:
            paced(Path(d), compression, args.seconds)


if __name__ == "__main__":
    main()

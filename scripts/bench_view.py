"""Cost of the live view on the measurement thread: median µs per call.

    python scripts/bench_view.py [--frames 30] [--calls 2000]

Renders a few simulated frames, measures them once to get real samples and Figure-3 pairs,
then times, into a .rrd file sink in a temporary directory:
  - `log_sample` without an image (what every 100 Hz sample costs),
  - a sensor message (`log_wft`),
  - `log_frame` of one 640x480 image with its overlay, raw and JPEG-compressed,
  - `log_sample` with an image at the default decimation (every 5th frame), amortised,
  - `LiveViewPublisher.publish` (what the daemon's ordered stage pays: a queue put).
Figures only, nothing asserted: the machine is shared.
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from drivers.camera.base import Frame
from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from rigd.measure.estimator import PairDebug, SlipEstimator
from rigd.measure.types import SlipSample
from rigd.runtime.pipeline import EventKind, Output
from rigd.view import DEFAULT_EVERY_N, LiveView, LiveViewPublisher


def _median_us(fn: Callable[[int], object], calls: int) -> float:
    times = []
    for i in range(calls):
        t0 = time.perf_counter_ns()
        fn(i)
        times.append(time.perf_counter_ns() - t0)
    return statistics.median(times) / 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="simulated frames to measure")
    ap.add_argument("--calls", type=int, default=2000, help="timed calls per figure")
    args = ap.parse_args()

    scene = Scene(get_scenario("braking-ramp", duration_s=args.frames / 100.0))
    est = SlipEstimator()
    images, samples, pairs = [], [], []
    for i in range(scene.n_frames):
        img = scene.render(i)
        s: SlipSample = est.update(est.extract(img), int(scene.time_s(i) * 1e9), i)
        images.append(img)
        samples.append(s)
        pairs.append(est.last_debug if est.last_debug and est.last_debug.frame1 == i else None)
    with_pair = [i for i, p in enumerate(pairs) if p is not None]
    n_matches = [len(p.matches) for p in pairs if p is not None]
    print(f"{len(images)} frames {images[0].shape[1]}x{images[0].shape[0]}, "
          f"{len(with_pair)} with a pair, median {statistics.median(n_matches or [0]):.0f} "
          "matches")

    def pick(i: int) -> tuple[SlipSample, PairDebug | None, int]:
        k = with_pair[i % len(with_pair)] if with_pair else i % len(images)
        return samples[k], pairs[k], k

    with tempfile.TemporaryDirectory() as tmp:
        rows: list[tuple[str, float]] = []
        for label, every_n, jpeg in (("raw", 1, None), ("jpeg q75", 1, 75)):
            view = LiveView.from_option(str(Path(tmp) / f"bench-{every_n}-{jpeg}.rrd"),
                                        "rigd-bench", every_n=every_n, jpeg_quality=jpeg)

            def frame(i: int, view: LiveView = view) -> None:
                _, p, k = pick(i)
                view.log_frame((i + 1) * 10_000_000, images[k], p, i)

            rows.append((f"log_frame, image + overlay ({label})",
                         _median_us(frame, min(args.calls, 300))))
            view.close()
        view = LiveView.from_option(str(Path(tmp) / "bench.rrd"), "rigd-bench")

        def sample(i: int) -> None:
            s, _, _ = pick(i)
            view.log_sample(s)

        def wft(i: int) -> None:
            view.log_wft({"t_ns": i * 1_000_000, "fx_n": -1000.0 - i, "fy_n": 3.0,
                          "fz_n": 3500.0})

        def decimated(i: int) -> None:
            s, p, k = pick(i)
            view.log_sample(s, p, images[k])

        pub = LiveViewPublisher(LiveView.from_option(str(Path(tmp) / "pub.rrd"), "rigd-bench"),
                                queue_depth=256)

        def publish(i: int) -> None:
            s, _, k = pick(i)
            pub.publish(Output(i, s, Frame(i, s.t_ns, s.t_ns, images[k]), EventKind.FRAME,
                               None, True))

        rows.append(("LiveViewPublisher.publish (caller's cost, queued)",
                     _median_us(publish, args.calls)))
        pub.close()
        rows.append((f"  publisher thread: {pub.view.counters.images_logged} images, "
                     f"{pub.dropped} items dropped (queue full)", math.nan))
        rows.append(("log_sample, scalars only", _median_us(sample, args.calls)))
        rows.append(("log_wft (3 scalars)", _median_us(wft, args.calls)))
        t0 = time.perf_counter_ns()
        n = min(args.calls, 500)
        for i in range(n):
            decimated(i)
        rows.append((f"log_sample + image every {DEFAULT_EVERY_N} (mean, amortised)",
                     (time.perf_counter_ns() - t0) / n / 1e3))
        t0 = time.perf_counter_ns()
        view.close()
        rows.append(("close (flush to file)", (time.perf_counter_ns() - t0) / 1e3))
        for name, us in rows:
            print(f"{name:<60s} {us:10.1f} µs" if math.isfinite(us) else name)
        print(f"errors: {view.counters.errors}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

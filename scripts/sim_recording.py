"""A rigd recording of a simulated run, offline (every frame measured, nothing dropped).

    python scripts/sim_recording.py -o DIR [--scenario braking-ramp] [--duration 3]
                                    [--reference-delay-ms 30] [--camera estimator|truth]

Frames are rendered by drivers.sim and measured by SlipEstimator (``--camera estimator``),
or the camera slip is the scene's truth at the later frame of each pair (where the
estimator carries its interval-mean slip) plus Gaussian noise (``--camera truth``, for
checking the report's lag estimate against a known answer). The reference sensors are
synthesised from the scene's truth: /wft (Fx, Fz, wheel angle) at 200 Hz, /laser (R_e,
mount offset 0) at 100 Hz, /gps at 20 Hz, and /slip/reference (eq. 1: slip, omega, R_e,
V) at 200 Hz delayed by ``--reference-delay-ms`` (what the WFT low-pass and the GPS
latency do on the rig). /diagnostics carries the measured per-frame processing time and
a once-a-second summary.
Written with the project's Recorder; prints the file's path.

Unlike `rigd run` on the simulated rig this never drops a frame on a slow machine, so the
figures show the measurement, not the machine's load.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from drivers.camera.base import Frame
from drivers.sim.scenarios import SCENARIOS, get_scenario
from drivers.sim.scene import Scene
from rigd.measure.estimator import SlipEstimator
from rigd.measure.types import Reason, SlipSample
from rigd.record.writer import Recorder

T0_NS = 1_000_000_000_000  # an arbitrary monotonic start (the rig's clock is not epoch)
WFT_HZ = 200.0
LASER_HZ = 100.0
GPS_HZ = 20.0


def _truth_sample(scene: Scene, i: int, t_ns: int, dt_s: float, rng: np.random.Generator,
                  noise: float) -> SlipSample:
    at = scene.truth_at(scene.time_s(i), i)
    return SlipSample(
        frame=i, t_ns=t_ns, dt_s=dt_s, slip=at.slip + noise * float(rng.standard_normal()),
        v_tyre_px_s=at.v_tyre_contact_px_s, v_road_px_s=at.v_road_contact_px_s,
        contact_y_px=at.contact_y_px, n_tyre=50, n_road=80, n_outlier=5,
        road_fit_rms_px_s=1.0, tyre_fit_rms_px_s=1.0, tyre_gradient_px_s_per_px=0.0,
        valid=True, reason=Reason.OK)


def build(out_dir: Path, scenario: str = "braking-ramp", duration_s: float = 3.0, *,
          reference_delay_s: float = 0.030, camera: str = "estimator",
          images: str = "all", noise: float = 0.005, seed: int = 0) -> Path:
    """Write the recording into `out_dir`; `images`: "all", "middle" (8 frames around the
    middle, enough for Figure 3) or "none". Returns the .mcap path."""
    if camera not in ("estimator", "truth"):
        raise ValueError(f"camera must be 'estimator' or 'truth', got {camera!r}")
    scene = Scene(get_scenario(scenario, duration_s=duration_s))
    n = scene.n_frames
    mid = n // 2
    rng = np.random.default_rng(seed)
    est = SlipEstimator()
    rec = Recorder(out_dir, prefix=f"sim-{scenario}", config={"measure": {}},
                   queue_depth=100_000, max_queued_images=n + 1).start()

    def ns(t_s: float) -> int:
        return T0_NS + round(t_s * 1e9)

    last_health_s = -1.0
    latencies: list[float] = []
    for i in range(n):
        t_s = scene.time_s(i)
        t_ns = ns(t_s)
        need_image = camera == "estimator" or images == "all" or (
            images == "middle" and mid - 6 < i <= mid + 1)
        t_start = time.perf_counter()
        image = scene.render(i) if need_image else None
        if image is not None and (images == "all" or mid - 6 < i <= mid + 1):
            rec.log_image(Frame(i, t_ns, t_ns + 2_000_000, image))
        else:  # the frame arrived; its image was not kept (like recording.image_every_n)
            rec.log("/camera/frame_info", {"seq": i, "t_device_ns": t_ns,
                                           "t_host_ns": t_ns + 2_000_000, "status": 0,
                                           "status_name": "OK", "width_px": 0, "height_px": 0,
                                           "image_logged": False}, t_ns + 2_000_000, t_ns)
        t_meas = time.perf_counter()
        if camera == "estimator":
            assert image is not None
            sample = est.update(est.extract(image), t_ns, i)
        else:
            dt_s = t_s - scene.time_s(i - 1) if i > 0 else 0.0
            sample = (_truth_sample(scene, i, t_ns, dt_s, rng, noise) if i > 0 else
                      est.invalid(t_ns, i, Reason.STARTING))
        ms = (time.perf_counter() - t_meas) * 1e3
        latencies.append(ms)
        rec.log("/slip", sample, t_ns + round(ms * 1e6), t_ns)
        rec.log("/diagnostics", {"t_ns": t_ns + round(ms * 1e6),
                                 "stage_ms": {"update": ms,
                                              "render": (t_meas - t_start) * 1e3},
                                 "frame_to_can_latency_ms": ms}, t_ns + round(ms * 1e6))
        if t_s - last_health_s >= 1.0:
            last_health_s = t_s
            recent = latencies[-100:]
            rec.log("/diagnostics", {"t_ns": t_ns, "fps": scene.fps,
                                     "drops": {"queue": 0, "seq_gaps": 0},
                                     "frame_to_can_latency_ms": float(np.percentile(recent, 99))},
                    t_ns)
    end_s = scene.time_s(n - 1)
    for k in range(int(end_s * WFT_HZ) + 1):
        t_s = k / WFT_HZ
        tr = scene.truth_at(t_s)
        rec.log("/wft", {"t_ns": ns(t_s), "fx_n": tr.fx_N, "fy_n": 0.0, "fz_n": tr.fz_N,
                         "mx_nm": 0.0, "my_nm": 0.0, "mz_nm": 0.0,
                         "wheel_angle_rad": math.remainder(tr.theta_rad, 2 * math.pi),
                         "omega_rad_s": tr.omega_rad_s, "valid": True}, ns(t_s))
        late = scene.truth_at(max(0.0, t_s - reference_delay_s))
        rec.log("/slip/reference", {"t_ns": ns(t_s), "slip": late.slip,
                                    "omega_rad_s": late.omega_rad_s,
                                    "r_e_m": late.wheel_centre_height_m,
                                    "speed_m_s": late.vehicle_speed_m_s,
                                    "valid": t_s >= reference_delay_s}, ns(t_s))
    for k in range(int(end_s * LASER_HZ) + 1):
        t_s = k / LASER_HZ
        tr = scene.truth_at(t_s)
        rec.log("/laser", {"t_ns": ns(t_s), "distance_m": tr.wheel_centre_height_m,
                           "valid": True}, ns(t_s))
    for k in range(int(end_s * GPS_HZ) + 1):
        t_s = k / GPS_HZ
        tr = scene.truth_at(t_s)
        rec.log("/gps", {"t_ns": ns(t_s), "speed_m_s": tr.vehicle_speed_m_s,
                         "fix_quality": 4, "valid": True}, ns(t_s))
    if not rec.close():
        raise RuntimeError(f"{out_dir}: the recorder did not finish")
    stats = rec.stats()
    if stats.dropped:
        raise RuntimeError(f"{out_dir}: the recorder dropped {stats.dropped} messages")
    return rec.paths[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", type=Path, required=True, help="directory to write")
    ap.add_argument("--scenario", choices=SCENARIOS, default="braking-ramp")
    ap.add_argument("--duration", type=float, default=3.0, help="seconds (default 3)")
    ap.add_argument("--reference-delay-ms", type=float, default=30.0,
                    help="delay of the traditional slip (default 30 ms)")
    ap.add_argument("--camera", choices=("estimator", "truth"), default="estimator")
    ap.add_argument("--images", choices=("all", "middle", "none"), default="all")
    args = ap.parse_args()
    path = build(args.output, args.scenario, args.duration,
                 reference_delay_s=args.reference_delay_ms * 1e-3, camera=args.camera,
                 images=args.images)
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

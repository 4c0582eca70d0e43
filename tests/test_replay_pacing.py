"""Paced replay (`rigd replay` without --fast) against wild recorded times: a message whose
log time is days away from the frames is skipped, not waited for; a frame that far away is
replayed after a bounded stall; real stalls, with sensors running, keep their recorded time.

Each replay is read with a deadline, so a replay that would wait for days fails instead of
hanging the suite."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.camera.base import Frame
from drivers.camera.errors import CameraTimeout, EndOfStream
from rigd.record.writer import Recorder
from rigd.runtime.replay import ReplayCamera

T0_NS = 2 * 10**15  # room for a message 11.6 days (1e15 ns) before the frames
FRAME_NS = 10_000_000  # 100 Hz
WILD_NS = 10**15  # 11.6 days
DEADLINE_S = 20.0


def _gps(t_ns: int, seq: int) -> dict[str, Any]:
    return {"t_ns": t_ns, "speed_m_s": 5.0, "fix_quality": 4, "valid": True, "source": 1,
            "seq": seq}


def _recording(directory: Path, frames_ns: list[int], gps_ns: list[int],
               image: Any = None) -> Path:
    """Frames (tiny images unless `image`) and /gps messages logged at the given times."""
    img = np.zeros((8, 8), np.uint8) if image is None else image
    rec = Recorder(directory, prefix="paced", max_queued_images=len(frames_ns) + 1,
                   queue_depth=10_000).start()
    for seq, t_ns in enumerate(frames_ns):
        rec.log_image(Frame(seq, t_ns, t_ns, img))
    for seq, t_ns in enumerate(gps_ns):
        rec.log("/gps", _gps(t_ns, seq), t_ns)
    assert rec.close()
    return rec.paths[0]


@dataclass
class Replayed:
    frames: list[int] = field(default_factory=list)
    gps_seqs: list[int] = field(default_factory=list)
    stalls: int = 0
    ended: bool = False  # EndOfStream before the deadline
    seconds: float = 0.0


def _replay(path: Path, **kw: Any) -> tuple[Replayed, ReplayCamera]:
    """Read the recording paced, as the pipeline does (0.1 s stall timeout), for at most
    `DEADLINE_S`."""
    out = Replayed()

    def on_message(topic: str, log_ns: int, pub_ns: int, obj: Any) -> None:
        out.gps_seqs.append(obj["seq"])

    cam = ReplayCamera(path, on_message=on_message, **kw)
    cam.open()
    start = time.monotonic()
    while time.monotonic() - start < DEADLINE_S:
        try:
            out.frames.append(cam.read_frame(0.1).seq)
        except CameraTimeout:
            out.stalls += 1
        except EndOfStream:
            out.ended = True
            break
    out.seconds = time.monotonic() - start
    cam.close()
    return out, cam


def _frames(n: int, start_ns: int = T0_NS) -> list[int]:
    return [start_ns + i * FRAME_NS for i in range(n)]


def test_a_sensor_message_days_after_the_last_frame_is_skipped_not_waited_for(
        tmp_path: Path) -> None:
    """Fuzzed: 30 frames and one /gps message logged 11.6 days after them; the paced
    replay waited for it (it never finished)."""
    frames = _frames(30)
    gps = [*frames[::5], frames[-1] + WILD_NS]
    got, cam = _replay(_recording(tmp_path, frames, gps))
    assert got.ended and got.frames == list(range(30))
    assert got.gps_seqs == list(range(6))  # all but the wild one
    assert cam.skipped_unframed == 1 and cam.gaps_shortened == 0
    assert got.stalls == 0 and got.seconds < 2.0  # the frames' 0.29 s, no stall made up
    fast, cam = _replay(_recording(tmp_path / "again", frames, gps), fast=True)
    assert fast.gps_seqs == list(range(6)) and cam.skipped_unframed == 1  # the same ones


def test_a_sensor_message_days_before_the_first_frame_is_skipped(tmp_path: Path) -> None:
    """The clock starts at the first replayed message: one logged 11.6 days early made
    every frame wait that long."""
    frames = _frames(30)
    gps = [frames[0] - WILD_NS, *frames[::5]]
    got, cam = _replay(_recording(tmp_path, frames, gps))
    assert got.ended and got.frames == list(range(30))
    assert got.gps_seqs == list(range(1, 7))
    assert cam.skipped_unframed == 1
    assert got.stalls == 0 and got.seconds < 2.0


def test_a_frame_days_late_comes_after_a_bounded_stall(tmp_path: Path) -> None:
    """A frame is never skipped: one logged 11.6 days after the others is replayed after
    a stall of `max_gap_s`, not of 11.6 days."""
    frames = [*_frames(29), T0_NS + 28 * FRAME_NS + WILD_NS]
    got, cam = _replay(_recording(tmp_path, frames, []), max_gap_s=0.5)
    assert got.ended and got.frames == list(range(30))
    assert cam.gaps_shortened == 1 and cam.skipped_unframed == 0
    assert 3 <= got.stalls <= 6  # the 0.5 s stall, in 0.1 s reads
    assert 0.7 < got.seconds < 3.0


def test_a_camera_stall_with_sensors_running_keeps_its_recorded_time(tmp_path: Path) -> None:
    """Frames stop for 1.5 s while GPS goes on at 20 Hz: no silence, so nothing is skipped
    or shortened, even with a `max_gap_s` shorter than the stall; the stall lasts as
    recorded, and it is a stall: each 0.1 s read times out, the GPS messages coming in
    meanwhile notwithstanding (they had kept one read waiting the whole 1.5 s)."""
    frames = [*_frames(10), *_frames(10, T0_NS + 9 * FRAME_NS + 1_500_000_000)]
    gps = list(range(T0_NS, frames[-1], 50_000_000))
    got, cam = _replay(_recording(tmp_path, frames, gps), max_gap_s=0.5)
    assert got.ended and got.frames == list(range(20))
    assert got.gps_seqs == list(range(len(gps)))
    assert cam.skipped_unframed == 0 and cam.gaps_shortened == 0
    assert 1.5 < got.seconds < 3.0  # the recorded 1.5 s stall, not 0.5 s
    assert 12 <= got.stalls <= 15  # 1.5 s in 0.1 s reads (one each side may be cut short)


def test_rigd_replay_paced_of_a_wild_gps_timestamp_finishes(tmp_path: Path) -> None:
    """The command as fuzzed, in a process of its own with a timeout: exit 0, every frame
    measured, the wild message counted."""
    from drivers.sim.scenarios import get_scenario
    from drivers.sim.scene import Scene

    scene = Scene(get_scenario("constant", duration_s=0.4))
    frames = _frames(30)
    rec = Recorder(tmp_path / "rec", prefix="wild", max_queued_images=31).start()
    for seq, t_ns in enumerate(frames):
        rec.log_image(Frame(seq, t_ns, t_ns, scene.render(seq)))
    for seq, t_ns in enumerate([*frames[::5], frames[-1] + WILD_NS]):
        rec.log("/gps", _gps(t_ns, seq), t_ns)
    assert rec.close()
    # (a first start on a machine compiles the measurement's kernels: up to ~70 s)
    res = subprocess.run(
        [sys.executable, "-c", "import sys; from rigd.cli import main; sys.exit(main())",
         "replay", str(rec.paths[0]), "-o", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=240, check=False, env=dict(os.environ))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "replayed 30 frames and 6 sensor readings" in res.stdout
    assert "1 sensor messages recorded more than 5 s from every frame skipped" in res.stdout

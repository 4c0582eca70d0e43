"""configs/sim-u3v.toml: the daemon's loader accepts it and it opens the u3v driver."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.camera import FrameStatus, open_camera
from drivers.camera.u3v import U3VCamera

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "sim-u3v.toml"


def test_sim_u3v_config_streams_through_the_emulated_usb_camera(tmp_path: Path) -> None:
    from rigd.config import load_config

    cfg = load_config(CONFIG)
    assert cfg.camera.backend == "u3v"
    cam = open_camera(cfg.camera.backend, **cfg.camera.options, cache_dir=tmp_path)
    assert isinstance(cam, U3VCamera) and cam.emulator is not None
    with cam:
        frames = [cam.read_frame(2.0) for _ in range(3)]
        assert cam.applied["Width"] == 640 and cam.applied["TriggerSource"] == "Line0"
    assert all(f.status is FrameStatus.OK and f.image.shape == (480, 640) for f in frames)
    assert [f.seq for f in frames] == sorted({f.seq for f in frames})
    assert np.array_equal(frames[-1].image, cam.emulator.source(frames[-1].seq - 1, 480, 640))


def test_rigd_run_on_sim_u3v_records_frames_with_device_times_and_sequence(
        tmp_path: Path) -> None:
    """`rigd run --config configs/sim-u3v.toml`: the camera is reached through the real
    driver over the emulated USB device; its frames reach the estimator (slip samples) and
    the recording, with the device's sequence numbers and trigger-spaced timestamps."""
    from rigd.cli import main
    from rigd.record.reader import open_recording

    status = main(["run", "--config", str(CONFIG), "--duration", "2.5", "--record-dir",
                   str(tmp_path / "rec")])
    assert status == 0
    (path,) = sorted((tmp_path / "rec").glob("*.mcap"))
    rec = open_recording(path)
    infos = [obj for topic, _, _, obj in rec.iter(["/camera/frame_info"])]
    slips = [obj for topic, _, _, obj in rec.iter(["/slip"])]
    assert len(infos) > 50 and len(slips) > 10  # frames reached the estimator
    seqs = [int(i["seq"]) for i in infos]
    assert seqs == sorted(set(seqs))  # increasing, never repeated
    # Device timestamps are mapped onto the host clock (offset and drift fitted from the
    # camera's timestamp latches): they run with the host receive times, a few ms ahead.
    t_dev = np.array([int(i["t_device_ns"]) for i in infos], dtype=np.float64)
    t_host = np.array([int(i["t_host_ns"]) for i in infos], dtype=np.float64)
    lead_ms = (t_host - t_dev) / 1e6
    # A refit of the clock map can step the mapped time by up to half a latch's round
    # trip, which a loaded machine makes longer than a frame period: rare, not never.
    assert np.mean(np.diff(t_dev) > 0) >= 0.97
    # Render, transfer and the GIL put the host a few ms behind the device. The latches
    # alone can put exposures after their frames' arrival on a loaded machine (a CI run
    # saw 6.5 ms, median, between two refits); the frames' own arrival bounds the map, so
    # no frame is received before its exposure.
    assert lead_ms.min() >= 0.0 and np.median(lead_ms) < 50.0
    assert np.percentile(np.abs(lead_ms - np.median(lead_ms)), 90) < 30.0
    span = (t_dev[-1] - t_dev[0]) / (t_host[-1] - t_host[0])
    assert span == pytest.approx(1.0, abs=0.02)
    assert all(int(s["frame"]) in set(seqs) for s in slips)

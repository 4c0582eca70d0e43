"""configs/sim-u3v.toml: the daemon's loader accepts it and it opens the u3v driver."""

from __future__ import annotations

from pathlib import Path

import numpy as np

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

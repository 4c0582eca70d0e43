"""The live view writes a valid rerun recording from its own thread."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.camera.base import Frame
from rigd.errors import ConfigError
from rigd.measure.types import Reason, SlipSample
from rigd.runtime.health import StageTimes
from rigd.runtime.pipeline import EventKind, Output
from rigd.runtime.view import LiveView

RERUN = shutil.which("rerun") or str(Path(__file__).resolve().parents[1] / ".venv/bin/rerun")


def _out(i: int, valid: bool) -> Output:
    img = np.full((48, 64), i % 256, np.uint8)
    frame = Frame(i, i * 10_000_000, i * 10_000_000, img)
    sample = SlipSample(i, i * 10_000_000, 0.01, -0.1 if valid else float("nan"), 0, 0, 24.0,
                        10, 10, 0, 0, 0, 0, valid, Reason.OK if valid else Reason.STARTING)
    return Output(i, sample, frame, EventKind.FRAME, StageTimes(1, 2, 3, 4, 5, 6.0), True)


def test_save_mode_writes_a_recording_rerun_accepts(tmp_path: Path) -> None:
    path = tmp_path / "live.rrd"
    view = LiveView("save", every_n=2, file=str(path))
    for i in range(10):
        view.publish(_out(i, valid=i > 0))
        time.sleep(0.01)  # the view's queue keeps 2: give its thread time, as frames would
    view.close()
    assert view.errors == 0
    assert view.shown + view.dropped == 10
    assert path.stat().st_size > 0
    if not Path(RERUN).exists():
        pytest.skip("rerun CLI not installed")
    res = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True,
                         timeout=60, check=False)
    assert res.returncode == 0, res.stderr


def test_save_mode_needs_a_file() -> None:
    with pytest.raises(ConfigError) as info:
        LiveView("save", file="")
    assert info.value.key == "view.file"

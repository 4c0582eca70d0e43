"""Numbers on the command line: out of range is a usage error (exit 2) naming the option,
never a traceback or a run that measures nothing and reports success."""

from __future__ import annotations

import pytest

from drivers.camera.errors import CameraError
from drivers.camera.file import FileCamera
from drivers.camera.sim import SimCamera
from rigd.cli import main


@pytest.mark.parametrize("argv", [
    # recorded failures: "sustained 1521.1 fps >= 99 OK" and exit 0
    ["bench", "--duration", "0"], ["bench", "--duration", "-1"],
    ["bench", "--workers", "0"],
    # recorded failures: IndexError, StatisticsError, ValueError tracebacks
    ["bench-measure", "--frames", "0"], ["bench-measure", "--repeat", "0"],
    ["bench-measure", "--workers", "0"], ["bench-measure", "--scenario", "nope"],
    ["run", "--duration", "nan"], ["run", "--duration", "0"],
    # recorded failure: 50 million frames rendered to disk
    ["simulate", "-o", "unused", "--fps", "1e9"],
    ["analyze", "unused", "-o", "unused.csv", "--fps", "nan"],  # a traceback
    ["analyze", "unused", "-o", "unused.csv", "--fps", "-5"],  # "0 valid", exit 0
    ["devices", "--can-timeout", "nan"],
])
def test_an_out_of_range_number_is_a_usage_error_naming_the_option(
        argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    option = next(a for a in argv if a.startswith("--"))
    assert f"argument {option}" in capsys.readouterr().err


def test_bench_measure_names_an_unknown_tracker(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench-measure", "--trackers", "lk,foo"]) == 2
    assert "--trackers" in capsys.readouterr().err


@pytest.mark.parametrize("fps", [0.0, 1e9, "100", float("nan")])
def test_a_camera_refuses_a_frame_rate_it_cannot_run(fps: object) -> None:
    """Recorded failure: `[camera.options] fps = 1e9` ran 40 s of 15 million overruns
    and no frame, and exited 0; fps = "100" failed a comparison inside the driver."""
    with pytest.raises(CameraError, match="fps must be a number"):
        SimCamera(fps=fps)  # type: ignore[arg-type]
    with pytest.raises(CameraError, match="fps must be a number"):
        FileCamera("unused", fps=fps)  # type: ignore[arg-type]

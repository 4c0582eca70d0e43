"""`rigd simulate` end to end on a short scenario."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from drivers.sim.truth import read_truth
from rigd.cli import main as rigd_main


def test_simulate_writes_video_truth_scene_and_boards(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "scene"
    rc = rigd_main(["simulate", "-o", str(out), "--scenario", "lockup", "--duration", "0.08",
                    "--checkerboards", "2", "--seed", "4"])
    assert rc == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("lockup: 8 frames 640x480") and "px/frame" in line
    cap = cv2.VideoCapture(str(out / "video.avi"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 8
    rows = read_truth(out / "truth.csv")
    assert len(rows) == 8 and rows[0].slip == pytest.approx(-0.05)
    meta = json.loads((out / "scene.json").read_text())
    assert meta["config"]["seed"] == 4 and meta["config"]["name"] == "lockup"
    assert len(meta["camera_matrix"]) == 3
    boards = sorted((out / "checkerboards").glob("*.png"))
    assert len(boards) == 2
    assert cv2.findChessboardCorners(cv2.imread(str(boards[0]), cv2.IMREAD_GRAYSCALE),
                                     (9, 6))[0]


def test_simulate_size_fps_and_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "small"
    assert rigd_main(["simulate", "-o", str(out), "--scenario", "constant", "--duration", "0.1",
                      "--fps", "50", "--size", "320x240", "--codec", "png"]) == 0
    frames = sorted((out / "frames").glob("*.png"))
    assert len(frames) == 5
    assert cv2.imread(str(frames[0]), cv2.IMREAD_GRAYSCALE).shape == (240, 320)
    rows = read_truth(out / "truth.csv")
    assert rows[1].t_s == pytest.approx(0.02)
    assert "320x240 @ 50 Hz" in capsys.readouterr().out


@pytest.mark.parametrize("args", [["--duration", "0"], ["--size", "big"],
                                  ["--scenario", "nope"], ["--fps", "-1"]])
def test_simulate_bad_arguments_exit_2(tmp_path: Path, args: list[str]) -> None:
    # (argparse's own rejections of choices and types too: main returns their status)
    assert rigd_main(["simulate", "-o", str(tmp_path / "x"), *args]) == 2


def test_distorted_scenario_writes_its_checkerboards_by_default(tmp_path: Path) -> None:
    out = tmp_path / "d"
    assert rigd_main(["simulate", "-o", str(out), "--scenario", "distorted",
                      "--duration", "0.02"]) == 0
    boards = sorted((out / "checkerboards").glob("*.png"))
    assert len(boards) == 15
    assert rigd_main(["calibrate", str(out / "checkerboards"), "--board", "9x6", "--square",
                      "0.03", "-o", str(out / "cal.json")]) == 0
    meta = json.loads((out / "scene.json").read_text())
    fx = json.loads((out / "cal.json").read_text())["camera_matrix"][0][0]
    assert fx == pytest.approx(meta["camera_matrix"][0][0], rel=0.01)

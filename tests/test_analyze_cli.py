"""`rigd analyze` end to end: bad inputs exit 2 naming the file; a simulated video works."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from rigd.analysis import CSV_COLUMNS
from rigd.cli import main

REQUIRED = ["frame", "t_s", "slip", "v_tyre_px_s", "v_road_px_s", "contact_y_px", "n_tyre",
            "n_road", "n_outlier", "valid", "reason"]


def test_csv_starts_with_the_required_columns() -> None:
    assert list(CSV_COLUMNS[: len(REQUIRED)]) == REQUIRED


def test_missing_input_exits_2_naming_the_file(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nothing.avi"
    assert main(["analyze", str(missing), "-o", str(tmp_path / "o.csv")]) == 2
    assert str(missing) in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"", b"\x00garbage, not a video\xff" * 50])
def test_empty_or_corrupt_video_exits_2(tmp_path: Path, content: bytes,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.avi"
    bad.write_bytes(content)
    assert main(["analyze", str(bad), "-o", str(tmp_path / "o.csv")]) == 2
    assert str(bad) in capsys.readouterr().err
    assert not (tmp_path / "o.csv").exists()


def test_folder_without_images_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "notes.txt").write_text("no images here")
    assert main(["analyze", str(tmp_path), "-o", str(tmp_path / "o.csv")]) == 2
    assert str(tmp_path) in capsys.readouterr().err


def test_broken_config_names_file_and_key(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0000.png"), np.zeros((48, 64), np.uint8))
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[measure]\ncontact_gain = 'fast'\n")
    assert main(["analyze", str(folder), "-o", str(tmp_path / "o.csv"), "--config",
                 str(cfg)]) == 2
    err = capsys.readouterr().err
    assert str(cfg) in err and "measure.contact_gain" in err


@pytest.mark.parametrize("extra", [
    ["-o", "/proc/rigd-nowhere/a.csv"], ["-o", "{tmp}"],
    ["-o", "{tmp}/o.csv", "--plot", "/proc/rigd-nowhere/p.png"],
    ["-o", "{tmp}/o.csv", "--truth", "{tmp}/missing.csv"],
    ["-o", "{tmp}/o.csv", "--truth", "{tmp}/bad.csv"],
    ["-o", "{tmp}/o.csv", "--truth", "{tmp}/binary.csv"],
], ids=["output-folder-not-makeable", "output-a-folder", "plot-folder-not-makeable",
        "truth-missing", "truth-without-its-columns", "truth-binary"])
def test_bad_outputs_and_truth_files_exit_2_naming_them(
        tmp_path: Path, extra: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    """Recorded failures: tracebacks (FileNotFoundError from mkdir, UnicodeDecodeError of
    a binary truth file) or silence (a missing --truth ignored). Checked before the
    analysis runs."""
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0000.png"), np.zeros((48, 64), np.uint8))
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    (tmp_path / "binary.csv").write_bytes(bytes(range(256)) * 4)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in extra]
    assert main(["analyze", str(folder), *argv]) == 2
    err = capsys.readouterr().err
    named = argv[-1]
    assert named in err and "Traceback" not in err


def test_a_calibration_for_another_image_size_exits_2(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """A lens calibrated at 128 x 96 px applied to 64 x 48 frames would undistort them
    wrongly and measure a wrong slip flagged valid (recorded failure: a 640 x 480 video
    with a calibration scaled for 1280 x 960 gave 97 % valid, 1.2 points RMS off)."""
    from rigd.measure.undistort import Calibration

    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:04d}.png"), np.zeros((48, 64), np.uint8))
    cal = tmp_path / "cal.json"
    k = np.array([[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]])
    Calibration(k, np.zeros(5), (128, 96), 0.1).save(cal)
    assert main(["analyze", str(folder), "-o", str(tmp_path / "o.csv"), "--calibration",
                 str(cal)]) == 2
    err = capsys.readouterr().err
    assert "64x48" in err and "128x96" in err


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "-o", str(out), "--scenario", "braking-ramp", "--duration", "1.2",
                 "--codec", "png"]) == 0
    return out


def test_analyze_simulated_scene(simulated: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    frames = simulated / "frames" if (simulated / "frames").is_dir() else simulated
    out = tmp_path / "slip.csv"
    plot = tmp_path / "slip.png"
    assert main(["analyze", str(frames), "-o", str(out), "--plot", str(plot), "--truth",
                 str(simulated / "truth.csv")]) == 0
    printed = capsys.readouterr().out
    assert "vs truth RMS" in printed
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    with (simulated / "truth.csv").open() as fh:
        truth = {int(r["frame"]): float(r["slip"]) for r in csv.DictReader(fh)}
    assert len(rows) == len(truth) - 1  # one row per frame pair
    assert [int(r["frame"]) for r in rows] == sorted(truth)[1:]
    valid = [r for r in rows if r["valid"] == "1"]
    assert len(valid) >= 10  # the accuracy suite holds the valid fraction to account
    assert all(r["reason"] == "OK" for r in valid)
    assert all(r["reason"] != "OK" for r in rows if r["valid"] == "0")
    # valid samples are close to the truth; the accuracy suite checks the fine print
    errors = [abs(float(r["slip"]) - truth[int(r["frame"])]) for r in valid]
    assert np.median(errors) < 0.05
    image = cv2.imread(str(plot))
    assert image is not None and image.shape[0] > 300 and image.shape[1] > 600

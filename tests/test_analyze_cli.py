"""`rigd analyze` end to end: bad inputs exit 2 naming the file; a simulated video works."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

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


def _frames(folder: Path, sizes: list[tuple[int, int]]) -> Path:
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i, (w, h) in enumerate(sizes):
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), rng.integers(0, 255, (h, w), np.uint8))
    return folder


def _calibration_for(path: Path, size: tuple[int, int]) -> Path:
    from rigd.measure.undistort import Calibration

    k = np.array([[100.0, 0.0, size[0] / 2], [0.0, 100.0, size[1] / 2], [0.0, 0.0, 1.0]])
    Calibration(k, np.zeros(5), size, 0.1).save(path)
    return path


def _image_recording(directory: Path, n: int, size: tuple[int, int], seed: int,
                     **recorder: Any) -> Path:
    """A finished recording of `n` random frames of `size` (w, h), 10 ms apart."""
    from drivers.camera.base import Frame
    from rigd.record.writer import Recorder

    rec = Recorder(directory, **recorder).start()
    rng = np.random.default_rng(seed)
    for i in range(n):
        t = 1_000_000_000 + i * 10_000_000
        image = rng.integers(0, 255, (size[1], size[0]), np.uint8)
        rec.log("/camera/image", Frame(i, t, t, image), t, t)
    assert rec.close()
    return rec.paths[0]


def test_the_configs_calibration_is_applied(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """`--config`'s [calibration] file is used (recorded failure: ignored, a distorted
    lens measured uncalibrated, RMS 1.84 against 0.20 points, valid): shown here by a
    calibration for another image size, which is refused naming both sizes. Without any
    calibration the user is told the frames go undistorted."""
    folder = _frames(tmp_path / "frames", [(64, 48)] * 3)
    cal = _calibration_for(tmp_path / "cal.json", (128, 96))
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f'[calibration]\nfile = "{cal}"\n')
    assert main(["analyze", str(folder), "-o", str(tmp_path / "o.csv"), "--config",
                 str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "64x48" in err and "128x96" in err
    assert main(["analyze", str(folder), "-o", str(tmp_path / "o.csv")]) == 0
    assert "no calibration" in capsys.readouterr().err


def test_a_recording_is_measured_with_the_calibration_it_was_made_with(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = _calibration_for(tmp_path / "cal.json", (128, 96))
    path = _image_recording(tmp_path / "rec", 3, (64, 48), 1,
                            config={"calibration": {"file": str(cal)}})
    assert main(["analyze", str(path), "-o", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "64x48" in err and "128x96" in err  # the recorded calibration was applied
    cal.unlink()
    assert main(["analyze", str(path), "-o", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and str(cal) in err and "--calibration" in err


@pytest.mark.parametrize("case", ["mixed-size", "output-is-input", "output-not-creatable",
                                  "config-binary", "config-section-not-a-table"])
def test_more_bad_inputs_exit_cleanly(tmp_path: Path, case: str,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Recorded failures (tracebacks): a 32 x 24 frame among 64 x 48 ones (OpenCV's LK on
    two sizes), an output its folder takes no file for (/proc: found after the whole
    analysis), a
    binary config, `measure = 5`; and the input overwritten by its own CSV."""
    sizes = [(64, 48)] * 6
    if case == "mixed-size":
        sizes[3] = (96, 72)
    folder = _frames(tmp_path / "frames", sizes)
    out = tmp_path / "o.csv"
    argv = ["analyze", str(folder), "-o", str(out)]
    if case == "output-is-input":
        argv = ["analyze", str(folder / "frame_0000.png"), "-o", str(folder / "frame_0000.png")]
    elif case == "output-not-creatable":
        argv[-1] = "/proc/rigd-analyze.csv"
    elif case.startswith("config"):
        cfg = tmp_path / "c.toml"
        if case == "config-binary":
            cfg.write_bytes(b"\xff\xfe\x00garbage")
        else:
            cfg.write_text("measure = 5\n")
        argv += ["--config", str(cfg)]
    status = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if case == "mixed-size":
        assert status == 0 and "1 frames could not be measured" in err
        with out.open() as fh:
            rows = list(csv.DictReader(fh))
        assert [r["reason"] for r in rows if r["frame"] == "3"] == ["BAD_FRAME"]
        return
    assert status == 2
    assert argv[-1] in err
    if case == "output-is-input":
        assert (folder / "frame_0000.png").read_bytes()[:4] == b"\x89PNG"


def test_a_folder_with_a_missing_image_keeps_the_others_times(tmp_path: Path) -> None:
    """Frame numbers come from the images' names: a missing file is a gap, not a shift of
    every frame after it (recorded failure: samples stamped a frame early, valid)."""
    from drivers.camera.file import FileCamera

    folder = _frames(tmp_path / "frames", [(64, 48)] * 5)
    (folder / "frame_0002.png").unlink()
    cam = FileCamera(folder, fps=100.0)
    cam.open()
    frames = [cam.read_frame() for _ in range(4)]
    cam.close()
    assert [f.seq for f in frames] == [0, 1, 3, 4]
    assert [f.t_ns for f in frames] == [0, 10_000_000, 30_000_000, 40_000_000]
    assert cam.counters()["seq_gaps"] == 1


def test_a_cut_recording_is_read_as_far_as_it_goes_and_said_to_be_unfinished(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    """Recorded failure: a recording cut (or broken) mid-file was analysed, replayed and
    reported from its first part, exit 0, without a word about the rest."""
    from rigd.report import load
    from rigd.runtime.replay import ReplayCamera

    whole = _image_recording(tmp_path / "rec", 40, (128, 96), 2,
                             chunk_size=64 * 1024).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 6 // 10])
    assert main(["analyze", str(cut), "-o", str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert f"{cut}: unfinished recording" in err and f"of {len(whole) * 6 // 10}" in err
    assert any("unfinished recording" in n for n in load(cut).notes)
    camera = ReplayCamera(cut, fast=True)
    camera.open()
    camera.close()
    assert any("unfinished recording" in r.getMessage() for r in caplog.records)

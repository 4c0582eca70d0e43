"""Lens calibration on checkerboards rendered through the simulated distorted lens."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.sim.checkerboard import render_checkerboards
from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from rigd.cli import main as rigd_main
from rigd.errors import InputError
from rigd.measure.undistort import Calibration, Undistorter, calibrate_from_images

BOARD = (9, 6)
SQUARE_M = 0.03


@pytest.fixture(scope="module")
def distorted() -> Scene:
    return Scene(get_scenario("distorted", noise_sigma_dn=0.0, vignetting=0.0))


@pytest.fixture(scope="module")
def board_images(tmp_path_factory: pytest.TempPathFactory, distorted: Scene) -> list[Path]:
    folder = tmp_path_factory.mktemp("boards")
    paths = []
    for k, img in enumerate(render_checkerboards(distorted.intrinsics, 14, BOARD, SQUARE_M, 3)):
        p = folder / f"board_{k:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    return paths


def test_calibration_recovers_the_simulated_lens(distorted: Scene,
                                                 board_images: list[Path]) -> None:
    cal = calibrate_from_images(board_images, BOARD, SQUARE_M)
    true = distorted.intrinsics
    k = cal.camera_matrix
    assert cal.rms_px < 0.5
    assert k[0, 0] == pytest.approx(true.fx_px, rel=0.01)
    assert k[1, 1] == pytest.approx(true.fy_px, rel=0.01)
    assert k[0, 2] == pytest.approx(true.cx_px, rel=0.01)
    assert k[1, 2] == pytest.approx(true.cy_px, rel=0.01)
    assert cal.image_size == (640, 480)
    assert cal.n_images >= 12
    # The recovered lens undistorts like the true one over the image (within ~0.5 px).
    grid = np.stack(np.meshgrid(np.linspace(20, 620, 13), np.linspace(20, 460, 9)), -1)
    pts = grid.reshape(-1, 2)
    true_cal = Calibration(true.camera_matrix, true.dist_array, (640, 480), 0.0)
    err = Undistorter(cal).undistort_points(pts) - Undistorter(true_cal).undistort_points(pts)
    assert np.max(np.hypot(err[:, 0], err[:, 1])) < 0.8


def test_undistorted_frame_matches_the_undistorted_render(distorted: Scene) -> None:
    intr = distorted.intrinsics
    ideal = Scene(get_scenario("distorted", noise_sigma_dn=0.0, vignetting=0.0,
                               dist_coeffs=(0.0, 0.0, 0.0, 0.0, 0.0)))
    cal = Calibration(intr.camera_matrix, intr.dist_array, (640, 480), 0.0)
    raw = distorted.render(3).astype(float)
    und = Undistorter(cal).undistort(distorted.render(3)).astype(float)
    ref = ideal.render(3).astype(float)
    core = (slice(60, 420), slice(80, 560))
    residual = np.abs(und - ref)[core].mean()
    shifted = np.abs(np.roll(ref, 1, axis=1) - ref)[core].mean()  # a 1 px error, for scale
    untouched = np.abs(raw - ref)[core].mean()
    assert residual < 0.6 * shifted
    assert residual < 0.25 * untouched


def test_undistort_points_inverts_projection(distorted: Scene) -> None:
    intr = distorted.intrinsics
    cal = Calibration(intr.camera_matrix, intr.dist_array, (640, 480), 0.0)
    rng = np.random.default_rng(1)
    xyz = np.column_stack([rng.uniform(-0.6, 0.6, 100), rng.uniform(-0.45, 0.45, 100),
                           np.ones(100)])
    img, _ = cv2.projectPoints(xyz, np.zeros(3), np.zeros(3), intr.camera_matrix,
                               intr.dist_array)
    und = Undistorter(cal).undistort_points(img.reshape(-1, 2))
    ideal = xyz[:, :2] * [intr.fx_px, intr.fy_px] + [intr.cx_px, intr.cy_px]
    np.testing.assert_allclose(und, ideal, atol=1e-5)
    assert Undistorter(cal).undistort_points(np.zeros((0, 2))).shape == (0, 2)


def test_save_load_round_trip(tmp_path: Path, distorted: Scene) -> None:
    intr = distorted.intrinsics
    cal = Calibration(intr.camera_matrix, intr.dist_array, (640, 480), 0.12, 9)
    p = tmp_path / "cal.json"
    cal.save(p)
    back = Calibration.load(p)
    np.testing.assert_array_equal(back.camera_matrix, cal.camera_matrix)
    np.testing.assert_array_equal(back.dist_coeffs, cal.dist_coeffs)
    assert (back.image_size, back.rms_px, back.n_images) == ((640, 480), 0.12, 9)


def test_example_calibration_in_configs_loads() -> None:
    p = Path(__file__).resolve().parents[1] / "configs" / "calibration-example.json"
    cal = Calibration.load(p)
    assert cal.camera_matrix[0, 0] == pytest.approx(380.0, rel=0.01)
    assert cal.rms_px < 0.5


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d.pop("camera_matrix"), "camera_matrix"),
        (lambda d: d.__setitem__("camera_matrix", [[1, 0], [0, 1]]), "camera_matrix"),
        (lambda d: d.__setitem__("dist_coeffs", ["a", "b", "c", "d", "e"]), "dist_coeffs"),
        (lambda d: d.__setitem__("dist_coeffs", [0.1, 0.2, 0.3]), "dist_coeffs"),
        (lambda d: d.__setitem__("image_size", [640.5, 480]), "image_size"),
        (lambda d: d.__setitem__("rms_px", -1.0), "rms_px"),
        (lambda d: d.__setitem__("rms_px", "low"), "rms_px"),
    ],
)
def test_broken_calibration_names_file_and_key(tmp_path: Path, edit: object, key: str) -> None:
    good = Calibration(np.array([[380.0, 0, 320], [0, 380, 240], [0, 0, 1]]),
                       np.zeros(5), (640, 480), 0.1)
    data = good.to_dict()
    assert callable(edit)
    edit(data)
    p = tmp_path / "broken.json"
    p.write_text(json.dumps(data))
    with pytest.raises(InputError) as err:
        Calibration.load(p)
    assert str(p) in str(err.value) and key in str(err.value)


def test_garbage_and_missing_calibration_files(tmp_path: Path) -> None:
    p = tmp_path / "garbage.json"
    p.write_bytes(b"\x00\xff not json")
    with pytest.raises(InputError, match=r"garbage\.json"):
        Calibration.load(p)
    with pytest.raises(InputError, match=r"missing\.json"):
        Calibration.load(tmp_path / "missing.json")


def test_too_few_boards_names_the_images(tmp_path: Path, board_images: list[Path]) -> None:
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    with pytest.raises(InputError) as err:
        calibrate_from_images([*board_images[:2], blank], BOARD, SQUARE_M)
    assert "blank.png" in str(err.value) and "2 distinct views of 3" in str(err.value)


def test_cli_calibrate(tmp_path: Path, board_images: list[Path],
                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.json"
    rc = rigd_main(["calibrate", *map(str, board_images), "--board", "9x6", "--square", "0.03",
                    "-o", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "RMS reprojection error" in text and "fx" in text
    assert Calibration.load(out).rms_px < 0.5


def test_cli_calibrate_bad_inputs_exit_2(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not an image at all")
    out = tmp_path / "cal.json"
    args = ["--board", "9x6", "--square", "0.03", "-o", str(out)]
    assert rigd_main(["calibrate", str(garbage), *args]) == 2
    assert "garbage.png" in capsys.readouterr().err
    assert rigd_main(["calibrate", str(tmp_path / "none.png"), *args]) == 2
    assert "none.png" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert rigd_main(["calibrate", str(empty), *args]) == 2
    assert "empty" in capsys.readouterr().err
    assert not out.exists()


def test_scene_json_of_a_simulation_loads_as_calibration(tmp_path: Path) -> None:
    from drivers.sim.writer import write_scene

    write_scene(get_scenario("distorted", duration_s=0.01), tmp_path, checkerboards=0,
                progress=False)
    cal = Calibration.load(tmp_path / "scene.json")
    assert cal.dist_coeffs[0] == pytest.approx(-0.30)
    assert cal.image_size == (640, 480) and np.isnan(cal.rms_px)


def test_unknown_rms_round_trips_as_nan(tmp_path: Path) -> None:
    cal = Calibration(np.array([[380.0, 0, 320], [0, 380, 240], [0, 0, 1]]), np.zeros(5),
                      (640, 480))
    p = tmp_path / "cal.json"
    cal.save(p)
    assert json.loads(p.read_text())["rms_px"] is None  # valid JSON, no NaN literal
    assert np.isnan(Calibration.load(p).rms_px)


def test_the_estimator_refuses_frames_of_another_size_than_its_calibration() -> None:
    """The live path (`rigd run` with `calibration.file`): each such frame fails its
    extraction (a BAD_FRAME sample, never a valid one) with an error naming both sizes."""
    from rigd.measure.estimator import SlipEstimator

    k = np.array([[760.0, 0.0, 640.0], [0.0, 760.0, 480.0], [0.0, 0.0, 1.0]])
    est = SlipEstimator(calibration=Calibration(k, np.zeros(5), (1280, 960), 0.1))
    with pytest.raises(ValueError, match="image is 640x480, calibration is for 1280x960"):
        est.extract(np.zeros((480, 640), np.uint8))
    # its own size goes through
    fine = SlipEstimator(calibration=Calibration(k, np.zeros(5), (1280, 960), 0.1))
    assert fine.extract(np.zeros((960, 1280), np.uint8)).image.shape == (960, 1280)


def test_the_same_view_given_again_is_not_counted_as_another(
        board_images: list[Path], tmp_path: Path) -> None:
    """Recorded failure: one image given 6 times calibrated "from 6 of 6 images" (RMS
    0.17 px) to a degenerate lens (fx 434 / fy 450, cx 362 against 379 / 379 / 319)."""
    import shutil

    copies = []
    for i in range(6):
        copies.append(tmp_path / f"copy{i}.png")
        shutil.copy(board_images[0], copies[-1])
    with pytest.raises(InputError, match="1 distinct views of 6 images") as info:
        calibrate_from_images(copies, BOARD, SQUARE_M)
    assert "copy5.png" in str(info.value)
    # among enough distinct views a repeated one is left out and named
    cal = calibrate_from_images([*board_images, copies[0]], BOARD, SQUARE_M)
    assert cal.repeated == (str(copies[0]),)
    assert cal.n_images == len(board_images) - len(cal.rejected)

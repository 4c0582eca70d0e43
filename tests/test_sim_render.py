"""The renderer: determinism, texture for the tracker, video written and read back."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.sim.scenarios import SCENARIOS, get_scenario
from drivers.sim.scene import Scene
from drivers.sim.truth import FIELDS, read_truth
from drivers.sim.writer import write_scene


@pytest.fixture(scope="module")
def ramp() -> Scene:
    return Scene(get_scenario("braking-ramp"))


def test_render_is_deterministic_by_seed(ramp: Scene) -> None:
    again = Scene(get_scenario("braking-ramp"))
    for i in (0, 37, 250):
        np.testing.assert_array_equal(ramp.render(i), again.render(i))
    # Order of calls does not matter (the live camera renders at arbitrary times).
    np.testing.assert_array_equal(ramp.render(37), again.render(37))
    other = Scene(get_scenario("braking-ramp", seed=2))
    diff = np.abs(ramp.render(5).astype(int) - other.render(5).astype(int))
    assert diff.mean() > 10  # another seed: other textures


def test_frames_move_and_noise_changes(ramp: Scene) -> None:
    a, b = ramp.render(10), ramp.render(11)
    assert a.shape == (480, 640) and a.dtype == np.uint8
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5


@pytest.mark.parametrize("name", ["braking-ramp", "fast-blur", "lockup"])
def test_tyre_and_road_have_sift_features_near_the_contact(name: str) -> None:
    sc = Scene(get_scenario(name))
    i = 20
    img = sc.render(i)
    cy = sc.truth(i).contact_y_px
    kps = cv2.SIFT_create().detect(img, None)
    ys = np.array([k.pt[1] for k in kps])
    tyre = int(((ys < cy - 5) & (ys > cy - 80)).sum())
    road = int(((ys > cy + 5) & (ys < cy + 80)).sum())
    assert tyre > 50, tyre
    assert road > 150, road


def test_image_layout_tyre_above_road() -> None:
    """The tyre (darker rubber) fills the column above the contact, the road below."""
    sc = Scene(get_scenario("constant", noise_sigma_dn=0.0))
    img = sc.render(0).astype(float)
    row = sc.truth(0)
    cx, cy = round(row.contact_x_px), round(row.contact_y_px)
    tyre_band = img[cy - 40:cy - 10, cx - 60:cx + 60].mean()
    road_band = img[cy + 10:cy + 40, cx - 60:cx + 60].mean()
    assert tyre_band < road_band - 15  # black rubber over grey asphalt


def test_motion_blur_smears_along_the_motion() -> None:
    sharp = Scene(get_scenario("fast-blur", exposure_s=0.0, jpeg_quality=0, noise_sigma_dn=0.0))
    blur = Scene(get_scenario("fast-blur", jpeg_quality=0, noise_sigma_dn=0.0))
    a, b = sharp.render(5).astype(float), blur.render(5).astype(float)
    road = slice(300, 470)
    # Blur removes horizontal detail much more than vertical detail on the road.
    gx_a = np.abs(np.diff(a[road], axis=1)).mean()
    gx_b = np.abs(np.diff(b[road], axis=1)).mean()
    gy_b = np.abs(np.diff(b[road], axis=0)).mean()
    gy_a = np.abs(np.diff(a[road], axis=0)).mean()
    assert gx_b < 0.6 * gx_a
    assert gx_b / gx_a < gy_b / gy_a


def test_write_scene_and_read_back(tmp_path: Path) -> None:
    cfg = get_scenario("constant", duration_s=0.12)
    out = write_scene(cfg, tmp_path, codec="ffv1", progress=False)
    assert out == tmp_path / "video.avi"
    cap = cv2.VideoCapture(str(out))
    assert cap.isOpened()
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 640
    assert int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == 480
    scene = Scene(cfg)
    frames = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        gray = img[..., 0] if img.ndim == 3 else img
        np.testing.assert_array_equal(gray, scene.render(frames))  # FFV1 is lossless
        frames += 1
    assert frames == 12
    rows = read_truth(tmp_path / "truth.csv")
    assert [r.frame for r in rows] == list(range(12))
    assert rows[7] == scene.truth(7)
    meta = json.loads((tmp_path / "scene.json").read_text())
    assert meta["codec"] == "ffv1" and meta["n_frames"] == 12
    assert meta["conventions"]["truth_columns"] == list(FIELDS)


def test_png_and_mjpg_codecs(tmp_path: Path) -> None:
    cfg = get_scenario("slow-drive", duration_s=0.05)
    folder = write_scene(cfg, tmp_path / "png", codec="png", progress=False)
    assert sorted(p.name for p in folder.iterdir()) == [f"{i:06d}.png" for i in range(5)]
    video = write_scene(cfg, tmp_path / "mjpg", codec="mjpg", progress=False)
    cap = cv2.VideoCapture(str(video))
    ok, img = cap.read()
    assert ok and img.shape[:2] == (480, 640)


def test_read_truth_rejects_broken_files(tmp_path: Path) -> None:
    p = tmp_path / "truth.csv"
    p.write_text("frame,t_s\n0,0.0\n")
    with pytest.raises(ValueError, match="missing column"):
        read_truth(p)
    header = ",".join(FIELDS)
    p.write_text(header + "\n" + ",".join(["0"] + ["x"] * (len(FIELDS) - 1)) + "\n")
    with pytest.raises(ValueError, match=r"truth\.csv:2: column t_s"):
        read_truth(p)


def test_scenarios_are_known_and_overridable() -> None:
    assert {"braking-ramp", "lockup", "slow-drive", "fast-blur", "distorted",
            "constant"} <= set(SCENARIOS)
    cfg = get_scenario("constant", duration_s=0.5, fps=50.0, width_px=320, height_px=240)
    assert cfg.n_frames == 25
    assert cfg.camera.fx_px == pytest.approx(190.0)
    sc = Scene(cfg)
    assert sc.render(0).shape == (240, 320)
    assert 100 < sc.truth(0).contact_y_px < 140
    with pytest.raises(KeyError, match="unknown scenario"):
        get_scenario("nope")
    with pytest.raises(KeyError, match="unknown override"):
        get_scenario("constant", colour=3)
    with pytest.raises(ValueError, match=r"camera\.height_m"):
        get_scenario("constant", height_m=-0.1)  # camera below the road
    with pytest.raises(ValueError, match=r"imaging\.exposure_s"):
        get_scenario("constant", exposure_s=0.5)  # longer than a frame


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_scenarios_stay_in_the_envelope(seed: int) -> None:
    from drivers.sim.config import SceneConfig

    cfg = get_scenario("random", seed=seed)
    assert cfg == get_scenario("random", seed=seed)  # deterministic by seed
    assert SceneConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    sc = Scene(cfg)
    d = sc.displacement_summary()
    assert d["road_contact_px_per_frame_min"] >= 2.0
    assert d["road_contact_px_per_frame_max"] <= 130.0
    assert 0.35 * 480 < d["contact_y_px_min"] <= d["contact_y_px_max"] < 0.65 * 480
    slips = [sc.truth(i).slip for i in range(0, sc.n_frames, 10)]
    assert min(slips) >= -1.1 - 1e-9 and max(slips) <= 0.3 + 1e-9
    assert get_scenario("random", seed=seed + 10) != cfg

"""Live view: .rrd files `rerun rrd verify` accepts, holding the decimated images, the
overlay and the series; bad options; the daemon publisher; `rigd analyze --view`."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera.base import Frame
from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from rigd.cli import main
from rigd.errors import InputError
from rigd.measure.estimator import PairDebug, SlipEstimator
from rigd.measure.types import SlipSample
from rigd.runtime.pipeline import EventKind, Output
from rigd.view import LiveView, LiveViewPublisher, TappedEstimator


def _rerun() -> str:
    exe = Path(sys.executable).parent / "rerun"
    found = str(exe) if exe.is_file() else shutil.which("rerun")
    if found is None:
        pytest.skip("the rerun CLI (rerun-sdk) is not installed")
    return found


_COLUMNS = {"/camera/image": ("Image:buffer", "EncodedImage:blob"),
            "/camera/keypoints": ("Points2D:positions",)}


def _rrd_rows(path: Path, entity: str) -> int:
    """Rows of data logged to `entity` in the file (images, points or scalars; not the
    static styling or Clear rows), from `rerun rrd print`."""
    out = subprocess.run([_rerun(), "rrd", "print", str(path)], capture_output=True,
                         text=True, timeout=60, check=True).stdout
    columns = _COLUMNS.get(entity, ("Scalars:scalars",))
    return sum(int(m.group(1)) for m in re.finditer(
        rf"with (\d+) rows \([^)]*\) - {re.escape(entity)} - data columns: \[([^]]*)\]", out)
        if set(columns) & set(m.group(2).split()))


def _verify(path: Path) -> None:
    res = subprocess.run([_rerun(), "rrd", "verify", str(path)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.fixture(scope="module")
def measured() -> list[tuple[np.ndarray, SlipSample, PairDebug | None]]:
    """Six simulated frames measured: (image, sample, its own pair or None)."""
    scene = Scene(get_scenario("braking-ramp", duration_s=0.06))
    est = SlipEstimator()
    out = []
    for i in range(scene.n_frames):
        img = scene.render(i)
        s = est.update(est.extract(img), 10**12 + int(scene.time_s(i) * 1e9), i)
        dbg = est.last_debug
        out.append((img, s, dbg if dbg is not None and dbg.frame1 == i else None))
    assert any(p is not None for _, _, p in out), "the estimator measured no pair"
    return out


def test_saved_view_verifies_and_holds_decimated_images(
        tmp_path: Path, measured: list[tuple[np.ndarray, SlipSample, PairDebug | None]]) -> None:
    path = tmp_path / "view.rrd"
    view = LiveView.from_option(str(path), "rigd-test", every_n=2)
    for img, s, pair in measured:
        view.log_sample(s, pair, img)
        view.log_sensor("/wft", {"t_ns": s.t_ns, "fx_n": -900.0, "fy_n": 1.0, "fz_n": 3400.0})
        view.log_sensor("/slip/reference", {"t_ns": s.t_ns, "slip": -0.01, "omega_rad_s": 13.0,
                                            "r_e_m": 0.3, "speed_m_s": 4.0, "valid": True})
        view.log_sensor("/laser", {"t_ns": s.t_ns, "distance_m": 0.3, "valid": True})
        view.log_sensor("/gps", {"t_ns": s.t_ns, "speed_m_s": 4.0, "valid": True})
        view.log_sensor("/can", {"t_ns": s.t_ns})  # not shown: ignored
    view.close()
    n = len(measured)
    c = view.counters
    assert (c.frames_offered, c.images_logged, c.samples_logged) == (n, (n + 1) // 2, n)
    assert c.sensor_logged == 4 * n and c.errors == 0
    _verify(path)
    assert _rrd_rows(path, "/camera/image") == (n + 1) // 2
    drawn = sum(1 for k, (_, _, p) in enumerate(measured) if p is not None and k % 2 == 0)
    assert _rrd_rows(path, "/camera/keypoints") == drawn
    assert _rrd_rows(path, "/force/fx_n") == n
    valid = sum(1 for _, s, _ in measured if s.valid)
    assert _rrd_rows(path, "/slip/camera") == valid  # invalid samples are not plotted


def test_jpeg_images_verify(tmp_path: Path,
                            measured: list[tuple[np.ndarray, SlipSample, PairDebug | None]]
                            ) -> None:
    path = tmp_path / "jpeg.rrd"
    view = LiveView.from_option(str(path), "rigd-test", every_n=1, jpeg_quality=70)
    for img, s, pair in measured[:3]:
        assert view.log_frame(s.t_ns, img, pair, s.frame)
    view.close()
    _verify(path)
    assert _rrd_rows(path, "/camera/image") == 3
    assert path.stat().st_size < 3 * measured[0][0].size  # compressed


def test_a_stale_pair_is_not_drawn_on_a_later_frame(
        tmp_path: Path, measured: list[tuple[np.ndarray, SlipSample, PairDebug | None]]) -> None:
    pair = next(p for _, _, p in measured if p is not None)
    img, later, _ = next(m for m in measured if m[1].frame > pair.frame1)
    path = tmp_path / "stale.rrd"
    view = LiveView.from_option(str(path), "rigd-test", every_n=1)
    view.log_sample(later, pair, img)
    view.close()
    assert _rrd_rows(path, "/camera/image") == 1
    assert _rrd_rows(path, "/camera/keypoints") == 0


def test_bad_sensor_messages_are_skipped_not_raised(tmp_path: Path) -> None:
    view = LiveView.from_option(str(tmp_path / "bad.rrd"), "rigd-test")
    view.log_wft({"fx_n": 1.0})  # no time
    view.log_wft({"t_ns": float("nan"), "fx_n": 1.0})
    view.log_gps({"t_ns": 5, "speed_m_s": "fast"})  # not a number: nothing plotted
    view.log_laser({"t_ns": 6, "distance_m": 0.3, "valid": False})
    view.close()
    assert view.counters.errors == 0
    assert _rrd_rows(tmp_path / "bad.rrd", "/speed_m_s/gps") == 0
    assert _rrd_rows(tmp_path / "bad.rrd", "/radius/laser_m") == 0


@pytest.mark.parametrize("option", ["view.txt", "nodir/x.rrd"])
def test_bad_view_option_is_an_input_error(tmp_path: Path, option: str) -> None:
    with pytest.raises(InputError, match=re.escape(str(tmp_path / option).split("/")[-1])):
        LiveView.from_option(str(tmp_path / option))


def test_every_n_below_one_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="N >= 1"):
        LiveView.from_option(str(tmp_path / "x.rrd"), every_n=0)


def test_daemon_publisher_logs_outputs_and_sensors(
        tmp_path: Path, measured: list[tuple[np.ndarray, SlipSample, PairDebug | None]]) -> None:
    class LastPair:
        last_debug: PairDebug | None = None

    est = LastPair()
    path = tmp_path / "daemon.rrd"
    pub = LiveViewPublisher(LiveView.from_option(str(path), "rigd-test", every_n=1), est)
    for k, (img, s, pair) in enumerate(measured):
        est.last_debug = pair
        frame = Frame(s.frame, s.t_ns, s.t_ns + 1000, img)
        pub.publish(Output(k, s, frame, EventKind.FRAME, None, True))
        pub.sensor("/wft", {"t_ns": s.t_ns, "fx_n": -5.0, "fy_n": 0.0, "fz_n": 3000.0})
    # a stall: no frame, an invalid sample
    pub.publish(Output(99, measured[0][1], None, EventKind.STALL, None, True))
    pub.close()
    pub.close()  # twice is fine
    pub.sensor("/wft", {"t_ns": 1, "fx_n": 1.0})  # after close: ignored, never raises
    assert pub.dropped == 0
    c = pub.view.counters
    assert (c.images_logged, c.samples_logged, c.sensor_logged) == (len(measured),
                                                                     len(measured) + 1,
                                                                     len(measured))
    _verify(path)
    drawn = sum(1 for _, _, p in measured if p is not None)
    assert _rrd_rows(path, "/camera/keypoints") == drawn  # pairs taken at publish time


def test_analyze_with_view_saves_a_verified_file(tmp_path: Path) -> None:
    scene = Scene(get_scenario("braking-ramp", duration_s=0.06))
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(scene.n_frames):
        cv2.imwrite(str(folder / f"{i:04d}.png"), scene.render(i))
    rrd = tmp_path / "analyze.rrd"
    assert main(["analyze", str(folder), "-o", str(tmp_path / "a.csv"), "--view", str(rrd),
                 "--view-every", "2"]) == 0
    _verify(rrd)
    assert _rrd_rows(rrd, "/camera/image") == (scene.n_frames - 1 + 1) // 2  # STARTING unseen
    assert main(["analyze", str(folder), "-o", str(tmp_path / "b.csv"), "--view",
                 str(tmp_path / "v.txt")]) == 2


def test_tapped_estimator_measures_like_the_plain_one(
        measured: list[tuple[np.ndarray, SlipSample, PairDebug | None]]) -> None:
    est = TappedEstimator()
    for img, s, _ in measured:
        got = est.update(est.extract(img), s.t_ns, s.frame)
        assert est.last_image is img
        assert got.reason == s.reason
        assert got.slip == s.slip or (math.isnan(got.slip) and math.isnan(s.slip))


def test_serving_on_a_taken_port_is_an_input_error_naming_it() -> None:
    # rerun itself only logs when it cannot listen; the view checks first (nothing served:
    # the check binds and closes, no server starts)
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(InputError, match=f"port {port}"):
            LiveView.from_option("", grpc_port=port)

"""Configuration: typed, validated once, every error names the file and the dotted key."""

from __future__ import annotations

from pathlib import Path

import pytest

from rigd.config import (
    EMBEDDED_NAME,
    Config,
    embedded_default_text,
    load_config,
    parse_config,
    to_dict,
)
from rigd.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_embedded_default_is_configs_sim_toml() -> None:
    assert embedded_default_text() == (ROOT / "configs" / "sim.toml").read_text("utf-8")
    assert (ROOT / "rigd" / "data" / "sim.toml").read_bytes() == (
        ROOT / "configs" / "sim.toml"
    ).read_bytes()


def test_embedded_default_is_the_simulated_rig() -> None:
    cfg = load_config(None)
    assert cfg.source == EMBEDDED_NAME
    assert cfg.camera.backend == "sim"
    assert cfg.can.interface == "virtual"
    assert cfg.sensors.gps.source == "sim"
    assert cfg.recording.directory == "recordings"
    assert cfg.pipeline.workers == 2


def test_rig_config_is_the_real_rig() -> None:
    cfg = load_config(ROOT / "configs" / "rig.toml")
    assert cfg.camera.backend == "u3v"
    assert "serial" in cfg.camera.options
    assert (cfg.can.interface, cfg.can.channel) == ("socketcan", "can0")
    assert (cfg.sensors.gps.source, cfg.sensors.gps.url) == ("serial", "/dev/ttyUSB0")
    assert (cfg.sensors.laser.source, cfg.sensors.laser.url) == ("serial", "/dev/ttyUSB1")
    assert cfg.sensors.wft.source == "can"
    assert cfg.recording.directory == "/var/lib/rigd/recordings"


def test_empty_file_gives_defaults_and_sensor_protocols() -> None:
    cfg = parse_config("", "empty.toml")
    assert cfg == Config(source="empty.toml")
    assert cfg.sensors.gps.protocol == "nmea"
    assert cfg.sensors.laser.protocol == "ascii"


def test_values_are_read_and_ints_accepted_for_floats() -> None:
    cfg = parse_config(
        "[pipeline]\nqueue_depth = 16\nworkers = 3\n"
        "[camera]\nstall_timeout_s = 1\n[camera.options]\nfps = 50\nfaults = ['stall']\n"
        "[measure]\ntracker = 'sift'\n",
        "x.toml",
    )
    assert (cfg.pipeline.queue_depth, cfg.pipeline.workers) == (16, 3)
    assert cfg.camera.stall_timeout_s == 1.0 and isinstance(cfg.camera.stall_timeout_s, float)
    assert cfg.camera.options == {"fps": 50, "faults": ["stall"]}
    assert cfg.measure.overrides == {"tracker": "sift"}
    assert to_dict(cfg)["measure"] == {"tracker": "sift"}


@pytest.mark.parametrize(
    ("text", "key", "problem"),
    [
        ("[pipeline]\nworkerz = 2\n", "pipeline.workerz", "unknown key"),
        ("[pipline]\n", "pipline", "unknown key"),
        ("[pipeline]\nworkers = '2'\n", "pipeline.workers", "expected an integer"),
        ("[pipeline]\nworkers = true\n", "pipeline.workers", "expected an integer"),
        ("[pipeline]\nworkers = 2.5\n", "pipeline.workers", "expected an integer"),
        ("[pipeline]\nworkers = 0\n", "pipeline.workers", "below the minimum"),
        ("[pipeline]\nqueue_depth = 100000\n", "pipeline.queue_depth", "above the maximum"),
        ("[camera]\nbackend = 'gige'\n", "camera.backend", "not one of"),
        ("[camera]\nstall_timeout_s = nan\n", "camera.stall_timeout_s", "NaN"),
        ("[camera]\noptions = 3\n", "camera.options", "expected a table"),
        ("[camera.options.deep]\nx = 1\n", "camera.options.deep", "nested"),
        ("camera = 1\n", "camera", "expected a table"),
        ("[recording]\nenabled = 'yes'\n", "recording.enabled", "true or false"),
        ("[recording]\ncompression = 'gzip'\n", "recording.compression", "not one of"),
        ("[can]\nslip_id = 4096\n", "can.slip_id", "above the maximum"),
        ("[can]\nslip_id = 5\nstatus_id = 5\n", "can.status_id", "must differ"),
        ("[sensors.gps]\nsource = 'serial'\n", "sensors.gps.url", "needs a port"),
        ("[sensors.gps]\nprotocol = 'ild'\n", "sensors.gps.protocol", "not one of"),
        ("[sensors.wft]\nsource = 'serial'\nurl = 'x'\n", "sensors.wft.source", "on CAN"),
        ("[sensors.imu]\n", "sensors.imu", "unknown key"),
        ("[view]\nmode = 'save'\n", "view.file", "needs a file"),
        ("[measure]\ntrackr = 'lk'\n", "measure.trackr", "unknown key"),
        ("[measure]\nmax_keypoints = 'many'\n", "measure.max_keypoints", "expected int"),
        # recorded failures: each ran, every frame raising (or nothing ever valid)
        ("[measure]\nslip_range = 'x'\n", "measure.slip_range", "two numbers"),
        ("[measure]\nslip_range = [1, -1]\n", "measure.slip_range", "low < high"),
        ("[measure]\nlk_window_px = 0\n", "measure.lk_window_px", ">= 3"),
        ("[measure]\nmax_keypoints = -1\n", "measure.max_keypoints", ">= 1"),
        ("[measure]\nmin_matches = 0\n", "measure.min_matches", ">= 1"),
        ("[measure]\nmax_slip_sigma = nan\n", "measure.max_slip_sigma", "finite"),
        ("[pipeline\n", "(syntax)", ""),
    ],
)
def test_every_error_names_file_and_key(text: str, key: str, problem: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(text, "/etc/rigd/broken.toml")
    err = info.value
    assert err.file == "/etc/rigd/broken.toml"
    assert err.key == key
    assert problem in err.problem
    assert str(err).startswith(f"/etc/rigd/broken.toml: {key}: ")


def test_missing_and_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "nope.toml")
    assert info.value.file.endswith("nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe[camera]")
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert info.value.file == str(bad)


def test_file_errors_name_the_real_path(tmp_path: Path) -> None:
    p = tmp_path / "rig.toml"
    p.write_text("[health]\nwatchdog = 1\n")
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert (info.value.file, info.value.key) == (str(p), "health.watchdog")


@pytest.mark.parametrize(("backend", "warned"), [("file", True), ("v4l2", True),
                                                 ("sim", False)])
def test_a_real_camera_without_a_calibration_is_warned_about(
        backend: str, warned: bool, caplog: pytest.LogCaptureFixture) -> None:
    """RIG.md: the lens distortion is significant. Uncalibrated, a distorted lens makes
    valid samples several points wrong (k1 -0.3: RMS 2.6 points): a real camera with no
    `[calibration] file` says so at start-up, naming the file and key; the simulated
    rig (its default scene's lens is ideal) does not."""
    from rigd.runtime.daemon import build_estimator

    cfg = parse_config(f"[camera]\nbackend = '{backend}'\n[pipeline]\nmeasure_process = false\n",
                       "cam.toml")
    with caplog.at_level("WARNING", logger="rigd.runtime.daemon"):
        build_estimator(cfg)
    said = [r.getMessage() for r in caplog.records if "[calibration] file" in r.getMessage()]
    assert bool(said) == warned
    if warned:
        assert said[0].startswith("cam.toml: ")

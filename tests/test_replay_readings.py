"""Recorded sensor messages back into readings (rigd replay feeds them to eq. 1 again)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from drivers.can_sensors.types import WftReading
from drivers.gps.types import FixQuality, GpsReading, GpsSource
from drivers.laser.types import LaserReading
from rigd.record.reader import open_recording
from rigd.record.writer import Recorder
from rigd.runtime.replay import reading_from_record

READINGS = [
    ("/gps", GpsReading(t_ns=10, speed_m_s=4.25, fix_quality=FixQuality.RTK_FIXED, valid=True,
                        source=GpsSource.UBX_NAV_PVT, seq=7, utc_tod_s=3600.5,
                        course_deg=90.0)),
    ("/laser", LaserReading(t_ns=11, distance_m=0.2875, valid=True)),
    ("/laser", LaserReading(t_ns=12, distance_m=math.nan, valid=False)),
    ("/wft", WftReading(t_ns=13, fx_n=1.5, fy_n=-2.0, fz_n=3471.0, mx_nm=0.1, my_nm=-0.2,
                        mz_nm=0.3, wheel_angle_rad=12.5, seq=200, device_time_us=65000)),
]


def test_every_reading_comes_back_from_its_recording_unchanged(tmp_path: Path) -> None:
    """Written by the real recorder, read by the real reader: the same reading, enums
    included (NaN compared as NaN)."""
    with Recorder(tmp_path, prefix="readings") as rec:
        for topic, reading in READINGS:
            assert rec.log(topic, reading, reading.t_ns)
    path = next(tmp_path.glob("*.mcap"))
    back = [reading_from_record(topic, obj)
            for topic, _, _, obj in open_recording(path).iter(["/gps", "/laser", "/wft"])]
    assert len(back) == len(READINGS)
    for got, (_, want) in zip(back, READINGS, strict=True):
        assert type(got) is type(want)
        assert repr(got) == repr(want)  # nan == nan in repr
    gps = back[0]
    assert isinstance(gps, GpsReading) and gps.fix_quality is FixQuality.RTK_FIXED


@pytest.mark.parametrize("topic, message", [
    ("/laser", {"t_ns": 1, "valid": True}),  # no distance
    ("/gps", {"t_ns": 1, "speed_m_s": 3.0, "fix_quality": 99, "valid": True, "source": 1,
              "seq": 0}),  # no such fix quality
    ("/gps", {"t_ns": 1, "speed_m_s": 3.0, "fix_quality": 4, "valid": True, "source": "x",
              "seq": 0}),
    ("/laser", {"t_ns": "soon", "distance_m": 0.3, "valid": True}),
    ("/laser", [1, 2, 3]),
    ("/laser", 5),
    # recorded failures: each passed, then failed eq. 1 in the pipeline (replay died)
    ("/gps", {"t_ns": 1, "speed_m_s": "fast", "fix_quality": 4, "valid": True, "source": 1,
              "seq": 0}),
    ("/wft", {"t_ns": 1, "fx_n": 0.0, "fy_n": 0.0, "fz_n": 0.0, "mx_nm": 0.0, "my_nm": 0.0,
              "mz_nm": 0.0, "wheel_angle_rad": "12.5"}),
    ("/gps", {"t_ns": 1, "speed_m_s": 3.0, "fix_quality": 4, "valid": "yes", "source": 1,
              "seq": 0}),
    ("/slip/reference", {"t_ns": 1}),  # not a reading: recomputed, never replayed
])
def test_a_message_that_is_not_a_reading_gives_none(topic: str, message: object) -> None:
    assert reading_from_record(topic, message) is None


@pytest.mark.parametrize("recorded", [
    {"measure": {"bogus_key": 1}},
    {"calibration": {"file": "/nonexistent/rigd-calibration.json"}},
], ids=["unknown-measure-key", "missing-calibration"])
def test_a_bad_recorded_configuration_is_blamed_on_the_recording(
        tmp_path: Path, recorded: dict[str, object],
        capsys: pytest.CaptureFixture[str]) -> None:
    """Replay measures as the file was recorded; what is wrong in that configuration names
    the recording (it named "<embedded sim.toml>", a file the user never wrote)."""
    import numpy as np

    from drivers.camera.base import Frame
    from rigd.cli import main

    rec = Recorder(tmp_path / "rec", config=recorded).start()
    t = 1_000_000_000
    rec.log("/camera/image", Frame(0, t, t, np.zeros((48, 64), np.uint8)), t, t)
    assert rec.close()
    path = rec.paths[0]
    assert main(["replay", str(path), "--fast", "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    key = "measure.bogus_key" if "measure" in recorded else "calibration.file"
    assert str(path) in err and key in err and "embedded" not in err

"""Bootstrap, the GenICam file from the manifest, its cache, and features read back."""

from __future__ import annotations

from pathlib import Path

import pytest
from genicam.genapi import NodeMap

from drivers.camera.u3v import U3VCamera
from drivers.camera.u3v.emulator import EmulatedCamera, EmulatorBackend
from drivers.camera.u3v.emulator import genicam_xml as gx


def _camera(emu: EmulatedCamera, cache: Path | None, **kw: object) -> U3VCamera:
    opts: dict[str, object] = {"width": 64, "height": 48, "offset_x": 8, "offset_y": 4,
                               "exposure_us": 2500.0, "gain_db": 6.0}
    opts.update(kw)
    return U3VCamera(emu.serial, backend=EmulatorBackend(emu), cache_dir=cache, **opts)


def test_emulator_xml_is_valid_genicam_with_sfnc_names() -> None:
    xml = gx.build_xml("M", "V", 1280, 1024, ("FrameStart",), (1, 0, 0))
    nm = NodeMap()
    nm.load_xml_from_string(xml)
    for name in ("Width", "Height", "OffsetX", "OffsetY", "PixelFormat", "PayloadSize",
                 "ExposureAuto", "ExposureTime", "GainAuto", "Gain", "TriggerSelector",
                 "TriggerMode", "TriggerSource", "TriggerActivation", "AcquisitionMode",
                 "AcquisitionStart", "AcquisitionStop", "ChunkModeActive", "ChunkSelector",
                 "ChunkEnable", "TimestampLatch", "TimestampLatchValue", "DeviceSerialNumber"):
        assert nm.has_node(name), name


@pytest.mark.parametrize("zipped", [True, False])
def test_xml_from_manifest_is_cached_by_model_and_version(tmp_path: Path, zipped: bool) -> None:
    emu = EmulatedCamera(xml_zipped=zipped, xml_version=(2, 1, 7))
    cam = _camera(emu, tmp_path)
    cam.open()
    cam.close()
    first_reads = emu.stats.xml_reads
    assert cam.xml_from_cache is False and first_reads > 0
    assert [p.name for p in tmp_path.iterdir()] == ["Flea3_FL3-U3-13E4M-2.1.7.xml"]
    again = _camera(emu, tmp_path)
    again.open()
    again.close()
    assert again.xml_from_cache is True
    assert emu.stats.xml_reads == first_reads  # not read from the device again


def test_other_versions_and_damaged_cache_files_are_not_used(tmp_path: Path) -> None:
    emu = EmulatedCamera(xml_version=(1, 0, 3))
    (tmp_path / "Flea3_FL3-U3-13E4M-1.0.2.xml").write_text("not xml")  # an older version
    cam = _camera(emu, tmp_path)
    cam.open()
    cam.close()
    assert cam.xml_from_cache is False
    cached = tmp_path / "Flea3_FL3-U3-13E4M-1.0.3.xml"
    cached.write_text("<RegisterDescription")  # truncated by a crash, say
    cam = _camera(emu, tmp_path)
    cam.open()
    cam.close()
    assert cam.xml_from_cache is False and cam.counters()["xml_cache_bad"] == 1
    assert cached.read_text().startswith("<?xml")  # rewritten from the device


def test_configuration_is_applied_and_read_back(tmp_path: Path) -> None:
    emu = EmulatedCamera()
    cam = _camera(emu, tmp_path)
    cam.open()
    try:
        a = cam.applied
        assert (a["Width"], a["Height"], a["OffsetX"], a["OffsetY"]) == (64, 48, 8, 4)
        assert a["ExposureTime"] == pytest.approx(2500.0)
        assert a["Gain"] == pytest.approx(6.0)
        assert (a["ExposureAuto"], a["GainAuto"], a["PixelFormat"]) == ("Off", "Off", "Mono8")
        assert (a["TriggerSelector"], a["TriggerSource"], a["TriggerActivation"],
                a["TriggerMode"]) == ("FrameStart", "Line0", "RisingEdge", "On")
        assert a["ChunkModeActive"] is True
        assert a["PayloadSize"] == 64 * 48 + 8 + 16 + 16
        # the device itself holds those values
        assert (emu.feature(gx.WIDTH), emu.feature(gx.HEIGHT)) == (64, 48)
        assert emu.feature_f64(gx.EXPOSURE_TIME) == pytest.approx(2500.0)
        assert emu.feature(gx.TRIGGER_BLOCK + gx.TRIGGER_MODE) == 1
        assert emu.feature(gx.TRIGGER_BLOCK + gx.TRIGGER_SOURCE) == 1
        assert emu.acquiring
    finally:
        cam.close()
    assert not emu.acquiring


def test_older_point_grey_uses_exposure_start(tmp_path: Path) -> None:
    emu = EmulatedCamera(trigger_selectors=("ExposureStart",))
    cam = _camera(emu, tmp_path)
    cam.open()
    try:
        assert cam.applied["TriggerSelector"] == "ExposureStart"
        assert emu.trigger()
        assert cam.read_frame(1.0).seq == 1
    finally:
        cam.close()


def test_usb2_link_raises_the_link_alarm(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from drivers.camera.u3v.emulator import SPEED_HIGH

    emu = EmulatedCamera(link_speed=SPEED_HIGH)
    cam = _camera(emu, tmp_path)
    with caplog.at_level("WARNING"):
        cam.open()
    try:
        assert cam.link_alarm and cam.counters()["link_alarm"] == 1
        assert "not SuperSpeed" in caplog.text
    finally:
        cam.close()
    ok = _camera(EmulatedCamera(), tmp_path)
    ok.open()
    assert not ok.link_alarm and "link_alarm" not in ok.counters()
    ok.close()


def test_failed_bootstrap_releases_the_interfaces(tmp_path: Path) -> None:
    emu = EmulatedCamera()
    backend = EmulatorBackend(emu)
    emu.faults.drop_acks = 1000
    cam = U3VCamera(emu.serial, backend=backend, cache_dir=tmp_path, gencp_timeout_ms=20)
    with pytest.raises(TimeoutError):
        cam.open()
    assert backend.claimed_interfaces(emu) == []
    emu.faults.drop_acks = 0
    cam2 = U3VCamera(emu.serial, backend=backend, cache_dir=tmp_path, width=64, height=48)
    cam2.open()  # a leaked claim would make this fail with EBUSY
    cam2.close()

"""Discovery and selection of USB3 Vision cameras through pyusb (emulated devices)."""

from __future__ import annotations

from pathlib import Path

import pytest
import usb.core

from drivers.camera import CameraError, CameraNotFound, open_camera
from drivers.camera.u3v import OLD_FIRMWARE_MESSAGE, NotU3VFirmware, U3VCamera, list_cameras
from drivers.camera.u3v.descriptors import device_info, parse_device_info
from drivers.camera.u3v.emulator import EmulatedCamera, EmulatorBackend


def test_lists_the_emulated_camera_with_strings_from_the_device_info_descriptor() -> None:
    backend = EmulatorBackend(EmulatedCamera("111"), EmulatedCamera("222", model="Flea3 X"))
    found = list_cameras(backend)
    assert [(c.vendor, c.model, c.serial, c.usable) for c in found] == [
        ("Point Grey Research", "Flea3 FL3-U3-13E4M", "111", True),
        ("Point Grey Research", "Flea3 X", "222", True),
    ]
    dev = usb.core.find(backend=backend)
    info = device_info(dev)
    assert (info.family, info.device_version, info.gencp_version) == ("Flea3", "FW 2.8.3.0",
                                                                      0x0001_0000)


def test_device_info_parser_skips_foreign_and_rejects_truncated_descriptors() -> None:
    foreign = bytes([5, 0x24, 0x02, 0, 0])
    info = bytes([20, 0x24, 0x01]) + (1).to_bytes(4, "little") + (2).to_bytes(4, "little") \
        + bytes([4, 1, 2, 5, 6, 7, 3, 8, 0x0C])
    assert parse_device_info(foreign + info) == (1, 2, [4, 1, 2, 5, 6, 7, 3, 8], 0x0C)
    assert parse_device_info(info[:15]) is None
    assert parse_device_info(b"") is None


def _opened(backend: EmulatorBackend, serial: str | None, tmp_path: Path) -> U3VCamera:
    cam = U3VCamera(serial, backend=backend, width=64, height=48, cache_dir=tmp_path)
    cam.open()
    return cam


def test_selects_by_serial_and_the_only_camera_without_one(tmp_path: Path) -> None:
    a, b = EmulatedCamera("111"), EmulatedCamera("222")
    backend = EmulatorBackend(a, b)
    cam = _opened(backend, "222", tmp_path)
    try:
        assert b.acquiring and not a.acquiring
        assert backend.claimed_interfaces(b) == [0, 1]
    finally:
        cam.close()
    assert backend.claimed_interfaces(b) == []
    with pytest.raises(CameraNotFound, match="several"):
        U3VCamera(None, backend=backend, cache_dir=tmp_path).open()
    solo = EmulatorBackend(EmulatedCamera("333"))
    cam = _opened(solo, None, tmp_path)
    assert cam._bound_serial == "333"
    cam.close()


def test_unknown_serial_is_camera_not_found_naming_what_was_found(tmp_path: Path) -> None:
    backend = EmulatorBackend(EmulatedCamera("111"))
    with pytest.raises(CameraNotFound, match=r"'999'.*found: 111"):
        U3VCamera("999", backend=backend, cache_dir=tmp_path).open()


def test_old_flea3_firmware_gets_the_clear_error(tmp_path: Path) -> None:
    backend = EmulatorBackend(EmulatedCamera("444", legacy_firmware=True))
    [listing] = list_cameras(backend)
    assert not listing.usable and listing.problem == OLD_FIRMWARE_MESSAGE
    assert listing.serial == "444"
    with pytest.raises(NotU3VFirmware, match="update the firmware with FlyCapture"):
        U3VCamera("444", backend=backend, cache_dir=tmp_path).open()


def test_registry_builds_the_driver_from_a_camera_table(tmp_path: Path) -> None:
    table = {"backend": "u3v", "emulated": True, "serial": "13374201", "width": 64,
             "height": 48, "exposure_us": 2000.0, "gain_db": 3.0, "trigger": "Line0",
             "fps": 100.0, "cache_dir": str(tmp_path)}
    cam = open_camera(**table)
    assert isinstance(cam, U3VCamera)
    with cam:
        frame = cam.read_frame(2.0)
        assert frame.image.shape == (48, 64)
    with pytest.raises(CameraError, match="not open"):
        cam.read_frame(0.1)  # closed: no silent reconnect
    with pytest.raises(ValueError, match="exposure_us"):
        U3VCamera(exposure_us=-1.0)
    with pytest.raises(ValueError, match="unknown u3v option"):
        U3VCamera(widht=64)


def test_rigd_devices_lists_the_emulated_cameras(capsys: pytest.CaptureFixture[str]) -> None:
    from rigd.cli import main

    assert main(["devices", "--emulated", "--can-timeout", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "Flea3 FL3-U3-13E4M serial 13374201" in out
    assert "serial 13374202" in out and "UNUSABLE: not USB3 Vision firmware" in out
    assert "serial ports:" in out and "CAN interfaces:" in out

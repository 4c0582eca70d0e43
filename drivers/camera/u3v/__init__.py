"""USB3 Vision cameras over pyusb (see `camera.U3VCamera`); an emulator in `emulator`."""

from __future__ import annotations

from drivers.camera.u3v.camera import U3VCamera
from drivers.camera.u3v.descriptors import (
    OLD_FIRMWARE_MESSAGE,
    CameraListing,
    NotU3VFirmware,
    list_cameras,
)
from drivers.camera.u3v.gencp import GenCPError

__all__ = [
    "OLD_FIRMWARE_MESSAGE",
    "CameraListing",
    "GenCPError",
    "NotU3VFirmware",
    "U3VCamera",
    "list_cameras",
]

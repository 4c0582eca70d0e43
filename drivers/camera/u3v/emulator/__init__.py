"""An emulated USB3 Vision camera behind pyusb (a software twin of a Point Grey Flea3).

    backend = EmulatorBackend(EmulatedCamera(serial="13374201"))
    usb.core.find(backend=backend, find_all=True)   # -> the emulated device

Faults are injected through `EmulatedCamera.faults`, `halt_stream()`, `unplug()`,
`replug()`, and the constructor (`link_speed`, `legacy_firmware`, clock drift).
"""

from __future__ import annotations

from drivers.camera.u3v.emulator.backend import EmulatorBackend
from drivers.camera.u3v.emulator.device import (
    SPEED_HIGH,
    SPEED_SUPER,
    EmulatedCamera,
    Faults,
    ImageSource,
    moving_pattern,
    scene_source,
)

__all__ = [
    "SPEED_HIGH",
    "SPEED_SUPER",
    "EmulatedCamera",
    "EmulatorBackend",
    "Faults",
    "ImageSource",
    "moving_pattern",
    "scene_source",
]

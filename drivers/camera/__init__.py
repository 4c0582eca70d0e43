"""Camera backends behind one interface, chosen by configuration (`camera.backend`).

The registry is lazy, as python-can's is: a backend's module is imported only when it is
asked for, so a missing vendor library never breaks `import drivers.camera`, and a failed
import becomes a `BackendUnavailable` that names the missing piece.
"""

from __future__ import annotations

import importlib
from typing import Any

from drivers.camera.base import Camera, CameraCounters, CameraState, Frame, FrameStatus
from drivers.camera.errors import (
    BackendUnavailable,
    CameraDisconnected,
    CameraError,
    CameraNotFound,
    CameraProtocolError,
    CameraTimeout,
    EndOfStream,
)

#: backend name -> (module, class)
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("drivers.camera.sim", "SimCamera"),
    "file": ("drivers.camera.file", "FileCamera"),
    "v4l2": ("drivers.camera.v4l2", "V4L2Camera"),
    "u3v": ("drivers.camera.u3v", "U3VCamera"),
}


def camera_class(backend: str) -> type[Camera]:
    try:
        module_name, class_name = BACKENDS[backend]
    except KeyError:
        known = ", ".join(sorted(BACKENDS))
        raise BackendUnavailable(f"unknown camera backend {backend!r} (known: {known})") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise BackendUnavailable(
            f"camera backend {backend!r} unavailable: cannot import {module_name}: {err}"
        ) from err
    cls: type[Camera] = getattr(module, class_name)
    return cls


def open_camera(backend: str, **options: Any) -> Camera:
    """Create (not yet open) the camera of `backend` with its options."""
    return camera_class(backend)(**options)


__all__ = [
    "BACKENDS",
    "BackendUnavailable",
    "Camera",
    "CameraCounters",
    "CameraDisconnected",
    "CameraError",
    "CameraNotFound",
    "CameraProtocolError",
    "CameraState",
    "CameraTimeout",
    "EndOfStream",
    "Frame",
    "FrameStatus",
    "camera_class",
    "open_camera",
]

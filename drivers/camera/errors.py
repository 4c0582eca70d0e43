"""Camera errors.

    CameraError
     +-- BackendUnavailable   the backend's library or module cannot be imported
     +-- CameraNotFound       no device matches (e.g. no camera with that serial number)
     +-- CameraDisconnected   the device went away mid-run (unplug, ENODEV/EIO)
     +-- CameraTimeout        no frame within the deadline (also a TimeoutError); with a
     |                        hardware trigger this usually means the trigger stopped
     +-- CameraProtocolError  the device answered something the protocol does not allow
     +-- EndOfStream          a finite source (video file, recording) has no more frames
"""

from __future__ import annotations


class CameraError(Exception):
    """Base class of every camera failure."""


class BackendUnavailable(CameraError):
    """A configured backend cannot be loaded; the message names the missing piece."""


class CameraNotFound(CameraError):
    """No device matches the selection."""


class CameraDisconnected(CameraError):
    """The device disappeared; a backend may reconnect when it returns."""


class CameraTimeout(CameraError, TimeoutError):
    """No frame arrived within the deadline."""


class CameraProtocolError(CameraError):
    """The device broke the protocol (bad magic, bad sizes, unexpected status)."""


class EndOfStream(CameraError):
    """A finite source is exhausted; not an error to count."""

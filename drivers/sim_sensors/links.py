"""Byte links a twin writes into and a real driver reads from (pty or loop://)."""

from __future__ import annotations

import contextlib
import os

import serial


class PtyLink:
    """A pseudo-terminal: the twin writes to the master, the driver opens `url` (the
    slave's path) like a real serial device. Writes never block: when the driver does
    not read and the pty buffer is full, bytes are dropped and counted."""

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        os.set_blocking(self._master, False)
        self.url = os.ttyname(self._slave)
        self.dropped_bytes = 0

    def write(self, data: bytes) -> None:
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            n = 0
        except OSError:  # the slave side went away
            n = 0
        self.dropped_bytes += len(data) - n

    def close(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class LoopLink:
    """pyserial's `loop://`: pass `port` to the driver (`GpsReader(port=link.port)`)."""

    def __init__(self) -> None:
        self.port = serial.serial_for_url("loop://", timeout=0.02)
        self.url = "loop://"
        self.dropped_bytes = 0

    def write(self, data: bytes) -> None:
        self.port.write(data)

    def close(self) -> None:
        self.port.close()

"""The GPS receiver on a serial port (or pyserial URL): `GpsReader`."""

from __future__ import annotations

from collections.abc import Callable

import serial

from drivers.gps.parser import GpsParser
from drivers.gps.types import GpsReading
from drivers.serial_sensor import SerialSensorReader


class GpsReader(SerialSensorReader[GpsReading]):
    """NMEA and/or UBX from `url` (e.g. /dev/ttyUSB0, loop://) or an open `port`."""

    def __init__(
        self,
        url: str = "",
        *,
        port: serial.SerialBase | None = None,
        baudrate: int = 115_200,
        sink: Callable[[GpsReading], None] | None = None,
        max_queue: int = 256,
        max_line_bytes: int = 128,
    ) -> None:
        super().__init__(GpsParser(max_line_bytes=max_line_bytes), url, port=port,
                         baudrate=baudrate, sink=sink, max_queue=max_queue, name="gps")

"""The road laser on a serial port (or pyserial URL): `LaserReader`."""

from __future__ import annotations

from collections.abc import Callable

import serial

from drivers.laser.ascii import LaserAsciiParser
from drivers.laser.ild import IldParser
from drivers.laser.types import LaserReading
from drivers.serial_sensor import SerialSensorReader, StreamParser

PROTOCOLS = ("ascii", "ild")


def make_parser(protocol: str, measuring_range_m: float = 0.5,
                start_of_range_m: float = 0.1) -> StreamParser[LaserReading]:
    """The parser for `protocol` ("ascii" or "ild"; MR/SMR only matter for "ild").

    The defaults are an ILD1420-500's (SMR 100 mm, MR 500 mm); set the rig's sensor's.
    """
    if protocol == "ascii":
        return LaserAsciiParser()
    if protocol == "ild":
        return IldParser(measuring_range_m, start_of_range_m)
    raise ValueError(f"laser protocol must be one of {PROTOCOLS}, got {protocol!r}")


class LaserReader(SerialSensorReader[LaserReading]):
    def __init__(
        self,
        url: str = "",
        *,
        protocol: str = "ascii",
        port: serial.SerialBase | None = None,
        baudrate: int = 115_200,
        measuring_range_m: float = 0.5,
        start_of_range_m: float = 0.1,
        sink: Callable[[LaserReading], None] | None = None,
        max_queue: int = 256,
    ) -> None:
        super().__init__(make_parser(protocol, measuring_range_m, start_of_range_m), url,
                         port=port, baudrate=baudrate, sink=sink, max_queue=max_queue,
                         name="laser")

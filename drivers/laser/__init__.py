"""The road-profiling laser: distance to the road on a serial port.

    LaserReading                  drivers.laser.types
    LaserAsciiParser, format_ascii  the ASCII line format ("D 0.3125" or "0.3125", metres)
    IldParser, encode_value       Micro-Epsilon ILD1320/1420-style 3-byte binary
    LaserReader                   reader thread on a pyserial port / URL
"""

from drivers.laser.ascii import LaserAsciiParser, format_ascii
from drivers.laser.ild import IldParser, encode_value
from drivers.laser.reader import LaserReader, make_parser
from drivers.laser.types import LaserReading

__all__ = ["IldParser", "LaserAsciiParser", "LaserReader", "LaserReading", "encode_value",
           "format_ascii", "make_parser"]

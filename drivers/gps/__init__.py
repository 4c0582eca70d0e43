"""GPS receivers: NMEA 0183 (RMC, VTG, GGA) and u-blox UBX NAV-PVT on a serial port.

    GpsReading, FixQuality, GpsSource   drivers.gps.types
    GpsParser                           incremental byte-stream parser (both protocols)
    GpsReader                           reader thread on a pyserial port / URL
"""

from drivers.gps.parser import GpsParser
from drivers.gps.reader import GpsReader
from drivers.gps.types import FixQuality, GpsReading, GpsSource

__all__ = ["FixQuality", "GpsParser", "GpsReader", "GpsReading", "GpsSource"]

"""Sensors on CAN: the wheel force transducer, and GNSS / laser where they report on CAN.

    WftReading                       drivers.can_sensors.types
    load_dbc(path)                   the DBC (path from the caller: configs/rigd.dbc)
    WftDecoder, GnssCanDecoder, LaserCanDecoder, CanSensorDecoder   frames -> readings
    CanSensorReader                  reader thread on a python-can bus
    wft_frames, gnss_frame, laser_frame   encoding (what the sensors send; the twins)
"""

from drivers.can_sensors.decode import (
    CanSensorDecoder,
    CanSensorError,
    GnssCanDecoder,
    LaserCanDecoder,
    SensorReading,
    WftDecoder,
    load_dbc,
)
from drivers.can_sensors.encode import gnss_frame, laser_frame, wft_frames
from drivers.can_sensors.reader import CanSensorReader
from drivers.can_sensors.types import WftReading

__all__ = [
    "CanSensorDecoder", "CanSensorError", "CanSensorReader", "GnssCanDecoder",
    "LaserCanDecoder", "SensorReading", "WftDecoder", "WftReading", "gnss_frame",
    "laser_frame", "load_dbc", "wft_frames",
]

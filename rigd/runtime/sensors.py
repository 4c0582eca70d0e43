"""The rig's other sensors (GPS, laser, wheel force transducer), wired from configuration.

Each sensor's `source` chooses where its readings come from:
- ``serial``: a reader thread on the port (`drivers.gps.GpsReader`,
  `drivers.laser.LaserReader`), parsing NMEA/UBX or ASCII/ILD;
- ``can``: frames on the daemon's bus, decoded through the DBC
  (`drivers.can_sensors.CanSensorDecoder`), fed by the daemon's one CAN receive thread;
- ``sim``: the simulated twins driven by the simulated scene (when available);
- ``off``: not read.

Every reading goes to the sinks (the recorder's /gps, /laser, /wft topics). Readers
never raise into the daemon: port failures are counted by the readers and reopened.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import cantools.database

from drivers.can_sensors import CanSensorDecoder, WftReading
from drivers.gps.types import GpsReading
from drivers.laser.types import LaserReading
from rigd.config import Config
from rigd.errors import ConfigError

log = logging.getLogger(__name__)

#: topic of the recording for each reading type
TOPIC_OF: dict[type, str] = {GpsReading: "/gps", LaserReading: "/laser", WftReading: "/wft"}

Sink = Callable[[str, Any], None]


class SensorHub:
    """Starts and stops the configured sensor readers; routes readings to `sink`."""

    def __init__(self, cfg: Config, db: cantools.database.Database, sink: Sink) -> None:
        self.cfg = cfg
        self._sink = sink
        self._readers: list[Any] = []
        self._lock = threading.Lock()
        self.readings: dict[str, int] = {"/gps": 0, "/laser": 0, "/wft": 0}
        self.sink_errors = 0
        s = cfg.sensors
        self.can_decoder: CanSensorDecoder | None = None
        on_can = {name: getattr(s, name).source == "can" for name in ("gps", "laser", "wft")}
        if any(on_can.values()):
            self.can_decoder = CanSensorDecoder(
                db, wft=on_can["wft"], gnss=on_can["gps"], laser=on_can["laser"]
            )
        self.unavailable: list[str] = []

    def start(self) -> None:
        s = self.cfg.sensors
        if s.gps.source == "serial":
            from drivers.gps.reader import GpsReader

            self._add(GpsReader(s.gps.url, baudrate=s.gps.baud, sink=self._deliver), "gps")
        if s.laser.source == "serial":
            from drivers.laser.reader import LaserReader

            self._add(
                LaserReader(s.laser.url, protocol=s.laser.protocol, baudrate=s.laser.baud,
                            sink=self._deliver),
                "laser",
            )
        for name in ("gps", "laser", "wft"):
            if getattr(s, name).source == "sim":
                # the simulated twins come with the simulated camera's scene; without
                # them the sensor is simply not read (said once, not an error)
                self.unavailable.append(name)
        if self.unavailable:
            log.info("simulated sensors not wired: %s", ", ".join(self.unavailable))

    def _add(self, reader: Any, name: str) -> None:
        try:
            reader.start()
        except Exception as err:  # SensorPortError and friends name the port
            raise ConfigError(self.cfg.source, f"sensors.{name}.url", str(err)) from err
        self._readers.append(reader)

    def feed_can(self, msg: can.Message) -> None:
        """A frame from the daemon's CAN receive thread."""
        if self.can_decoder is None:
            return
        reading = self.can_decoder.feed(msg, time.monotonic_ns())
        if reading is not None:
            self._deliver(reading)

    def _deliver(self, reading: Any) -> None:
        topic = TOPIC_OF.get(type(reading))
        if topic is None:
            return
        with self._lock:
            self.readings[topic] += 1
        try:
            self._sink(topic, reading)
        except Exception:
            self.sink_errors += 1
            if self.sink_errors == 1:
                log.exception("sensor reading sink failed")

    def stop(self) -> None:
        for r in self._readers:
            try:
                r.stop()
            except Exception:
                log.exception("stopping a sensor reader failed")
        self._readers.clear()

    def counters(self) -> dict[str, Any]:
        out: dict[str, Any] = {"readings": dict(self.readings)}
        for r in self._readers:
            out[getattr(r, "_name", "reader")] = r.counters()
        if self.can_decoder is not None:
            out["can"] = self.can_decoder.counters()
        return out

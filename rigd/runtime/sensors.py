"""The rig's other sensors (GPS, laser, wheel force transducer), wired from configuration.

Each sensor's `source` chooses where its readings come from:
- ``serial``: a reader thread on the port (`drivers.gps.GpsReader`,
  `drivers.laser.LaserReader`), parsing NMEA/UBX or ASCII/ILD;
- ``can``: frames on the daemon's bus, decoded through the DBC
  (`drivers.can_sensors.CanSensorDecoder`), fed by the daemon's one CAN receive thread;
- ``sim``: the simulated twins (`drivers.sim_sensors`) driven by the simulated camera's
  scene truth, through the same parsing code: GPS and laser bytes through a pty into
  the real readers (as from a serial device; pyserial `loop://` where no pty can be
  had, which costs a queue operation per byte), WFT frames onto the virtual CAN bus
  (decoded by the daemon's receive thread as if they came from the transducer);
- ``off``: not read.

Every reading goes to the sink (the recorder's /gps, /laser, /wft topics) and into the
traditional slip estimate (`rigd.reference.ReferenceSlip`, eq. 1, configured from
`[reference]` and `sensors.laser.mount_offset_m`), evaluated at each WFT sample and
recorded on /slip/reference. The laser's ILD scaling (`measuring_range_m`,
`start_of_range_m`) and mount offset go to the serial reader and to the simulated twin
alike, so the simulated rig's R_e is the scene's wheel-centre height whatever the offset.
Readers never raise into the daemon: port failures and garbage are counted by the readers
(`counters()`, kept after `stop()` for the run summary) and ports reopened.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import cantools.database

from drivers.camera.base import Camera
from drivers.can_sensors import CanSensorDecoder, WftReading
from drivers.gps.types import GpsReading
from drivers.laser.types import LaserReading
from rigd.config import Config
from rigd.errors import ConfigError
from rigd.reference import ReferenceConfig, ReferenceSlip

log = logging.getLogger(__name__)

#: topic of the recording for each reading type
TOPIC_OF: dict[type, str] = {GpsReading: "/gps", LaserReading: "/laser", WftReading: "/wft"}

Sink = Callable[[str, Any], None]


def reference_config(cfg: Config) -> ReferenceConfig:
    """eq. 1's configuration: `[reference]`, with R_e's offset from the laser's mount."""
    # [reference] holds ReferenceConfig's fields by the same names (a test keeps them so)
    return ReferenceConfig(laser_offset_m=cfg.sensors.laser.mount_offset_m,
                           **dataclasses.asdict(cfg.reference))


@dataclasses.dataclass(frozen=True, slots=True)
class _WheelTruth:
    """What the twins read of the truth, from the scene's kinematics alone."""

    vehicle_speed_m_s: float
    theta_rad: float
    wheel_centre_height_m: float
    fx_N: float  # named as drivers.sim's TruthRow
    fz_N: float


def _twin_truth(scene: Any) -> Callable[[float], Any]:
    """The twins' truth source: the kinematics state of the scene (a `drivers.sim` Scene
    or World) where it has one (the same values as `truth_at`, without the camera geometry
    that costs a third of it: contact point projection and image velocities), else
    `scene.truth_at`."""
    kinematics = getattr(scene, "kinematics", None) or getattr(
        getattr(scene, "world", None), "kinematics", None)
    state = getattr(kinematics, "state", None)
    if state is None:
        return scene.truth_at

    def truth_at(t_s: float) -> _WheelTruth:
        st = state(t_s)
        return _WheelTruth(st.speed_m_s, st.theta_rad, st.height_m, st.fx_n, st.fz_n)

    return truth_at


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
        # the simulated WFT sends real frames on the (virtual) bus: decoded like the real one
        on_can = {name: getattr(s, name).source == "can" for name in ("gps", "laser", "wft")}
        on_can["wft"] = s.wft.source in ("can", "sim")
        if any(on_can.values()):
            self.can_decoder = CanSensorDecoder(
                db, wft=on_can["wft"], gnss=on_can["gps"], laser=on_can["laser"]
            )
        self.unavailable: list[str] = []
        self.reference = ReferenceSlip(reference_config(cfg))
        self.references = 0
        self._db = db
        self._links: list[Any] = []
        self._link_of: dict[str, Any] = {}  # the simulated serial links by reader name
        self._runner: Any = None
        self._twin_bus: can.BusABC | None = None
        #: the readers' counters as they were when stopped (stop() drops the readers)
        self._final: dict[str, Any] = {}

    def start(self, camera: Camera | None = None) -> None:
        s = self.cfg.sensors
        if s.gps.source == "serial":
            from drivers.gps.reader import GpsReader

            self._add(GpsReader(s.gps.url, baudrate=s.gps.baud, sink=self._deliver), "gps")
        if s.laser.source == "serial":
            from drivers.laser.reader import LaserReader

            self._add(
                LaserReader(s.laser.url, protocol=s.laser.protocol, baudrate=s.laser.baud,
                            measuring_range_m=s.laser.measuring_range_m,
                            start_of_range_m=s.laser.start_of_range_m, sink=self._deliver),
                "laser",
            )
        sims = [n for n in ("gps", "laser", "wft") if getattr(s, n).source == "sim"]
        if sims:
            self._start_twins(sims, camera)

    def _start_twins(self, names: list[str], camera: Camera | None) -> None:
        from drivers.camera.sim import SimCamera

        if not isinstance(camera, SimCamera):
            # no simulated scene to drive them (e.g. a replay, whose recorded sensor
            # messages are replayed instead): said once, not an error
            self.unavailable.extend(names)
            log.info("simulated sensors %s not started: the camera is not simulated",
                     ", ".join(names))
            return
        from drivers.gps.reader import GpsReader
        from drivers.laser.reader import LaserReader
        from drivers.sim_sensors import LastTruth, SimGps, SimLaser, SimSensorRunner, SimWft

        s = self.cfg.sensors
        # the twins due at one instant share one evaluation of the scene's kinematics
        # (the camera's World where it has one: no renderer is built for the sensors)
        truth_at = LastTruth(_twin_truth(getattr(camera, "world", None) or camera.scene))
        twins: list[Any] = []
        if "gps" in names:
            link, port = self._new_link("gps")
            twins.append(SimGps(truth_at, link.write, protocol=s.gps.protocol))
            self._add(GpsReader(**port, sink=self._deliver), "gps")
        if "laser" in names:
            link, port = self._new_link("laser")
            laser = s.laser
            # the twin reports distance = wheel-centre height - offset, which the reference
            # adds back: the simulated R_e is the scene's, whatever the configured mount
            twins.append(SimLaser(truth_at, link.write, protocol=laser.protocol,
                                  mount_offset_m=laser.mount_offset_m,
                                  measuring_range_m=laser.measuring_range_m,
                                  start_of_range_m=laser.start_of_range_m))
            self._add(LaserReader(**port, protocol=laser.protocol,
                                  measuring_range_m=laser.measuring_range_m,
                                  start_of_range_m=laser.start_of_range_m,
                                  sink=self._deliver), "laser")
        if "wft" in names:
            can_cfg = self.cfg.can
            if can_cfg.interface != "virtual":
                # simulated forces must never reach a real bus
                raise ConfigError(self.cfg.source, "sensors.wft.source",
                                  "'sim' needs can.interface = 'virtual'")
            self._twin_bus = can.Bus(interface="virtual", channel=can_cfg.channel)
            twins.append(SimWft(truth_at, self._twin_bus, self._db))
        t0 = time.monotonic()
        # the scene's clock: seconds since the camera opened (its trigger time base)
        self._runner = SimSensorRunner(twins, clock=lambda: time.monotonic() - t0)
        self._runner.start()

    def _new_link(self, name: str) -> tuple[Any, dict[str, Any]]:
        """A byte link for a serial twin and how its reader reaches it (url or port)."""
        from drivers.sim_sensors import LoopLink, PtyLink

        try:
            link: Any = PtyLink()
            where: dict[str, Any] = {"url": link.url}
        except OSError as err:  # no ptys here (a container without /dev/pts)
            log.info("simulated %s through loop:// (no pty: %s)", name, err)
            link = LoopLink()
            where = {"port": link.port}
        self._links.append(link)
        self._link_of[name] = link
        return link, where

    def _add(self, reader: Any, name: str) -> None:
        try:
            reader.start()
        except Exception as err:  # SensorPortError and friends name the port
            raise ConfigError(self.cfg.source, f"sensors.{name}.url", str(err)) from err
        self._readers.append(reader)

    def drain_twin_bus(self) -> None:
        """Discard what the simulated WFT's bus received: python-can's virtual bus queues
        every frame on the channel for each bus, unbounded, and the twin only sends."""
        bus = self._twin_bus
        if bus is None:
            return
        for _ in range(10_000):
            if bus.recv(timeout=0) is None:
                return

    def feed_can(self, msg: can.Message) -> None:
        """A frame from the daemon's CAN receive thread."""
        if self.can_decoder is None:
            return
        reading = self.can_decoder.feed(msg, time.monotonic_ns())
        if reading is not None:
            self._deliver(reading)

    def replayed(self, reading: GpsReading | LaserReading | WftReading) -> None:
        """A reading from a recording (rigd replay): counted, recorded and fed to eq. 1
        exactly as a live one."""
        self._deliver(reading)

    def _deliver(self, reading: Any) -> None:
        topic = TOPIC_OF.get(type(reading))
        if topic is None:
            return
        ref = None
        with self._lock:  # readings arrive from the serial threads and the CAN thread
            self.readings[topic] += 1
            self.reference.add(reading)
            if isinstance(reading, WftReading):
                ref = self.reference.sample(reading.t_ns)
                self.references += 1
        try:
            self._sink(topic, reading)
            if ref is not None:
                self._sink("/slip/reference", ref)
        except Exception:
            self.sink_errors += 1
            if self.sink_errors == 1:
                log.exception("sensor reading sink failed")

    def stop(self) -> None:
        if self._runner is not None:
            self._runner.stop()
            self._runner = None
        if self._twin_bus is not None:
            self._twin_bus.shutdown()
            self._twin_bus = None
        for r in self._readers:
            try:
                r.stop()
            except Exception:
                log.exception("stopping a sensor reader failed")
        self._final = self._reader_counters()
        self._readers.clear()
        for link in self._links:
            link.close()
        self._links.clear()

    def _reader_counters(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for r in self._readers:
            name = getattr(r, "_name", "reader")
            out[name] = r.counters()
            link = self._link_of.get(name)
            if link is not None:  # bytes a twin could not write (its reader fell behind)
                out[name]["link_dropped_bytes"] = link.dropped_bytes
        return out

    def counters(self) -> dict[str, Any]:
        """Readings per topic, and each reader's port and parser counters (bytes, readings,
        bad checksums, bad lines, garbage bytes, ...); after `stop()`, their final values."""
        out: dict[str, Any] = {"readings": dict(self.readings), "reference": self.references}
        out.update(self._reader_counters() if self._readers else self._final)
        if self.can_decoder is not None:
            out["can"] = self.can_decoder.counters()
        return out

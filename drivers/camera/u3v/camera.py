"""`U3VCamera`: a USB3 Vision camera over pyusb (GenCP control, bulk stream, GenICam).

Open: find the camera by serial number, claim its interfaces, read the bootstrap
registers, load the GenICam file, apply the configuration (every value read back and
logged), then PayloadSize -> SIRM -> endpoint reset -> stream enable -> AcquisitionStart.
Close: the reverse.

Health: no frame within the deadline raises `CameraTimeout` and nothing else happens --
with a hardware trigger that means the trigger stopped, and restarting acquisition
would only lose the first frames when it returns. An unplug (ENODEV/EIO) releases the
interfaces and raises `CameraDisconnected`; the next reads poll for the same serial
number, re-bootstrap, re-apply the configuration and carry on (counted as reconnects).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import usb.core
import usb.util

from drivers.camera.base import Camera, CameraState, Frame
from drivers.camera.errors import (
    CameraDisconnected,
    CameraError,
    CameraProtocolError,
    CameraTimeout,
)
from drivers.camera.u3v import descriptors, stream
from drivers.camera.u3v.bootstrap import (
    TIMESTAMP_LATCH_BIT,
    Abrm,
    Bootstrap,
    link_alarm_message,
    read_bootstrap,
)
from drivers.camera.u3v.gencp import GenCP, is_disconnect
from drivers.camera.u3v.genicam_port import DEFAULT_CACHE_DIR, FeatureError, Features, load_xml
from drivers.camera.u3v.timemap import TimeMap

_log = logging.getLogger(__name__)

TRIGGER_SELECTOR_PREFERENCE = ("FrameStart", "ExposureStart")  # ExposureStart: older PGR


@dataclass(slots=True)
class _Session:
    """Everything that belongs to one connection to the device."""

    dev: Any
    eps: descriptors.Endpoints
    gencp: GenCP
    boot: Bootstrap | None = None
    features: Features | None = None
    reader: stream.StreamReader | None = None
    layout: stream.StreamLayout | None = None
    claimed: tuple[int, ...] = ()
    streaming: bool = False


class U3VCamera(Camera):
    """A USB3 Vision camera; keyword arguments mirror the `[camera.options]` TOML table.

    serial: the camera's serial number (None: the only camera on the bus).
    width/height/offset_x/offset_y: the sensor window (None: the full sensor).
    exposure_us, gain_db: fixed exposure and gain (None: leave the camera's setting).
    trigger: the trigger input ("Line0"); None for free-running (TriggerMode Off).
    trigger_activation: "RisingEdge" by default.
    chunks: enable Timestamp and FrameCounter chunk data when the camera offers it.
    fps: the trigger sets the frame rate; only used to pace the emulator's trigger.
    emulated: use an emulated Flea3 (`emulator`) instead of libusb; `emulator_scene`
        renders that scenario of `drivers.sim` instead of a moving pattern.
    backend / usb_backend: a pyusb backend object (tests inject an `EmulatorBackend`);
        the string "u3v" (the `[camera]` table's own key) is accepted and ignored.
    cache_dir: where GenICam files are cached (None: no cache).
    buffers: the most frame buffers in the pool, i.e. frames consumers may hold at once
        (allocated as needed); a frame arriving when all are held is dropped (underrun).
    latch_interval_s: how often the device clock is sampled for the time map.
    reconnect_poll_s, gencp_timeout_ms, max_transfer_bytes: transport tuning.

    Diagnostics: `counters()` (base counters plus completed, payload_incomplete,
    size_mismatch, block_id_gaps, underruns, trailer_errors, stream_resets, link_alarm,
    disconnects, latch_errors ...), `link_alarm`/`link_alarm_text`, `applied` (every
    feature value read back), `timemap.fit`.
    """

    backend = "u3v"

    def __init__(
        self,
        serial: str | int | None = None,
        *,
        width: int | None = None,
        height: int | None = None,
        offset_x: int = 0,
        offset_y: int = 0,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        trigger: str | None = "Line0",
        trigger_activation: str = "RisingEdge",
        chunks: bool = True,
        fps: float | None = None,
        emulated: bool = False,
        emulator_scene: str | None = None,
        backend: Any = None,
        usb_backend: Any = None,
        cache_dir: str | Path | None = DEFAULT_CACHE_DIR,
        buffers: int = 64,
        latch_interval_s: float = 1.0,
        reconnect_poll_s: float = 0.25,
        gencp_timeout_ms: int = 500,
        max_transfer_bytes: int = stream.MAX_SINGLE_TRANSFER,
        **unknown: Any,
    ) -> None:
        super().__init__()
        # the `[camera]` table carries `backend = "u3v"`; any other value is a pyusb backend
        if isinstance(backend, str):
            if backend != self.backend:
                raise ValueError(f"camera.backend {backend!r} given to the u3v driver")
            backend = None
        for key in ("name", "kind"):
            unknown.pop(key, None)
        if unknown:
            raise ValueError(f"camera: unknown u3v option(s): {', '.join(sorted(unknown))}")
        for key, value in (("width", width), ("height", height), ("exposure_us", exposure_us)):
            if value is not None and value <= 0:
                raise ValueError(f"camera.{key} must be > 0 (got {value})")
        if offset_x < 0 or offset_y < 0:
            raise ValueError("camera.offset_x/offset_y must be >= 0")
        if fps is not None and fps <= 0:
            raise ValueError(f"camera.fps must be > 0 (got {fps})")
        if buffers < 2:
            raise ValueError(f"camera.buffers must be >= 2 (got {buffers})")
        self.serial: str | None = None if serial is None else str(serial)
        self.width, self.height = width, height
        self.offset_x, self.offset_y = offset_x, offset_y
        self.exposure_us, self.gain_db = exposure_us, gain_db
        self.trigger = trigger
        self.trigger_activation = trigger_activation
        self.chunks = chunks
        self.fps = fps  # the trigger sets the rate; used only to pace the emulator's trigger
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.buffers = buffers
        self.latch_interval_s = latch_interval_s
        self.reconnect_poll_s = reconnect_poll_s
        self.gencp_timeout_ms = gencp_timeout_ms
        self.max_transfer_bytes = max_transfer_bytes
        self.emulator: Any = None
        self._usb_backend = usb_backend if usb_backend is not None else backend
        if emulated and self._usb_backend is None:
            from drivers.camera.u3v.emulator import EmulatedCamera, EmulatorBackend

            source = None
            if emulator_scene is not None:  # the synthetic contact patch instead of a pattern
                from drivers.camera.u3v.emulator import scene_source

                source = scene_source(emulator_scene, width or 640, height or 480)
            self.emulator = EmulatedCamera(self.serial or "13374201", source=source)
            self._usb_backend = EmulatorBackend(self.emulator)
        self._session: _Session | None = None
        self._opened = False  # between open() and close(), connected or not
        self._bound_serial: str | None = self.serial  # the camera we reconnect to
        self.timemap = TimeMap()
        self.applied: dict[str, Any] = {}  # feature -> value read back after configuration
        self.link_alarm = False
        self.link_alarm_text: str | None = None
        self.xml_from_cache: bool | None = None
        self._seq_offset = 0  # FrameCounter - block id, learned from chunked frames
        self._next_latch = 0.0
        self._ts_id: int | None = None  # chunk ids of ChunkTimestamp / ChunkFrameCounter
        self._fc_id: int | None = None
        #: the last frame's raw device timestamp (ticks), for diagnostics
        self.last_device_ticks: int | None = None

    # -- Camera hooks -----------------------------------------------------------------
    def _open(self) -> None:
        self._connect()
        self._opened = True
        if self.emulator is not None:
            self.emulator.start_trigger(self.fps or 100.0)

    def _close(self) -> None:
        self._opened = False
        if self.emulator is not None:
            self.emulator.stop_trigger()
        session, self._session = self._session, None
        if session is not None:
            self._stop(session)
            self._release(session)

    def _read_internal(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + timeout_s
        if not self._opened:
            raise CameraError(f"camera {self._bound_serial or '(any)'} is not open")
        if self._session is None:
            self._reconnect(deadline)
        session = self._session
        assert session is not None and session.reader is not None
        try:
            raw = session.reader.read(max(deadline - time.monotonic(), 0.001))
        except CameraTimeout as err:
            trig = f"is the hardware trigger on {self.trigger} running?" if self.trigger \
                else "is the camera free-running?"
            raise CameraTimeout(
                f"camera {self._bound_serial}: no frame within {timeout_s:.2f} s: {trig} "
                "(acquisition stays armed; not restarting)") from err
        except (usb.core.USBError, usb.core.NoBackendError) as err:
            if is_disconnect(err):
                self._lost(err)
            raise CameraProtocolError(f"camera {self._bound_serial}: USB error: {err}") from err
        if time.monotonic() >= self._next_latch:
            self._latch(session)
        return self._to_frame(raw)

    # -- frames -----------------------------------------------------------------------
    def _to_frame(self, raw: stream.RawFrame) -> Frame:
        if raw.frame_counter is not None:
            self._seq_offset = raw.frame_counter - raw.block_id
        seq = raw.block_id + self._seq_offset
        ticks = raw.chunk_timestamp if raw.chunk_timestamp is not None else raw.timestamp_ticks
        self.last_device_ticks = ticks
        self.timemap.bound(ticks, raw.t_host_ns)  # it was exposed before it arrived
        return Frame(seq, self.timemap.to_host_ns(ticks), raw.t_host_ns, raw.image, raw.status)

    def _latch(self, session: _Session) -> None:
        """One clock sample. A failure costs the sample, never the frame just read: a
        disconnect shows on the next stream read."""
        self._next_latch = time.monotonic() + self.latch_interval_s
        try:
            before = time.monotonic_ns()
            # the device latches while handling the write: its round trip brackets the latch
            session.gencp.write_u32(Abrm.TIMESTAMP_LATCH, TIMESTAMP_LATCH_BIT)
            after = time.monotonic_ns()
            ticks = session.gencp.read_u64(Abrm.TIMESTAMP)
        except (CameraError, usb.core.USBError, usb.core.NoBackendError) as err:
            self.count("latch_errors")
            _log.debug("camera %s: timestamp latch failed: %s", self._bound_serial, err)
            return
        if not self.timemap.add(ticks, before, after):
            self.count("latch_rejected")

    # -- connection -------------------------------------------------------------------
    def _connect(self) -> None:
        dev, info = descriptors.find_camera(self._bound_serial, self._usb_backend)
        self._bound_serial = info.serial
        eps = descriptors.endpoints(dev)
        session = _Session(dev, eps, GenCP(dev, eps.control_out, eps.control_in,
                                           timeout_ms=self.gencp_timeout_ms))
        try:
            try:
                dev.get_active_configuration()
            except usb.core.USBError:
                dev.set_configuration()
            for intf in (eps.control_intf, eps.stream_intf):
                usb.util.claim_interface(dev, intf)
                session.claimed += (intf,)
            self._bootstrap(session)
            self._configure(session)
            self._start(session)
        except BaseException as err:
            self._stop(session)  # best effort: do not leave it streaming into nothing
            self._release(session)
            if isinstance(err, (usb.core.USBError, usb.core.NoBackendError)):
                if is_disconnect(err):
                    raise CameraDisconnected(
                        f"camera {info.serial} went away while opening: {err}") from err
                raise CameraProtocolError(
                    f"camera {info.serial}: USB error: {err}{_usb_hint(err)}") from err
            raise
        self._session = session
        self._seq_offset = 0  # a new session may restart the device's counters

    def _bootstrap(self, session: _Session) -> None:
        boot = read_bootstrap(session.gencp)
        session.boot = boot
        self.timemap = TimeMap(float(boot.timestamp_increment_ns))
        alarm = link_alarm_message(boot)
        self.link_alarm, self.link_alarm_text = alarm is not None, alarm
        if alarm:
            _log.warning("%s", alarm)
            self.count("link_alarm")
        xml, cached = load_xml(session.gencp, boot.manifest_address, boot.model, self.cache_dir)
        try:
            session.features = Features.load(xml, session.gencp)
        except CameraProtocolError:
            if not cached:
                raise
            # a damaged cache file: read the device's own copy (and rewrite the cache)
            _log.warning("camera %s: cached GenICam file does not load; reading the device's",
                         boot.serial)
            self.count("xml_cache_bad")
            xml, cached = load_xml(session.gencp, boot.manifest_address, boot.model,
                                   self.cache_dir, use_cache=False)
            session.features = Features.load(xml, session.gencp)
        self.xml_from_cache = cached
        _log.info("camera %s %s serial %s, firmware %s, GenICam file %s", boot.manufacturer,
                  boot.model, boot.serial, boot.device_version,
                  "from cache" if cached else "read from the device")

    def _set(self, f: Features, name: str, value: Any) -> Any:
        got = f.set(name, value)
        self.applied[name] = got
        if isinstance(value, float) and isinstance(got, float):
            if abs(got - value) > 1e-3 * max(1.0, abs(value)):
                _log.warning("camera %s: %s = %r requested, camera took %r", self._bound_serial,
                             name, value, got)
        elif got != value:
            _log.warning("camera %s: %s = %r requested, camera took %r", self._bound_serial,
                         name, value, got)
        _log.info("camera %s: %s = %r", self._bound_serial, name, got)
        return got

    def _configure(self, session: _Session) -> None:
        f = session.features
        assert f is not None
        self.applied = {}
        f.execute("AcquisitionStop")  # a previous run may have left it streaming
        stream.set_stream_enable(session.gencp, self._sirm(session), False)
        if f.has("AcquisitionMode") and "Continuous" in f.entries("AcquisitionMode"):
            self._set(f, "AcquisitionMode", "Continuous")
        self._set(f, "PixelFormat", "Mono8")
        # offsets to 0 first so that any width/height fits, then the window
        self._set(f, "OffsetX", 0)
        self._set(f, "OffsetY", 0)
        self._set(f, "Width", self.width if self.width is not None else f.get("WidthMax"))
        self._set(f, "Height", self.height if self.height is not None else f.get("HeightMax"))
        self._set(f, "OffsetX", self.offset_x)
        self._set(f, "OffsetY", self.offset_y)
        if self.exposure_us is not None:
            self._set(f, "ExposureAuto", "Off")
            self._set(f, "ExposureTime", float(self.exposure_us))
        if self.gain_db is not None:
            self._set(f, "GainAuto", "Off")
            self._set(f, "Gain", float(self.gain_db))
        self._configure_trigger(f)
        self._configure_chunks(f)
        chunks = bool(self.applied.get("ChunkModeActive"))
        self._ts_id = f.chunk_id("ChunkTimestamp") if chunks else None
        self._fc_id = f.chunk_id("ChunkFrameCounter") if chunks else None

    def _configure_trigger(self, f: Features) -> None:
        offered = f.entries("TriggerSelector")
        selector = next((s for s in TRIGGER_SELECTOR_PREFERENCE if s in offered), None)
        if selector is None:
            raise FeatureError(
                f"camera {self._bound_serial}: TriggerSelector offers {offered}, none of "
                f"{', '.join(TRIGGER_SELECTOR_PREFERENCE)}")
        for other in offered:  # a trigger left armed by another program would fire too
            if other != selector:
                f.set("TriggerSelector", other)
                f.set("TriggerMode", "Off")
        self._set(f, "TriggerSelector", selector)
        self._set(f, "TriggerMode", "Off")  # source/activation can only change while off
        if self.trigger is None:
            return
        self._set(f, "TriggerSource", self.trigger)
        self._set(f, "TriggerActivation", self.trigger_activation)
        self._set(f, "TriggerMode", "On")

    def _configure_chunks(self, f: Features) -> None:
        if not f.has("ChunkModeActive"):
            if self.chunks:
                _log.warning("camera %s has no chunk data: frame counter from the block id, "
                             "timestamp from the leader", self._bound_serial)
            return
        if not self.chunks:
            self._set(f, "ChunkModeActive", False)  # it may be left on by another program
            return
        self._set(f, "ChunkModeActive", True)
        for name in ("Timestamp", "FrameCounter"):
            if name in f.entries("ChunkSelector"):
                f.set("ChunkSelector", name)
                self.applied[f"ChunkEnable[{name}]"] = f.set("ChunkEnable", True)
                _log.info("camera %s: ChunkEnable[%s] = %r", self._bound_serial, name,
                          self.applied[f"ChunkEnable[{name}]"])

    @staticmethod
    def _sirm(session: _Session) -> int:
        assert session.boot is not None
        return session.boot.sirm_address

    def _start(self, session: _Session) -> None:
        f = session.features
        assert f is not None
        payload = int(f.get("PayloadSize"))
        self.applied["PayloadSize"] = payload
        layout = stream.configure_sirm(session.gencp, self._sirm(session), payload,
                                       self.max_transfer_bytes)
        session.layout = layout
        stream.reset_endpoint(session.dev, session.eps.stream_in)
        stream.set_stream_enable(session.gencp, self._sirm(session), True)
        width, height = int(self.applied["Width"]), int(self.applied["Height"])
        session.reader = stream.StreamReader(
            session.dev, session.eps.stream_in, layout, width, height, self.count,
            buffers=self.buffers, chunk_ids=(self._ts_id, self._fc_id))
        for _ in range(3):  # a first clock fit before the first frame
            self._latch(session)
        session.streaming = True  # from here on, a failure must stop it again
        f.execute("AcquisitionStart")
        _log.info("camera %s streaming: payload %d bytes, transfers %s", self._bound_serial,
                  payload, layout.pieces)

    def _stop(self, session: _Session) -> None:
        if not session.streaming or session.features is None:
            return
        session.streaming = False
        try:
            session.features.execute("AcquisitionStop")
            stream.set_stream_enable(session.gencp, self._sirm(session), False)
        except (CameraError, usb.core.USBError, usb.core.NoBackendError) as err:
            _log.warning("camera %s: stopping failed (%s); releasing anyway",
                         self._bound_serial, err)

    def _release(self, session: _Session) -> None:
        """Release what was claimed; never raises (the device may be gone)."""
        for intf in session.claimed:
            with contextlib.suppress(usb.core.USBError, usb.core.NoBackendError):
                usb.util.release_interface(session.dev, intf)
        session.claimed = ()
        with contextlib.suppress(usb.core.USBError, usb.core.NoBackendError):
            usb.util.dispose_resources(session.dev)

    def _lost(self, err: BaseException) -> NoReturn:
        session, self._session = self._session, None
        if session is not None:
            self._release(session)
        self.state = CameraState.DISCONNECTED
        self.count("disconnects")
        _log.warning("camera %s disconnected (%s): will poll for it", self._bound_serial, err)
        raise CameraDisconnected(f"camera {self._bound_serial} disconnected: {err}") from err

    def _reconnect(self, deadline: float) -> None:
        """Poll for the same serial until `deadline`; re-bootstrap and reconfigure."""

        def connect() -> bool:
            self._connect()
            return self._session is not None

        self.poll_reconnect(
            deadline, connect, poll_s=self.reconnect_poll_s,
            still_gone=f"camera {self._bound_serial} still disconnected (polling for it)",
            back=f"camera {self._bound_serial} reconnected, configuration re-applied")

    # -- diagnostics ------------------------------------------------------------------
    def gencp_counters(self) -> dict[str, int]:
        s = self._session
        if s is None:
            return {}
        c = s.gencp.counters
        return {"transactions": c.transactions, "retries": c.retries,
                "pending_acks": c.pending_acks, "stale_acks": c.stale_acks}

    @property
    def session_gencp(self) -> GenCP | None:
        return None if self._session is None else self._session.gencp


def _usb_hint(err: BaseException) -> str:
    """What a user can do about the common USB errors."""
    code = getattr(err, "errno", None)
    if code == errno.EBUSY:
        return " (another program holds the camera: FlyCapture, a second rigd?)"
    if code == errno.EACCES:
        return " (no permission: install systemd/99-rigd-camera.rules, join group rigd)"
    return ""

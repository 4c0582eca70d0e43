"""Live view with rerun: the camera image with the measurement drawn on it, and time series.

    view = LiveView.from_option("", app="rigd")          # gRPC server for a viewer
    view = LiveView.from_option("run.rrd", app="rigd")   # or a file `rerun run.rrd` opens
    view.log_sample(sample, estimator.last_debug, image)  # every sample (cheap)
    view.log_sensor("/wft", reading)                      # WFT, laser, GPS, reference slip
    view.close()

Entities (what the blueprint lays out):
    camera/image            the frame (every `every_n`-th one only: images are the cost)
    camera/keypoints        matched points in the later frame, class ids 0 outlier (green),
                            1 tyre (red), 2 road (blue), from the annotation context
    camera/motion           arrows from the earlier to the later position of each match
    camera/contact          the contact row R_y; camera/window, camera/road_region boxes
    slip/camera, slip/traditional                   slip ratio (SAE sign), camera and eq. 1
    speed_px_s/tyre, speed_px_s/road                camera image velocities at the contact
    speed_m_s/gps, speed_m_s/omega_re               vehicle speed, omega * R_e
    contact/y_px, radius/laser_m                    contact row and R_e from the laser
    force/fx_n, force/fy_n, force/fz_n              wheel force transducer

Time: timeline ``time`` is the message's own ``t_ns`` (host monotonic, or the camera's
clock for frames) as a duration; camera entities also carry the ``frame`` sequence.
rerun keeps the time per thread, so the sensor threads and the ordered stage can log
concurrently.

Cost: `log_sample` is a handful of scalars (tens of µs); an image is a memcpy into
rerun's batcher (or a JPEG encode with `jpeg_quality`), so images are decimated and the
overlay is drawn only with the image. `scripts/bench_view.py` measures both. Logging
never raises into the caller: an error is counted (`errors`) and logged once.

The served view is a Rerun relay in this process (`serve_relay`; `serve_grpc` before
rerun renamed it), which buffers up to `server_memory_limit` for late viewers. It listens
on ``[view] bind`` (127.0.0.1 by default: this computer, or through an SSH tunnel;
0.0.0.0 for a viewer elsewhere on a trusted rig network). rerun versions without a relay
(0.41) listen on every interface whatever it says: keep the view off in the service
(``[view] mode = "off"``) unless the rig network is trusted.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from rigd.errors import InputError
from rigd.measure.clustering import Label
from rigd.measure.estimator import PairDebug, SlipEstimator
from rigd.measure.types import SlipSample

log = logging.getLogger(__name__)

Image = npt.NDArray[np.uint8]

TIMELINE = "time"
FRAME_TIMELINE = "frame"
DEFAULT_EVERY_N = 5
DEFAULT_GRPC_PORT = 9876
DEFAULT_SERVER_MEMORY = "512MiB"
DEFAULT_BIND = "127.0.0.1"  # the served view: this computer only, unless [view] bind says

# Same colours as the paper's Figure 3 and rigd.plots (tyre red, road blue, outliers green).
_CLASS_INFO: tuple[tuple[Label, str, tuple[int, int, int]], ...] = (
    (Label.OUTLIER, "outlier", (44, 160, 44)),
    (Label.TYRE, "tyre", (214, 39, 40)),
    (Label.ROAD, "road", (31, 119, 180)),
)

# entity path -> (legend name, colour)
_SERIES: dict[str, tuple[str, tuple[int, int, int]]] = {
    "slip/camera": ("camera (DIC)", (214, 39, 40)),
    "slip/traditional": ("traditional (eq. 1)", (60, 60, 60)),
    "speed_px_s/tyre": ("tyre (camera)", (214, 39, 40)),
    "speed_px_s/road": ("road (camera)", (31, 119, 180)),
    "speed_m_s/gps": ("vehicle (GPS)", (31, 119, 180)),
    "speed_m_s/omega_re": ("omega * R_e", (214, 39, 40)),
    "contact/y_px": ("contact row R_y", (148, 103, 189)),
    "radius/laser_m": ("R_e (laser)", (140, 86, 75)),
    "force/fx_n": ("Fx", (214, 39, 40)),
    "force/fy_n": ("Fy", (44, 160, 44)),
    "force/fz_n": ("Fz", (31, 119, 180)),
}


def blueprint() -> rrb.Blueprint:
    """Camera on the left, the time series stacked on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="camera", name="camera: tyre red, road blue, outlier green"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="slip", name="slip ratio (camera vs eq. 1)"),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="speed_px_s", name="image speed [px/s]"),
                    rrb.TimeSeriesView(origin="speed_m_s", name="speed [m/s]"),
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="contact", name="contact row [px]"),
                    rrb.TimeSeriesView(origin="radius", name="R_e laser [m]"),
                ),
                rrb.TimeSeriesView(origin="force", name="WFT forces [N]"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


@dataclass(frozen=True, slots=True)
class ViewCounters:
    frames_offered: int
    images_logged: int
    samples_logged: int
    sensor_logged: int
    errors: int


def _serve(stream: rr.RecordingStream, port: int, bind_ip: str) -> str:
    """Serve `stream` to viewers on `bind_ip`:`port`; its URL. rerun >= 0.47 calls it a
    relay (and warns, deprecated, on the old name)."""
    serve_relay = getattr(stream, "serve_relay", None)
    if serve_relay is not None:
        return str(serve_relay(bind_ip=bind_ip, grpc_port=port,
                               default_blueprint=blueprint(),
                               server_memory_limit=DEFAULT_SERVER_MEMORY))
    return str(stream.serve_grpc(grpc_port=port, default_blueprint=blueprint(),
                                 server_memory_limit=DEFAULT_SERVER_MEMORY))


class LiveView:
    """One rerun recording stream fed by the measurement (see the module docstring).

    Use `from_option` (CLI) or `from_config` (the daemon's ``[view]``); the constructor
    takes an already connected stream (tests may pass a memory or file stream).
    """

    def __init__(self, stream: rr.RecordingStream, *, every_n: int = DEFAULT_EVERY_N,
                 jpeg_quality: int | None = None, target: str = "") -> None:
        if every_n < 1:
            raise ValueError(f"live view every_n must be >= 1, got {every_n}")
        if jpeg_quality is not None and not 1 <= jpeg_quality <= 100:
            raise ValueError(f"live view jpeg_quality must be 1..100, got {jpeg_quality}")
        self.stream = stream
        self.every_n = every_n
        self.jpeg_quality = jpeg_quality
        #: where the data goes: the gRPC URL or the .rrd path
        self.target = target
        self._frames = 0
        self._images = 0
        self._samples = 0
        self._sensor = 0
        self._errors = 0
        self._closed = False
        self._log_static()

    # -- construction ------------------------------------------------------------------
    @classmethod
    def from_option(cls, option: str | None, app: str = "rigd", *,
                    every_n: int = DEFAULT_EVERY_N, jpeg_quality: int | None = None,
                    grpc_port: int | None = None, bind_ip: str = DEFAULT_BIND) -> LiveView:
        """``""``/None/``"serve"``: gRPC server (port 9876); ``FILE.rrd``: save to FILE.

        InputError for anything else (naming the option) or an unwritable file.
        """
        if every_n < 1:
            raise InputError(f"live view: show every N-th image needs N >= 1, got {every_n}")
        stream = rr.RecordingStream(application_id=app)
        if not option or option == "serve":
            port = grpc_port or DEFAULT_GRPC_PORT
            _check_port_free(port, bind_ip)
            url = _serve(stream, port, bind_ip)
            log.info("live view: connect a viewer with `rerun %s`", url)
            return cls(stream, every_n=every_n, jpeg_quality=jpeg_quality, target=url)
        path = Path(option)
        if path.suffix.lower() != ".rrd":
            raise InputError(f"--view {option}: give a FILE.rrd to save, or nothing to serve")
        if not path.parent.is_dir():
            raise InputError(f"{path}: directory {path.parent} does not exist")
        try:
            stream.save(path, default_blueprint=blueprint())
        except Exception as err:  # rerun raises its own error types for I/O problems
            raise InputError(f"{path}: cannot write the live view: {err}") from err
        return cls(stream, every_n=every_n, jpeg_quality=jpeg_quality, target=str(path))

    @classmethod
    def from_config(cls, view: Any, app: str = "rigd") -> LiveView | None:
        """From `rigd.config.ViewConfig` (mode off/serve/save, every_n, file, bind); None if
        off."""
        mode = str(view.mode)
        if mode == "off":
            return None
        option = "" if mode == "serve" else str(view.file)
        return cls.from_option(option, app, every_n=int(view.every_n),
                               bind_ip=str(view.bind))

    def _log_static(self) -> None:
        s = self.stream
        s.log("camera", rr.AnnotationContext(
            [rr.AnnotationInfo(id=int(label), label=name, color=colour)
             for label, name, colour in _CLASS_INFO]), static=True)
        for path, (name, colour) in _SERIES.items():
            s.log(path, rr.SeriesLines(names=name, colors=[colour], widths=1.5), static=True)

    # -- counters ----------------------------------------------------------------------
    @property
    def counters(self) -> ViewCounters:
        return ViewCounters(self._frames, self._images, self._samples, self._sensor,
                            self._errors)

    def _failed(self, what: str, err: Exception) -> None:
        self._errors += 1
        if self._errors == 1:  # once: a broken viewer must not flood the daemon's log
            log.warning("live view: %s failed: %s (further errors only counted)", what, err)

    def _time(self, t_ns: int, frame: int | None = None) -> None:
        self.stream.set_time(TIMELINE, duration=np.timedelta64(int(t_ns), "ns"))
        if frame is not None:
            self.stream.set_time(FRAME_TIMELINE, sequence=int(frame))

    def _scalar(self, path: str, value: float) -> None:
        # NaN (not measured) is left out: a gap in the line, not a zero
        if math.isfinite(value):
            self.stream.log(path, rr.Scalars([value]))

    # -- frames ------------------------------------------------------------------------
    def wants_image(self) -> bool:
        """Count one frame offered; True for every `every_n`-th (the decimation)."""
        keep = self._frames % self.every_n == 0
        self._frames += 1
        return keep

    def log_frame(self, t_ns: int, image: Image, debug: PairDebug | None = None,
                  frame: int | None = None, *, decimated: bool = False) -> bool:
        """Every `every_n`-th call logs the image and, if `debug` is given, its overlay
        (`decimated`: the caller already asked `wants_image`, log it).

        `debug` must belong to this frame (its ``frame1``); returns True if logged.
        """
        if self._closed:
            return False
        if not decimated and not self.wants_image():
            return False
        try:
            self._time(t_ns, frame)
            img = rr.Image(image, color_model="L" if image.ndim == 2 else "BGR")
            if self.jpeg_quality is not None:
                self.stream.log("camera/image", img.compress(jpeg_quality=self.jpeg_quality))
            else:
                self.stream.log("camera/image", img)
            if debug is not None:
                self._log_overlay(debug, width_px=int(image.shape[1]))
            else:
                self.stream.log("camera/keypoints", rr.Clear(recursive=False))
                self.stream.log("camera/motion", rr.Clear(recursive=False))
            self._images += 1
            return True
        except Exception as err:
            self._failed("image", err)
            return False

    def _log_overlay(self, pair: PairDebug, width_px: int) -> None:
        s = self.stream
        m = pair.matches
        ids = np.asarray(pair.labels, np.uint16)
        s.log("camera/keypoints", rr.Points2D(m.p1, class_ids=ids, radii=2.0))
        s.log("camera/motion", rr.Arrows2D(origins=m.p0, vectors=m.p1 - m.p0, class_ids=ids,
                                          radii=0.5))
        y = float(pair.contact_y_px)
        s.log("camera/contact", rr.LineStrips2D([[(0.0, y), (float(width_px), y)]],
                                                colors=[(255, 0, 0)], radii=1.0,
                                                labels="contact R_y"))
        for path, (y0, y1), colour in (("camera/window", pair.window_rows_px, (255, 220, 0)),
                                       ("camera/road_region", pair.road_rows_px, (255, 160, 0))):
            s.log(path, rr.Boxes2D(mins=[(0.0, float(y0))],
                                   sizes=[(float(width_px), float(y1) - float(y0))],
                                   colors=[colour], labels=path.split("/")[1]))

    # -- samples -----------------------------------------------------------------------
    def log_sample(self, sample: SlipSample, debug: PairDebug | None = None,
                   image: Image | None = None, *, decimated: bool = False) -> None:
        """The sample's scalars; with `image`, also `log_frame` (decimated, unless the
        caller did it: `decimated`).

        `debug` is drawn only if it is the pair of this sample (``frame1 == sample.frame``):
        the estimator keeps its last pair when a later one fails.
        """
        if self._closed:
            return
        try:
            self._time(sample.t_ns, sample.frame)
            if sample.valid:
                self._scalar("slip/camera", sample.slip)
            self._scalar("speed_px_s/tyre", sample.v_tyre_px_s)
            self._scalar("speed_px_s/road", sample.v_road_px_s)
            self._scalar("contact/y_px", sample.contact_y_px)
            self._samples += 1
        except Exception as err:
            self._failed("sample", err)
        if image is not None:
            pair = debug if debug is not None and debug.frame1 == sample.frame else None
            self.log_frame(sample.t_ns, image, pair, sample.frame, decimated=decimated)

    # -- reference sensors -------------------------------------------------------------
    def log_reference(self, ref: Any) -> None:
        """A `rigd.reference.ReferenceSample` or a /slip/reference dict (eq. 1)."""
        self._sensor_log("reference", ref, self._reference)

    def log_wft(self, reading: Any) -> None:
        """A `WftReading` or a /wft dict: the forces."""
        self._sensor_log("wft", reading, self._wft)

    def log_laser(self, reading: Any) -> None:
        self._sensor_log("laser", reading, self._laser)

    def log_gps(self, reading: Any) -> None:
        self._sensor_log("gps", reading, self._gps)

    def log_sensor(self, topic: str, obj: Any) -> None:
        """Route a recording topic's object (/wft, /laser, /gps, /slip/reference); other
        topics are ignored (the daemon's sensor sink and replay forward everything)."""
        fn = {"/wft": self.log_wft, "/laser": self.log_laser, "/gps": self.log_gps,
              "/slip/reference": self.log_reference}.get(topic)
        if fn is not None:
            fn(obj)

    def _sensor_log(self, what: str, obj: Any, fn: Any) -> None:
        if self._closed:
            return
        try:
            t_ns = _field(obj, "t_ns")
            if t_ns is None or not math.isfinite(t_ns):
                return
            self._time(int(t_ns))
            fn(obj)
            self._sensor += 1
        except Exception as err:
            self._failed(what, err)

    def _reference(self, ref: Any) -> None:
        if _field(ref, "valid"):
            self._scalar("slip/traditional", _num(ref, "slip"))
        omega, r_e = _num(ref, "omega_rad_s"), _num(ref, "r_e_m")
        self._scalar("speed_m_s/omega_re", omega * r_e)

    def _wft(self, reading: Any) -> None:
        self._scalar("force/fx_n", _num(reading, "fx_n"))
        self._scalar("force/fy_n", _num(reading, "fy_n"))
        self._scalar("force/fz_n", _num(reading, "fz_n"))

    def _laser(self, reading: Any) -> None:
        if _field(reading, "valid") is not False:
            self._scalar("radius/laser_m", _num(reading, "distance_m"))

    def _gps(self, reading: Any) -> None:
        if _field(reading, "valid") is not False:
            self._scalar("speed_m_s/gps", _num(reading, "speed_m_s"))

    # -- end ---------------------------------------------------------------------------
    def close(self) -> None:
        """Flush and end the stream (a file gets its footer; the gRPC server stops)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.stream.flush()
            self.stream.disconnect()
        except Exception as err:
            self._failed("close", err)


def _check_port_free(port: int, bind_ip: str) -> None:
    """rerun only logs an error when the port is taken (and then serves nothing): check
    first, so the caller gets an InputError naming the port."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((bind_ip, port))  # where the relay will listen
        except OSError as err:
            raise InputError(f"live view: gRPC port {port} on {bind_ip} is not free, or "
                             f"not an address of this computer ([view] bind): {err}") from err


def _field(obj: Any, name: str) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name)
    return getattr(obj, name, None)


def _num(obj: Any, name: str) -> float:
    v = _field(obj, name)
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


class TappedEstimator(SlipEstimator):
    """A `SlipEstimator` that remembers the last image it extracted (for `rigd analyze
    --view`: `rigd.analysis.analyze` calls `extract` then `update` frame by frame, and its
    `on_sample` callback gets only the sample)."""

    last_image: Image | None = None

    def extract(self, image: Image) -> Any:
        self.last_image = image
        return super().extract(image)


@dataclass(frozen=True, slots=True)
class _SampleItem:
    sample: SlipSample
    debug: PairDebug | None
    image: Image | None  # only for the frames the decimation keeps


@dataclass(frozen=True, slots=True)
class _SensorItem:
    topic: str
    reading: Any


class LiveViewPublisher:
    """The daemon's publisher (`rigd.runtime.pipeline.Publisher`) and sensor sink.

    `publish` runs on the ordered stage right after the estimator's `update` of the same
    frame, so `estimator.last_debug` is that frame's pair (PairDebug is immutable, so it
    can be handed on). The caller's cost is the decimation decision and a `put` on a
    bounded drop-oldest queue (`queue_depth`, drops counted in `dropped`); a thread of its
    own does the rerun calls, so a slow viewer or disk never holds up CAN or the recorder.
    """

    def __init__(self, view: LiveView, estimator: Any = None, *,
                 queue_depth: int = 256) -> None:
        from rigd.runtime.frame_queue import FrameQueue

        self.view = view
        self.estimator = estimator
        self._queue: FrameQueue[_SampleItem | _SensorItem] = FrameQueue(queue_depth)
        self._thread = threading.Thread(target=self._run, name="rigd-live-view", daemon=True)
        self._thread.start()

    @classmethod
    def from_config(cls, view_cfg: Any, estimator: Any = None,
                    app: str = "rigd") -> LiveViewPublisher | None:
        """From ``[view]`` (`rigd.config.ViewConfig`); None when the mode is "off"."""
        view = LiveView.from_config(view_cfg, app)
        return None if view is None else cls(view, estimator)

    @property
    def dropped(self) -> int:
        """Items shed because the view's thread fell behind."""
        return self._queue.stats().dropped

    def publish(self, out: Any) -> None:
        frame = out.frame
        sample: SlipSample = out.sample
        image = debug = None
        if frame is not None and self.view.wants_image():
            image = frame.image
            last = getattr(self.estimator, "last_debug", None)
            debug = last if last is not None and last.frame1 == sample.frame else None
        self._queue.put(_SampleItem(sample, debug, image))

    def sensor(self, topic: str, reading: Any) -> None:
        """For the daemon's sensor sink and replay's forwarding (any thread)."""
        self._queue.put(_SensorItem(topic, reading))

    def _run(self) -> None:
        from rigd.runtime.frame_queue import QueueClosed

        while True:
            try:
                item = self._queue.get(timeout_s=0.5)
            except QueueClosed:
                return
            if isinstance(item, _SampleItem):
                self.view.log_sample(item.sample, item.debug, item.image, decimated=True)
            elif isinstance(item, _SensorItem):
                self.view.log_sensor(item.topic, item.reading)

    def close(self, timeout_s: float = 5.0) -> None:
        """Drain what is queued, stop the thread, close the view. Safe to call twice."""
        self._queue.close()
        self._thread.join(timeout_s)
        self.view.close()

"""The daemon: builds camera, estimator, CAN, recorder and health from a `Config` and runs.

    Daemon(config).run(duration_s=None) -> RunSummary

`run` returns when `duration_s` has passed, `request_stop()` was called (the `rigd run`
command's SIGINT/SIGTERM handlers do that), or a finite camera (replay) ran out. Stopping
is orderly: the acquisition thread ends, the queued frames are processed and published,
then the recorder finishes its file, then CAN closes.

Besides the pipeline's threads the daemon runs one health loop: RigdStatus at
`can.status_hz`, sd_notify (READY once the camera streams, WATCHDOG only while frames
arrive and CAN sends succeed, STATUS with fps and drops), the once-a-second diagnostics in
the recording, and the live readout (one refreshed line on a tty, else a log line per
second on the `rigd.status` logger).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can

from drivers.camera import open_camera
from drivers.camera.base import Camera
from drivers.camera.errors import BackendUnavailable, CameraError
from drivers.cpu_affinity import allowed_cpus, cpu_list, pin_process, restore
from drivers.gc_freeze import freeze_startup_objects, thaw
from rigd.canbus.error_frames import BusState, BusStateTracker
from rigd.canbus.link_state import LinkState, LinkStateError, LinkStatePoller
from rigd.config import Config, to_dict
from rigd.errors import ConfigError, InputError, RigdError
from rigd.runtime.health import (
    HealthMonitor,
    HealthSnapshot,
    Percentiles,
    SdNotifier,
    status_text,
)
from rigd.runtime.pipeline import Estimator, Pipeline, PipelineOptions, Publisher
from rigd.runtime.replay import reading_from_record

log = logging.getLogger(__name__)
status_log = logging.getLogger("rigd.status")


_M_ARENA_MAX = -8  # glibc mallopt parameter (malloc.h)


def limit_malloc_arenas(n: int = 2) -> bool:
    """Cap glibc's malloc arenas (as MALLOC_ARENA_MAX=n would) before threads start.

    Every thread that allocates (camera, pool workers, ordered stage, writer, sensors)
    otherwise gets an arena of its own, and 300 kB frames freed by another thread than
    the one that allocated them fragment them: RSS crept up by ~1 MiB/s in a 60 s bench
    with no Python-level growth (tracemalloc flat); with two arenas it stays flat.
    Returns False where it cannot be done (not glibc).
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        return bool(libc.mallopt(_M_ARENA_MAX, n))
    except (OSError, AttributeError):
        return False


def rss_bytes() -> int:
    """Resident memory of this process (Linux /proc), 0 where unknown."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return 0
    return pages * os.sysconf("SC_PAGE_SIZE")


@dataclass(frozen=True, slots=True)
class RunSummary:
    duration_s: float
    frames: int
    samples: int
    valid: int
    queue_drops: int
    seq_gaps: int
    stalls: int
    disconnects: int
    bad_frames: int
    stale: int  # valid samples sent invalid (STALE): older than can.max_sample_age_s
    can_sent: int
    can_failed: int
    status_sent: int
    latency_ms: Percentiles  # frame received -> slip sent, every frame of the run
    stage_ms: dict[str, Percentiles]  # the last frames (the health monitor's window)
    recordings: tuple[Path, ...]
    recorder: dict[str, Any] = field(default_factory=dict)
    rss_start_bytes: int = 0
    rss_end_bytes: int = 0
    #: a pipeline thread died (a bug): the run ended early and must not look successful
    error: str | None = None
    #: `SensorHub.counters()` at the end: readings per topic, each reader's garbage counts
    sensors: dict[str, Any] = field(default_factory=dict)
    #: the camera's own counters at the end (`Camera.counters()`): why frames were missed
    camera: dict[str, int] = field(default_factory=dict)
    #: the bus's receive side (`Daemon.can_rx`): frames, error frames, receive failures
    can_rx: dict[str, int] = field(default_factory=dict)
    #: the controller's state from its error frames (`BusStateTracker.as_dict`)
    can_bus: dict[str, Any] = field(default_factory=dict)
    #: frames sent unmeasured (BOOTSTRAPPING) while a bootstrapping pair ran aside
    unmeasured: int = 0
    #: frames sent unmeasured (OVERLOAD): they waited longer than pipeline.shed_after_s
    #: for their turn, or their sample longer than can.max_sample_age_s
    overload: int = 0
    #: invalid samples by reason name: a measurement's BAD_FRAME as well as the camera's
    invalid_by_reason: dict[str, int] = field(default_factory=dict)
    #: where the processes ran (`CpuSplit.describe`; empty: not isolated)
    cpus: str = ""

    @property
    def fps(self) -> float:
        return self.frames / self.duration_s if self.duration_s > 0 else 0.0

    @property
    def drops(self) -> int:
        return self.queue_drops + self.seq_gaps


#: A real lens left uncalibrated bends the road's plane motion away from a homography:
#: the random scenes measured so (seeds 1-20) stayed 98.6 % valid, but with RMS errors to
#: 3.6 slip points and a valid sample 5.4 points off where k1 was -0.2 to -0.3.
_NO_CALIBRATION = ("%s: [calibration] file is empty: frames are measured without "
                   "undistortion, and a distorted lens makes valid samples several slip "
                   "points wrong; make one with `rigd calibrate`")


@dataclass(frozen=True, slots=True)
class CpuSplit:
    """The measurement process's CPU, and the others for the rest of the rig."""

    measure: frozenset[int]
    rest: frozenset[int]

    def describe(self) -> str:
        return (f"measurement process on CPU {cpu_list(self.measure)} alone, the rest of "
                f"the rig on {cpu_list(self.rest)}")


def plan_cpu_split(cfg: Config) -> CpuSplit | None:
    """`[pipeline] isolate_measure`: the CPU of the measurement process and those of the
    rest, from the CPUs this process may run on; None (logged) where there is nothing to
    split (one CPU, no affinities on this platform, or the measurement in-process).
    ConfigError naming `pipeline.measure_cpu` if that CPU is not one of them."""
    p = cfg.pipeline
    if not (p.isolate_measure and p.measure_process):
        return None
    allowed = allowed_cpus()
    if len(allowed) < 2:
        log.info("[pipeline] isolate_measure: this process may run on %s CPU(s) (%s): "
                 "the measurement process shares it", len(allowed) or "no known",
                 cpu_list(allowed))
        return None
    cpu = max(allowed) if p.measure_cpu < 0 else p.measure_cpu
    if cpu not in allowed:
        raise ConfigError(cfg.source, "pipeline.measure_cpu",
                          f"CPU {cpu} is not one this process may run on "
                          f"({cpu_list(allowed)}); -1 picks the highest of them")
    return CpuSplit(frozenset({cpu}), allowed - {cpu})


def build_estimator(cfg: Config, *, lossless: bool = False,
                    cpus: frozenset[int] | None = None) -> Estimator:
    """The measurement's stateful estimator, configured from `[measure]` and `[calibration]`:
    in a process of its own (`[pipeline] measure_process`, started here; on `cpus` if
    given) or in this one. Live, its bootstrapping pairs run beside the stream
    (`[pipeline] bootstrap_aside`); `lossless` (replay --fast): every frame measured in
    turn, the output deterministic."""
    from rigd.measure.config import MeasureConfig

    measure = MeasureConfig.from_mapping(dict(cfg.measure.overrides), cfg.source, "measure")
    calibration = None
    if cfg.calibration.file:
        calibration = load_calibration(cfg)
    elif cfg.camera.backend != "sim":
        log.warning(_NO_CALIBRATION, cfg.source)
    aside = cfg.pipeline.bootstrap_aside and not lossless
    if cfg.pipeline.measure_process:
        from rigd.runtime.measure_process import MeasureProcess

        # One OpenCV thread: the estimator runs its OpenCV work on its own two threads
        # beside the ordered one; OpenCV's pool on top only added CPU (~10 % of the
        # child's, waking its workers for small calls) on the rig's two busy cores.
        return MeasureProcess(measure, calibration, workers=cfg.pipeline.workers,
                              debug=cfg.view.mode != "off", cv_threads=1,
                              nice=cfg.pipeline.measure_nice, cpus=cpus,
                              overlap=cfg.pipeline.measure_overlap,
                              bootstrap_aside=aside).start()
    # imported only here: with the measurement process, this process never loads the
    # estimator's compiled kernels
    from rigd.measure.bootstrap_aside import BootstrapAside
    from rigd.measure.estimator import SlipEstimator

    est = SlipEstimator(measure, calibration)
    return BootstrapAside(est) if aside else est


def load_calibration(cfg: Config) -> Any:
    """The `[calibration] file` of `cfg`; ConfigError naming the file and key."""
    from rigd.measure.undistort import Calibration

    try:
        return Calibration.load(cfg.calibration.file)
    except RigdError as err:
        raise ConfigError(cfg.source, "calibration.file", str(err)) from err
    except (OSError, ValueError, KeyError) as err:
        raise ConfigError(cfg.source, "calibration.file",
                          f"{cfg.calibration.file}: {err}") from err


def with_sim_duration(cfg: Config, duration_s: float | None) -> Config:
    """For a run of known length on the simulated camera, make the scene that long.

    drivers.sim precomputes the wheel's kinematics over the scene's duration; past it each
    query integrates on from its last answer (constant cost, kinematics/_integral). A
    scene as long as the run keeps every query in the table, the cheaper path; the
    scenario's profiles hold their last values either way, so only the speed changes.
    An explicit `duration_s` in [camera.options] is kept.
    """
    if cfg.camera.backend != "sim" or duration_s is None or "duration_s" in cfg.camera.options:
        return cfg
    options = dict(cfg.camera.options)
    options["duration_s"] = float(duration_s) + 5.0
    return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, options=options))


def build_camera(cfg: Config) -> Camera:
    """The configured camera, created (not opened). Creating one only checks its options
    (no device is touched yet), so any refusal is a configuration error: it names the
    file and the key instead of ending in a traceback."""
    try:
        return open_camera(cfg.camera.backend, **cfg.camera.options)
    except BackendUnavailable as err:
        raise ConfigError(cfg.source, "camera.backend", str(err)) from err
    except (TypeError, ValueError, KeyError, CameraError) as err:
        # a misspelt or unsupported option (TypeError, a backend's own check), a bad value
        raise ConfigError(cfg.source, "camera.options", str(err)) from err


class Daemon:
    """Everything `rigd run` runs. Build with a `Config`; components can be injected."""

    def __init__(
        self,
        config: Config,
        *,
        camera: Camera | None = None,
        estimator: Estimator | None = None,
        can_log: str | None = None,
        record_dir: str | None = None,
        record_prefix: str = "rigd",
        lossless: bool = False,
        readout: IO[str] | None = None,
        notifier: SdNotifier | None = None,
        extra_publishers: list[Publisher] | None = None,
        recorder_open_file: Callable[[Path], IO[bytes]] | None = None,
        bus_opener: Callable[[], can.BusABC] | None = None,
        link_reader: Callable[[], LinkState] | None = None,
    ) -> None:
        self.config = config
        self._camera = camera
        self._estimator = estimator
        self._can_log_path = can_log if can_log is not None else (config.can.log_file or None)
        self._record_dir = record_dir
        self._record_prefix = record_prefix
        self._lossless = lossless
        #: rigd replay's sensor messages: readings replayed, malformed ones skipped, and
        #: the recorded reference samples left out (eq. 1 recomputes them)
        self.replay_counts: dict[str, int] = {"readings": 0, "malformed": 0,
                                              "recorded_references": 0}
        self._replaying = False  # set by the first replayed message
        self._readout = readout
        self.notifier = notifier if notifier is not None else SdNotifier()
        self._extra = list(extra_publishers or [])
        # where the recorder's bytes go (tests inject a disk that fills up)
        self._recorder_open_file = recorder_open_file
        # how the CAN bus is opened (and reopened after failures); tests inject a bus
        # that fails; default: python-can from [can]
        self._bus_opener = bus_opener
        # how the controller's state is read from the kernel once a second; default: over
        # rtnetlink on socketcan (`[can] poll_link_state`), none on other interfaces
        self._link_reader = link_reader
        self._bus_lock = threading.Lock()  # error frames and link polls share the tracker
        self.health = HealthMonitor(config.health.window)
        self._stop = threading.Event()
        self._ready_sent = False
        self._alarm_reported = False
        self.recorder: Any = None
        self.view: Any = None  # rigd.view.LiveViewPublisher when [view] is on
        self.pipeline: Pipeline | None = None
        #: the measurement process's CPU and the rest's, once isolated (`_isolate`)
        self.cpu_split: CpuSplit | None = None
        self._closers: list[tuple[str, Callable[[], Any]]] = []
        self._threads: list[threading.Thread] = []
        self._sender: Any = None
        self._status: Any = None
        self._recpub: Any = None
        self._bus: can.BusABC | None = None
        self.sensors: Any = None
        self.can_rx_errors = 0
        #: the receive side of the bus: frames heard, error frames among them (bus
        #: trouble the controller reported), receive calls that failed (bus-off, link down)
        self.can_rx: dict[str, int] = {"frames": 0, "error_frames": 0, "failures": 0}
        #: the controller's fault-confinement state, as its error frames and the kernel's
        #: link state report it
        self.can_bus = BusStateTracker()
        #: link-state reads that failed (netlink errors), counted and logged sparsely
        self.can_link_errors = 0

    # -- control ----------------------------------------------------------------------
    def request_stop(self) -> None:
        """Safe from a signal handler: sets an Event, nothing else."""
        self._stop.set()

    # -- building ---------------------------------------------------------------------
    def _build(self) -> Pipeline:
        cfg = self.config
        from rigd.canbus.bus import CanLog, CanSender, open_bus
        from rigd.canbus.dbc import load_dbc
        from rigd.runtime.publishers import (
            CanSlipPublisher,
            RecorderPublisher,
            StatusPublisher,
        )

        # the camera first: a bad option is reported before the measurement process starts
        camera = self._camera or build_camera(cfg)
        split = plan_cpu_split(cfg) if self._estimator is None else None
        if split is not None and not self._isolate(split):
            split = None  # the daemon stays on every CPU: the measurement is not confined
        # started from a thread on `split.rest`, the child then moves to its own CPU
        estimator = self._estimator or build_estimator(
            cfg, lossless=self._lossless, cpus=None if split is None else split.measure)
        close_estimator = getattr(estimator, "close", None)
        if self._estimator is None and close_estimator is not None:
            self._closers.append(("measurement process", close_estimator))
        db = load_dbc(cfg.can.dbc or None)

        publishers: list[Publisher] = []
        if cfg.recording.enabled:
            from rigd.record.writer import Recorder, RecorderError

            directory = self._record_dir or cfg.recording.directory
            try:
                self.recorder = Recorder(
                    directory,
                    prefix=self._record_prefix,
                    rotate_bytes=int(cfg.recording.rotate_mb * 1024 * 1024),
                    rotate_s=cfg.recording.rotate_s,
                    image_every_n=cfg.recording.image_every_n,
                    compression=cfg.recording.compression,
                    config=to_dict(cfg),
                    open_file=self._recorder_open_file,
                ).start()
            except RecorderError as err:
                if self._record_dir is not None:  # given on the command line, not the file
                    raise InputError(f"recording to {directory}: {err}") from err
                raise ConfigError(cfg.source, "recording.directory", str(err)) from err
            self._closers.append(("recorder", self.recorder.close))
            self._recpub = RecorderPublisher(self.recorder)
            publishers.append(self._recpub)
        if cfg.view.mode != "off":
            from rigd.view import LiveViewPublisher

            self.view = LiveViewPublisher.from_config(cfg.view, estimator)
            if self.view is not None:
                self._closers.append(("live view", self.view.close))
                publishers.append(self.view)
        publishers.extend(self._extra)

        def opener() -> can.BusABC:
            if self._bus_opener is not None:
                return self._bus_opener()
            return open_bus(cfg.can.interface, cfg.can.channel, cfg.can.bitrate)

        # the log before the bus: a log that cannot be opened leaves no bus open behind it
        can_log = CanLog(self._can_log_path) if self._can_log_path else None
        if can_log is not None:
            self._closers.append(("can log", can_log.close))
        self._bus = opener()
        self._start_link_polling()
        self._sender = CanSender(self._bus, can_log, opener=opener)
        # closers run in reverse: the sender (bus) closes before the log flushes
        self._closers.append(("can", self._sender.close))
        from rigd.runtime.sensors import SensorHub

        self.sensors = SensorHub(cfg, db, self._sensor_reading)
        on_frame = self._recpub.can_frame if self._recpub is not None else None
        slip = CanSlipPublisher(self._sender, db, cfg.can.slip_id, on_frame)
        self._status = StatusPublisher(self._sender, db, self.health, cfg.can.status_id, on_frame)
        self._can_log = can_log

        opts = PipelineOptions(
            queue_depth=cfg.pipeline.queue_depth,
            workers=cfg.pipeline.workers,
            stall_timeout_s=cfg.camera.stall_timeout_s,
            reconnect_interval_s=cfg.camera.reconnect_interval_s,
            lossless=self._lossless,
            max_sample_age_s=cfg.can.max_sample_age_s,
            shed_after_s=cfg.pipeline.shed_after_s or None,
        )
        self.pipeline = Pipeline(
            camera, estimator, can=slip, publishers=publishers, health=self.health,
            options=opts, on_first_frame=self._on_first_frame,
            on_frame=self.recorder.log_image if self.recorder is not None else None,
        )
        self._camera = camera
        return self.pipeline

    def _sensor_reading(self, topic: str, reading: Any) -> None:
        # live: logged at its receive time; replayed: at the replay's clock, as the frames
        # are, with the recorded time kept as the message's publish time
        log_ns = time.monotonic_ns() if self._replaying else reading.t_ns
        self.sensor_message(topic, reading, log_ns, reading.t_ns)

    def replay_message(self, topic: str, message: Any) -> None:
        """A recorded sensor message (rigd replay), in recorded order: back into its
        reading and through the SensorHub as a live one (recorded, and into eq. 1). The
        recorded reference slip is left out: eq. 1 computes it again from the readings.
        A message that is not a reading is counted and skipped."""
        self._replaying = True
        if topic == "/slip/reference":
            self.replay_counts["recorded_references"] += 1
            return
        reading = reading_from_record(topic, message)
        if reading is None:
            self.replay_counts["malformed"] += 1
            return
        self.replay_counts["readings"] += 1
        self.sensors.replayed(reading)

    def sensor_message(self, topic: str, obj: Any, log_time_ns: int,
                       publish_time_ns: int | None = None) -> None:
        """A sensor reading (live, or forwarded by replay) to the recorder and the view."""
        if self.recorder is not None:
            self.recorder.log(topic, obj, log_time_ns, publish_time_ns)
        if self.view is not None:
            self.view.sensor(topic, obj)

    def _on_first_frame(self) -> None:
        if not self._ready_sent:
            self._ready_sent = True
            self.notifier.ready(status="camera streaming")
            log.info("camera streaming: READY")

    # -- running ----------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> RunSummary:
        """Run until `duration_s` passes, a stop is requested, or the source ends."""
        limit_malloc_arenas()
        rss_start = rss_bytes()
        t0 = time.monotonic()
        elapsed = 0.0
        try:
            pipeline = self._build()
            camera = self._camera
            assert camera is not None
            # What start-up built lives as long as the run: out of the collector's walks
            # (a full one, ~30 ms holding the GIL, had stalled every thread of the daemon).
            # Before the camera streams: its own collection is such a pause (after, the
            # emulated U3V camera's first frames arrived late, its clock fit 5 % off).
            freeze_startup_objects()
            self._closers.append(("frozen objects", thaw))
            try:
                camera.open()
            except CameraError as err:
                raise RigdError(f"camera {self.config.camera.backend}: cannot open: {err}") from err
            self._closers.append(("camera", camera.close))
            self.sensors.start(camera)
            self._closers.append(("sensors", self.sensors.stop))
            self._start_can_rx()
            t0 = time.monotonic()
            pipeline.start()
            health_thread = threading.Thread(
                target=self._health_loop, name="rigd-health", daemon=True
            )
            health_thread.start()
            self._threads.append(health_thread)
            deadline = None if duration_s is None else t0 + duration_s
            while not self._stop.is_set() and not pipeline.done.is_set():
                wait = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
                if wait <= 0:
                    break
                self._stop.wait(wait)
            elapsed = time.monotonic() - t0
            self.notifier.stopping()
            pipeline.stop()
            if not pipeline.join(timeout_s=30.0):
                log.error("pipeline threads did not stop within 30 s")
        finally:
            self._stop.set()
            for t in self._threads:
                t.join(timeout=5.0)
            self._close_all()
            self.notifier.close()
        return self._summary(elapsed, rss_start)

    def _isolate(self, split: CpuSplit) -> bool:
        """This process's threads, those it starts later and its children (the simulated
        camera's renderer) off the measurement's CPU, before the measurement process
        starts; each thread back on its own CPUs at close (a test process goes on after
        the daemon). False (logged, nothing changed) where refused."""
        saved = pin_process(split.rest)
        if saved is None:
            log.warning("[pipeline] isolate_measure: the daemon cannot leave CPU %s: the "
                        "measurement process shares every CPU", cpu_list(split.measure))
            return False
        self.cpu_split = split
        log.info("%s", split.describe())
        self._closers.insert(0, ("CPU affinity", lambda: restore(saved)))
        return True

    def _close_all(self) -> None:
        for name, close in reversed(self._closers):
            try:
                close()
            except Exception:
                log.exception("closing %s failed", name)
        self._closers.clear()
        self._end_readout()

    def _summary(self, elapsed_s: float, rss_start: int) -> RunSummary:
        s = self.health.snapshot()
        rec = self.recorder
        counters = self._sender.counters() if self._sender is not None else {}
        paths: tuple[Path, ...] = tuple(rec.paths) if rec is not None else ()
        recstats: dict[str, Any] = {}
        if rec is not None:
            st = rec.stats()
            recstats = {"written": st.written, "dropped": st.dropped, "files": st.files,
                        "bytes": st.bytes_written, "errors": st.errors, "alarm": st.alarm}
        return RunSummary(
            duration_s=elapsed_s,
            frames=s.frames,
            samples=s.samples,
            valid=s.valid,
            queue_drops=s.queue_drops,
            seq_gaps=s.seq_gaps,
            stalls=s.stalls,
            disconnects=s.disconnects,
            bad_frames=s.bad_frames,
            stale=s.stale,
            unmeasured=s.unmeasured,
            overload=s.overload,
            can_sent=counters.get("sent", 0),
            can_failed=counters.get("failed", 0),
            status_sent=self._status.sent if self._status is not None else 0,
            latency_ms=s.latency_run_ms,
            stage_ms=s.stage_ms,
            recordings=paths,
            recorder=recstats,
            rss_start_bytes=rss_start,
            rss_end_bytes=rss_bytes(),
            error=self.pipeline.error if self.pipeline is not None else None,
            sensors=self.sensors.counters() if self.sensors is not None else {},
            camera=self._camera.counters() if self._camera is not None else {},
            can_rx=dict(self.can_rx),
            can_bus=self.can_bus.as_dict(),
            invalid_by_reason=s.invalid_by_reason,
            cpus="" if self.cpu_split is None else self.cpu_split.describe(),
        )

    # -- CAN receive ------------------------------------------------------------------
    def _start_can_rx(self) -> None:
        """Receive thread: every frame on the bus goes to the CAN log and the recording."""
        if self._bus is None:
            return
        t = threading.Thread(target=self._can_rx_loop, name="rigd-can-rx", daemon=True)
        t.start()
        self._threads.append(t)

    def _can_rx_loop(self) -> None:
        last_drain = time.monotonic()
        while not self._stop.is_set():
            if self.sensors is not None and time.monotonic() - last_drain > 0.5:
                last_drain = time.monotonic()
                self.sensors.drain_twin_bus()
            sender = self._sender
            if sender is None:
                return
            try:
                msg = sender.bus.recv(timeout=0.1)
            except (can.CanError, OSError) as err:
                # bus-off or the interface went down: the sender reopens; keep listening
                self.can_rx["failures"] += 1
                if self.can_rx["failures"] in (1, 10, 100) or self.can_rx["failures"] % 1000 == 0:
                    log.warning("CAN receive failed (%d times so far): %s",
                                self.can_rx["failures"], err)
                self._stop.wait(0.1)
                continue
            except Exception:  # the bus was shut down under us during stop
                if self._stop.is_set():
                    return
                raise
            if msg is None:
                continue
            self.can_rx["frames"] += 1
            try:
                if msg.is_error_frame:
                    self.can_rx["error_frames"] += 1
                    self._bus_state(msg)
                if self._can_log is not None:
                    self._can_log.write(msg, rx=True)
                if self.sensors is not None:
                    self.sensors.feed_can(msg)
                if self._recpub is not None:
                    self._recpub.can_frame(msg, "rx")
            except Exception:  # one odd frame must not end CAN reception; counted
                self.can_rx_errors += 1
                if self.can_rx_errors == 1:
                    log.exception("CAN frame %r not handled", msg)

    def _bus_state(self, msg: can.Message) -> None:
        """An error frame: the controller's state, each change logged."""
        with self._bus_lock:
            new = self.can_bus.update(msg)
            if new is not None:
                self._log_bus_state(new)

    def _log_bus_state(self, new: BusState) -> None:
        """A change of the controller's state, logged (bus-off and stopped as errors: no
        slip reaches the brake controller until the controller is back)."""
        level = (logging.ERROR if new >= BusState.BUS_OFF
                 else logging.INFO if new is BusState.ACTIVE else logging.WARNING)
        log.log(level, "CAN %s:%s controller %s", self.config.can.interface,
                self.config.can.channel, self.can_bus.describe())

    def _start_link_polling(self) -> None:
        """On SocketCAN, the kernel's account of the controller, read once a second:
        error frames miss a state that was there before the daemon started, a driver that
        reports no changes, and an interface taken down or unplugged."""
        cfg = self.config.can
        if self._link_reader is None and cfg.interface == "socketcan" and cfg.poll_link_state:
            try:
                poller = LinkStatePoller(cfg.channel)
            except LinkStateError as err:
                log.warning("CAN controller state not read from the kernel: %s", err)
                return
            self._closers.append(("can link state", poller.close))
            self._link_reader = poller.read
        self._poll_link_state()

    def _poll_link_state(self) -> None:
        reader = self._link_reader
        if reader is None:
            return
        try:
            link = reader()
        except LinkStateError as err:
            self.can_link_errors += 1
            n = self.can_link_errors
            if n in (1, 10, 100) or n % 1000 == 0:
                log.warning("CAN controller state unread (%d times so far): %s", n, err)
            return
        with self._bus_lock:
            new = self.can_bus.observe(link.state, link.tx_errors, link.rx_errors)
            if new is not None:
                self._log_bus_state(new)
        if new is BusState.BUS_OFF and link.restart_ms == 0:
            log.error("CAN %s: restart-ms is 0, so the controller stays bus-off until "
                      "`ip link set %s type can restart` (systemd/rigd-can.service sets 100)",
                      self.config.can.channel, self.config.can.channel)

    # -- health loop: status on CAN, sd_notify, readout, diagnostics --------------------
    def _health_loop(self) -> None:
        cfg = self.config
        period_s = 1.0 / cfg.can.status_hz
        wd_interval = SdNotifier.watchdog_interval_s() if cfg.health.watchdog else None
        next_tick = time.monotonic()
        next_second = next_tick + 1.0
        next_wd = next_tick
        while not self._stop.is_set():
            next_tick += period_s
            now = time.monotonic()
            if next_tick < now:  # fell behind (suspended?): don't burst to catch up
                next_tick = now + period_s
            if self._stop.wait(max(0.0, next_tick - now)):
                break
            snap = self.health.snapshot()
            try:
                if self._status is not None:
                    self._status.tick(snap)
            except Exception:
                log.exception("status publisher failed")
            now = time.monotonic()
            if wd_interval is not None and now >= next_wd:
                if self._watchdog_ok(snap):
                    self.notifier.watchdog()
                next_wd = now + wd_interval
            if now >= next_second:
                next_second = now + 1.0
                self._every_second(snap)

    def _watchdog_ok(self, s: HealthSnapshot) -> bool:
        limit = self.config.health.max_silence_s
        return s.since_frame_s <= limit and s.since_can_ok_s <= limit

    def _every_second(self, snap: HealthSnapshot) -> None:
        self._poll_link_state()
        line = status_text(snap)
        alarm = self.recorder.alarm if self.recorder is not None else None
        if alarm:
            # the recording stopped (disk full, device gone); measurement and CAN go on
            line += " REC ALARM"
            if not self._alarm_reported:
                self._alarm_reported = True
                log.error("recording stopped: %s (measurement and CAN output continue)", alarm)
        bus = self.can_bus.state
        bus_note = "" if bus is BusState.ACTIVE else f" CAN {bus.name}"
        line += bus_note
        shed = f"shed {snap.overload} " if snap.overload else ""
        self.notifier.status(f"fps {snap.fps:.1f} drops {snap.drops} {shed}"
                             f"p99 {_fmt(snap.latency_ms.p99)} ms {snap.camera_state.name}"
                             + bus_note)
        if self._recpub is not None:
            try:
                self._recpub.health(snap, can_bus=self.can_bus.as_dict())
            except Exception:
                log.exception("diagnostics to the recording failed")
        out = self._readout
        if out is not None and out.isatty():
            out.write("\r\x1b[2K" + line)
            out.flush()
        else:
            status_log.info("%s", line)

    def _end_readout(self) -> None:
        out = self._readout
        if out is not None and out.isatty():
            out.write("\n")
            out.flush()


def _fmt(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.1f}"


def default_readout() -> IO[str]:
    return sys.stdout


def format_summary(s: RunSummary) -> str:
    """The end-of-run figures, as `rigd run` and `rigd bench` print them."""
    lat = s.latency_ms
    lines = [
        f"ran {s.duration_s:.1f} s: {s.frames} frames ({s.fps:.1f} fps), "
        f"{s.samples} samples ({s.valid} valid, {s.stale} sent as stale"
        + (f", {s.unmeasured} sent unmeasured while the tyre's motion was bootstrapped"
           if s.unmeasured else "")
        + (f", {s.overload} sent unmeasured because the measurement was behind"
           if s.overload else "") + ")",
        f"drops {s.drops} (queue {s.queue_drops}, camera seq gaps {s.seq_gaps}); "
        f"stalls {s.stalls}, disconnects {s.disconnects}, bad frames {s.bad_frames}",
        f"frame-to-CAN latency ms: p50 {_fmt(lat.p50)} p99 {_fmt(lat.p99)} max {_fmt(lat.max)}"
        f" (all {lat.n} frames)",
        f"stage ms p50/p99 (last {max((p.n for p in s.stage_ms.values()), default=0)} "
        "frames): " + ", ".join(
            f"{name.removesuffix('_ms')} {_fmt(p.p50)}/{_fmt(p.p99)}"
            for name, p in s.stage_ms.items()
        ),
        f"CAN: {s.can_sent} frames sent, {s.can_failed} failed, {s.status_sent} status"
        + (f"; received {s.can_rx.get('frames', 0)} ({s.can_rx.get('error_frames', 0)} error "
           f"frames), {s.can_rx.get('failures', 0)} receive failures" if s.can_rx else "")
        + (f"; controller {BusState[s.can_bus['state']].label} (worst "
           f"{BusState[s.can_bus['worst']].label}, {s.can_bus['changes']} state changes)"
           if s.can_bus.get("changes") else ""),
    ]
    if s.invalid_by_reason:  # why the samples that were not valid were not
        lines.append("invalid samples: " + ", ".join(
            f"{name} {n}" for name, n in sorted(s.invalid_by_reason.items(),
                                                 key=lambda kv: -kv[1])))
    if s.camera:  # where the missed frames went, in the camera's terms (zeros are not news)
        cam = ", ".join(f"{k} {v}" for k, v in s.camera.items() if v and k != "frames")
        lines.append(f"camera: {s.camera.get('frames', 0)} frames read"
                     + (f" ({cam})" if cam else ""))
    if s.recordings:
        lines.append("recording: " + ", ".join(str(p) for p in s.recordings)
                     + f" ({s.recorder.get('written', 0)} messages, "
                     f"{s.recorder.get('dropped', 0)} dropped)")
    for name in ("gps", "laser"):
        c = s.sensors.get(name)
        if c:  # the parser's garbage counts tell the user how far to trust the readings
            # (good sentences and messages are not news)
            other = ", ".join(f"{k} {v}" for k, v in c.items()
                              if k not in ("bytes", "readings", "sentences", "messages") and v)
            lines.append(f"{name}: {c.get('readings', 0)} readings from {c.get('bytes', 0)} "
                         f"bytes ({other or 'nothing skipped'})")
    can_in = s.sensors.get("can")
    if can_in:  # the CAN sensors' decoder: what it could not use (unknown ids, bad DLC, ...)
        readings = sum(v for k, v in can_in.items() if k.endswith("_readings"))
        skipped = ", ".join(f"{k} {v}" for k, v in can_in.items()
                            if v and not k.endswith(("_readings", "_frames")))
        lines.append(f"can sensors: {readings} readings"
                     + (f" (skipped: {skipped})" if skipped else " (nothing skipped)"))
    if s.recorder.get("alarm"):
        lines.append(f"RECORDING ALARM: {s.recorder['alarm']}")
    if s.error:
        lines.append(f"PIPELINE FAILED: {s.error}")
    return "\n".join(lines)

"""The daemon's typed configuration, loaded from TOML and validated once at start-up.

Every section is a frozen, slotted dataclass; `load_config(path)` reads the file with
`tomllib` and checks every key against the dataclass fields: an unknown key, a wrong type
or an out-of-range value raises `rigd.errors.ConfigError(file, dotted.key, problem)`. No
value is guessed from a string. `load_config(None)` reads the embedded default, the
simulated rig (`rigd/data/sim.toml`, kept identical to `configs/sim.toml`).

Relative paths (calibration, DBC, CAN log, recording directory) are kept as written and
are relative to the working directory of the daemon, so the simulated rig records under
`./recordings`; the real rig's configuration uses absolute paths.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib.resources
import logging
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rigd.errors import ConfigError

log = logging.getLogger(__name__)

#: name shown in errors for the embedded default
EMBEDDED_NAME = "<embedded sim.toml>"


def _range(lo: float | None = None, hi: float | None = None) -> dict[str, Any]:
    """Field metadata: the inclusive range a number must lie in."""
    return {"range": (lo, hi)}


def _choices(*values: str) -> dict[str, Any]:
    return {"choices": values}


# Free-form tables (backend options, measurement overrides) are plain dicts whose values
# are TOML scalars or arrays; they are checked by whoever consumes them (the backend's
# constructor, MeasureConfig), which is why their errors are re-raised with the key.
Table = dict[str, Any]


@dataclass(frozen=True, slots=True)
class CameraConfig:
    backend: str = field(default="sim", metadata=_choices("sim", "file", "v4l2", "u3v"))
    #: a read that waits this long without a frame is a stall (100 Hz trigger: 10 ms/frame)
    stall_timeout_s: float = field(default=0.1, metadata=_range(0.005, 60.0))
    #: wait between reconnect attempts after a disconnect
    reconnect_interval_s: float = field(default=0.5, metadata=_range(0.01, 60.0))
    #: keyword arguments of the backend's constructor, e.g. `serial` for u3v
    options: Table = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class MeasureSection:
    #: overrides of `rigd.measure` MeasureConfig fields (checked when the estimator is built)
    overrides: Table = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    #: camera calibration file; empty: no undistortion beyond the estimator's default
    file: str = ""


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    #: frames waiting for a worker; when full the oldest is dropped and counted. It only
    #: absorbs bursts (4 frames = 40 ms at 100 Hz): when the measurement is slower than the
    #: camera, every extra place is one more frame time of latency on CAN
    queue_depth: int = field(default=4, metadata=_range(1, 1024))
    #: feature-extraction threads (OpenCV releases the GIL, so these run in parallel)
    workers: int = field(default=2, metadata=_range(1, 64))
    #: run the measurement in its own process (its own GIL, away from the I/O threads:
    #: rigd/runtime/measure_process.py); false: in the daemon's process
    measure_process: bool = True
    #: the measurement process's niceness relative to the daemon's (negative: it gets the
    #: CPU first). Negative needs root, CAP_SYS_NICE or the service's LimitNICE=; refused,
    #: it runs at the daemon's priority (and says so). 0 by default: on the simulated rig's
    #: two cores -5 starved the camera's reader and renderer (frames dropped in 2 of 3 A/B
    #: runs, none at 0). Threads inside a process are never reniced: drivers/priority.py
    measure_nice: int = field(default=0, metadata=_range(-20, 19))
    #: the measurement process alone on one CPU (`measure_cpu`), the rest of the rig (the
    #: daemon's threads, the simulated camera's renderer) on the other CPUs the daemon may
    #: use, so its updates never wait behind them (drivers/cpu_affinity.py; `rigd bench`
    #: 60 s on two cores: frame-to-CAN p99 15 ms against 26 ms shared). Skipped, and said,
    #: with fewer than two CPUs or without the measurement process
    isolate_measure: bool = True
    #: the CPU the measurement process gets; -1: the highest-numbered the daemon may use
    measure_cpu: int = field(default=-1, metadata=_range(-1, 4095))
    #: the measurement process's estimator overlaps its tyre and road tracking and the next
    #: pair's keypoint detection on two threads (true) or runs them in turn (false: the
    #: same results). Off by default: on the simulated rig's two busy cores the threads
    #: cost 0.4-0.8 ms more CPU per frame than they saved (whole rig 6 of 7 A/B runs lower
    #: without them); offline, with a core free, they save 0.3-1 ms of wall time per update
    measure_overlap: bool = False
    #: a pair that bootstraps the tyre's motion (SIFT, 30-50 ms: the first of a run, the
    #: first after a camera gap) runs beside the stream, the frames meanwhile sent at once
    #: unmeasured (reason BOOTSTRAPPING) instead of each late behind it; false: measured
    #: in turn. Replay --fast measures every frame in turn either way (deterministic)
    bootstrap_aside: bool = True
    #: a frame that has waited longer than this (its arrival -> its turn to be measured)
    #: is sent at once unmeasured (reason OVERLOAD) and the next pairs span it: when the
    #: measurement is slower than the camera (CPU overload) the brake controller gets
    #: fewer samples, on time, instead of every one late and STALE. 0: never (every frame
    #: waits its turn); replay --fast measures every frame either way (deterministic).
    #: Overloaded, the measurement runs flat out whatever this is: it sets the measured
    #: samples' latency, not their number (30 s of `rigd bench` on a machine 20 % short:
    #: 0.05 s -> p50 63 ms, 0.025 s -> 38 ms, 79 % of frames measured either way). 0.03 s:
    #: three frame periods (keeping up, frames reach their turn within a few ms)
    shed_after_s: float = field(default=0.03, metadata=_range(0.0, 10.0))


@dataclass(frozen=True, slots=True)
class CanConfig:
    #: python-can interface: "virtual" (tests, simulated rig) or "socketcan" (the rig)
    interface: str = field(default="virtual", metadata=_choices("virtual", "socketcan"))
    channel: str = "rigd-sim"
    bitrate: int = field(default=500_000, metadata=_range(10_000, 1_000_000))
    #: DBC file; empty: the project's configs/rigd.dbc as shipped
    dbc: str = ""
    slip_id: int = field(default=0x120, metadata=_range(0, 0x7FF))
    status_id: int = field(default=0x121, metadata=_range(0, 0x7FF))
    status_hz: float = field(default=10.0, metadata=_range(0.1, 100.0))
    #: a slip sample whose frame arrived longer ago than this when it is sent goes out
    #: with SlipValid=0 and reason STALE: a value that late (a host stall, a backlog) is
    #: no longer the wheel's state. 0.1 s: ten frame periods, as camera.stall_timeout_s
    max_sample_age_s: float = field(default=0.1, metadata=_range(0.001, 10.0))
    #: socketcan only: read the controller's state and error counters from the kernel
    #: (rtnetlink, as `ip -details link show` does) once a second, besides its error frames
    poll_link_state: bool = True
    #: python-can log of every frame sent and received (.asc/.blf); empty: none
    log_file: str = ""


@dataclass(frozen=True, slots=True)
class SensorConfig:
    #: where the readings come from; "sim" is the twin driven by the simulated scene
    source: str = field(default="sim", metadata=_choices("serial", "can", "sim", "off"))
    #: serial port or pyserial URL (e.g. /dev/ttyUSB0, loop://)
    url: str = ""
    baud: int = field(default=115_200, metadata=_range(300, 4_000_000))
    #: wire protocol: laser "ascii" | "ild"; wft "dbc"; gps "nmea" | "ubx" is what its twin
    #: sends (a serial GPS reader takes both, as receivers mix them); empty: the first
    protocol: str = ""


@dataclass(frozen=True, slots=True)
class LaserSensorConfig(SensorConfig):
    #: the mount's height relative to the wheel centre: R_e = laser distance + this
    #: (negative when the laser sits above the wheel centre, as it usually does)
    mount_offset_m: float = field(default=0.0, metadata=_range(-5.0, 5.0))
    #: Micro-Epsilon ILD scaling (protocol "ild" only): the sensor's measuring range MR
    #: and start of range SMR, from its data sheet (defaults: an ILD1420-500)
    measuring_range_m: float = field(default=0.5, metadata=_range(0.001, 10.0))
    start_of_range_m: float = field(default=0.1, metadata=_range(0.0, 10.0))


@dataclass(frozen=True, slots=True)
class SensorsConfig:
    gps: SensorConfig = field(default_factory=lambda: SensorConfig(protocol="nmea"))
    laser: LaserSensorConfig = field(default_factory=lambda: LaserSensorConfig(protocol="ascii"))
    wft: SensorConfig = field(default_factory=lambda: SensorConfig(protocol="dbc"))


_SENSOR_PROTOCOLS: dict[str, tuple[str, ...]] = {
    "gps": ("nmea", "ubx"),
    "laser": ("ascii", "ild"),
    "wft": ("dbc",),
}


@dataclass(frozen=True, slots=True)
class ReferenceSection:
    """The traditional slip (eq. 1), `rigd.reference.ReferenceConfig`; its laser offset is
    `sensors.laser.mount_offset_m`. Defaults are ReferenceConfig's (a test keeps them so)."""

    #: low-pass cutoff of the wheel speed derived from the WFT angle; its delay is
    #: 1 / (2 pi f_c), 32 ms at 5 Hz. Below the WFT's Nyquist rate (50 Hz at 100 Hz)
    omega_cutoff_hz: float = field(default=5.0, metadata=_range(0.01, 50.0))
    #: 1, or -1 if the WFT angle decreases when the wheel rolls forward
    angle_sign: float = 1.0
    #: an input older than this at the evaluation time makes the sample invalid
    wft_max_age_s: float = field(default=0.1, metadata=_range(0.001, 10.0))
    laser_max_age_s: float = field(default=0.2, metadata=_range(0.001, 10.0))
    gps_max_age_s: float = field(default=0.5, metadata=_range(0.001, 10.0))
    #: a longer gap between WFT readings restarts the derivative and its filter
    max_wft_gap_s: float = field(default=0.1, metadata=_range(0.001, 10.0))
    #: derivative samples after a (re)start before omega is trusted
    settle_samples: int = field(default=3, metadata=_range(1, 1000))
    #: eq. 1 divides by V: slower than this is invalid (LOW_SPEED)
    min_speed_m_s: float = field(default=0.5, metadata=_range(0.01, 100.0))
    #: plausibility: a GPS speed above this is a fault (GPS_INVALID), ...
    max_speed_m_s: float = field(default=100.0, metadata=_range(1.0, 1000.0))
    #: ... R_e (laser distance + mount offset) above this (LASER_INVALID), ...
    max_rolling_radius_m: float = field(default=2.0, metadata=_range(0.05, 10.0))
    #: ... and a slip beyond +-this (IMPLAUSIBLE: a locked wheel is -1)
    max_abs_slip: float = field(default=2.0, metadata=_range(0.5, 100.0))


@dataclass(frozen=True, slots=True)
class RecordingConfig:
    enabled: bool = True
    directory: str = "recordings"
    rotate_mb: float = field(default=1024.0, metadata=_range(1.0, 1e6))
    rotate_s: float = field(default=600.0, metadata=_range(1.0, 1e6))
    #: write every n-th camera image (1: all; samples are always written)
    image_every_n: int = field(default=1, metadata=_range(1, 10_000))
    #: chunk compression; zstd is refused: ~2.3 ms per 640x480 image is too slow at 100 Hz
    compression: str = field(default="none", metadata=_choices("none", "lz4"))


@dataclass(frozen=True, slots=True)
class ViewConfig:
    #: live view with rerun: "off", "serve" (a gRPC relay a viewer connects to), "save"
    #: (.rrd)
    mode: str = field(default="off", metadata=_choices("off", "serve", "save"))
    #: show every n-th frame (the view must never slow the measurement)
    every_n: int = field(default=5, metadata=_range(1, 10_000))
    file: str = ""
    #: the address "serve" listens on: 127.0.0.1 (this computer, or an SSH tunnel to it)
    #: or 0.0.0.0 (every interface: a viewer elsewhere, on a trusted rig network only)
    bind: str = "127.0.0.1"


@dataclass(frozen=True, slots=True)
class HealthConfig:
    #: systemd watchdog pings (only while frames arrive and CAN sends succeed)
    watchdog: bool = True
    #: the watchdog is fed only if the last frame and the last CAN send are this recent
    max_silence_s: float = field(default=1.0, metadata=_range(0.05, 60.0))
    #: frames over which latency and stage-time percentiles are taken
    window: int = field(default=1000, metadata=_range(10, 1_000_000))


@dataclass(frozen=True, slots=True)
class Config:
    camera: CameraConfig = field(default_factory=CameraConfig)
    measure: MeasureSection = field(default_factory=MeasureSection)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    can: CanConfig = field(default_factory=CanConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    reference: ReferenceSection = field(default_factory=ReferenceSection)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    view: ViewConfig = field(default_factory=ViewConfig)
    health: HealthConfig = field(default_factory=HealthConfig)
    #: where it was loaded from (for messages); not a TOML key
    source: str = field(default=EMBEDDED_NAME, metadata={"internal": True})


class _Loader:
    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, key: str, problem: str) -> ConfigError:
        return ConfigError(self.file, key, problem)

    def build(self, cls: type[Any], data: Mapping[str, Any], prefix: str) -> Any:
        fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
        hints = typing.get_type_hints(cls)
        section = prefix.rstrip(".") or "(top level)"
        if cls is MeasureSection:
            # `[measure]` itself is the override table, checked against MeasureConfig now
            # so a typo fails at start-up with the file and key, like every other key
            from rigd.measure.config import MeasureConfig

            overrides = self.table(data, prefix.rstrip("."))
            MeasureConfig.from_mapping(dict(overrides), self.file, prefix.rstrip("."))
            return MeasureSection(overrides=overrides)
        for key in data:
            if key not in fields:
                known = ", ".join(sorted(fields))
                raise self.fail(f"{prefix}{key}", f"unknown key in {section} (known: {known})")
        values: dict[str, Any] = {}
        for name, f in fields.items():
            if name not in data:
                continue
            dotted = f"{prefix}{name}"
            values[name] = self.value(hints[name], data[name], dotted, f)
        return self.check_cross(cls(**values), prefix)

    def table(self, value: Any, key: str) -> Table:
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a table, got {type(value).__name__}")
        for k, v in value.items():
            if isinstance(v, dict):
                raise self.fail(f"{key}.{k}", "nested tables are not allowed here")
        return dict(value)

    def value(self, hint: Any, value: Any, key: str, f: dataclasses.Field[Any]) -> Any:
        if dataclasses.is_dataclass(hint) and isinstance(hint, type):
            if not isinstance(value, dict):
                raise self.fail(key, f"expected a table [{key}], got {type(value).__name__}")
            return self.build(hint, value, f"{key}.")
        origin = typing.get_origin(hint)
        if origin is dict or hint is dict:
            return self.table(value, key)
        if hint is bool:
            if not isinstance(value, bool):
                raise self.fail(key, f"expected true or false, got {value!r}")
            return value
        if hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.fail(key, f"expected an integer, got {value!r}")
        elif hint is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise self.fail(key, f"expected a number, got {value!r}")
            value = float(value)
            if value != value:  # NaN passes every comparison below
                raise self.fail(key, "NaN is not allowed")
        elif hint is str:
            if not isinstance(value, str):
                raise self.fail(key, f"expected a string, got {value!r}")
        elif isinstance(hint, type) and issubclass(hint, enum.Enum):  # pragma: no cover
            raise self.fail(key, "enum fields are not used")
        elif isinstance(hint, types.UnionType):  # pragma: no cover - not used yet
            raise self.fail(key, "union fields are not supported")
        lo, hi = f.metadata.get("range", (None, None))
        if lo is not None and value < lo:
            raise self.fail(key, f"{value!r} is below the minimum {lo!r}")
        if hi is not None and value > hi:
            raise self.fail(key, f"{value!r} is above the maximum {hi!r}")
        choices = f.metadata.get("choices")
        if choices is not None and value not in choices:
            raise self.fail(key, f"{value!r} is not one of {', '.join(choices)}")
        return value

    def check_cross(self, obj: Any, prefix: str) -> Any:
        """Checks across keys; fills a sensor's empty protocol with its default."""
        if isinstance(obj, SensorsConfig):
            for name, allowed in _SENSOR_PROTOCOLS.items():
                sensor: SensorConfig = getattr(obj, name)
                if not sensor.protocol:
                    sensor = dataclasses.replace(sensor, protocol=allowed[0])
                    filled: dict[str, Any] = {name: sensor}  # the sensor's own subclass
                    obj = dataclasses.replace(obj, **filled)
                if sensor.protocol not in allowed:
                    raise self.fail(
                        f"{prefix}{name}.protocol",
                        f"{sensor.protocol!r} is not one of {', '.join(allowed)}",
                    )
                if sensor.source == "serial" and not sensor.url:
                    raise self.fail(f"{prefix}{name}.url", "a serial source needs a port or URL")
            if obj.wft.source == "serial":
                raise self.fail(f"{prefix}wft.source", "the WFT is on CAN (or sim), not serial")
        elif isinstance(obj, ReferenceSection) and obj.angle_sign not in (1.0, -1.0):
            raise self.fail(f"{prefix}angle_sign", f"{obj.angle_sign!r} is not 1 or -1")
        elif isinstance(obj, CanConfig) and obj.slip_id == obj.status_id:
            raise self.fail(f"{prefix}status_id", "must differ from can.slip_id")
        elif isinstance(obj, ViewConfig) and obj.mode == "save" and not obj.file:
            raise self.fail(f"{prefix}file", "view.mode = 'save' needs a file")
        return obj


def parse_config(text: str, file: str) -> Config:
    """Parse and validate TOML text; `file` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(file, "(syntax)", str(err)) from err
    cfg: Config = _Loader(file).build(Config, data, "")
    return dataclasses.replace(cfg, source=file)


def embedded_default_text() -> str:
    """The embedded default configuration (the simulated rig) as TOML text."""
    return importlib.resources.files("rigd").joinpath("data/sim.toml").read_text("utf-8")


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a configuration file, or the embedded default if `path` is None."""
    if path is None:
        return parse_config(embedded_default_text(), EMBEDDED_NAME)
    p = Path(path)
    try:
        text = p.read_text("utf-8")
    except FileNotFoundError:
        raise ConfigError(str(p), "(file)", "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(str(p), "(file)", f"cannot read: {err}") from err
    return parse_config(text, str(p))


def to_dict(cfg: Config) -> dict[str, Any]:
    """The resolved configuration as plain data (for the log and the recording)."""
    out = dataclasses.asdict(cfg)
    out["measure"] = out["measure"]["overrides"]
    return out


def log_resolved(cfg: Config) -> None:
    """Log the resolved configuration, one section per line."""
    resolved = to_dict(cfg)
    log.info("configuration from %s", resolved.pop("source"))
    for section, values in resolved.items():
        log.info("  [%s] %s", section, values)


__all__ = [
    "EMBEDDED_NAME",
    "CalibrationConfig",
    "CameraConfig",
    "CanConfig",
    "Config",
    "HealthConfig",
    "LaserSensorConfig",
    "MeasureSection",
    "PipelineConfig",
    "RecordingConfig",
    "ReferenceSection",
    "SensorConfig",
    "SensorsConfig",
    "ViewConfig",
    "embedded_default_text",
    "load_config",
    "parse_config",
    "to_dict",
]

"""Decoding the rig's sensor frames (configs/rigd.dbc) into readings, never raising.

The DBC is given by the caller (this layer does not know where rigd keeps it). Frames
with an unknown id, the wrong length, remote/error/extended frames, undecodable data or
values outside the DBC's ranges are counted and skipped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can
import cantools
import cantools.database

from drivers.can_sensors.types import WftReading
from drivers.gps.types import FixQuality, GpsReading, GpsSource
from drivers.laser.types import LaserReading

TWO_PI = 2.0 * math.pi
_MAX_PENDING = 4  # WFT samples being assembled at once (bounded)


class CanSensorError(Exception):
    """The sensor DBC cannot be used; names the file."""


def load_dbc(path: str | Path) -> cantools.database.Database:
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except OSError as err:
        raise CanSensorError(f"{path}: cannot read the DBC: {err}") from err
    except Exception as err:  # cantools' parser raises several types
        raise CanSensorError(f"{path}: not a valid DBC: {err}") from err
    if not isinstance(db, cantools.database.Database):
        raise CanSensorError(f"{path}: not a CAN database")
    return db


def _message(db: cantools.database.Database, name: str) -> cantools.database.Message:
    try:
        return db.get_message_by_name(name)
    except KeyError as err:
        raise CanSensorError(f"the DBC has no message {name!r}") from err


class _Decoder:
    """Common checks: id, frame kind, length, decode, DBC range."""

    def __init__(self, messages: list[cantools.database.Message]) -> None:
        self._by_id = {m.frame_id: m for m in messages}
        self._counts = {"frames": 0, "bad_dlc": 0, "bad_frame": 0, "decode_errors": 0,
                        "out_of_range": 0, "readings": 0}

    @property
    def frame_ids(self) -> frozenset[int]:
        return frozenset(self._by_id)

    def counters(self) -> dict[str, int]:
        return dict(self._counts)

    def _decode(self, msg: can.Message) -> tuple[str, Mapping[str, Any]] | None:
        definition = self._by_id.get(msg.arbitration_id)
        if definition is None:
            return None
        self._counts["frames"] += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self._counts["bad_frame"] += 1
            return None
        if len(msg.data) != definition.length:
            self._counts["bad_dlc"] += 1
            return None
        try:
            values = definition.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except Exception:  # cantools raises DecodeError and friends
            self._counts["decode_errors"] += 1
            return None
        assert isinstance(values, Mapping)
        for sig in definition.signals:
            v = values.get(sig.name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                self._counts["decode_errors"] += 1
                return None
            lo, hi = sig.minimum, sig.maximum
            tol = 0.5 * abs(sig.scale)
            if (lo is not None and v < lo - tol) or (hi is not None and v > hi + tol):
                self._counts["out_of_range"] += 1
                return None
        return definition.name, values


class WftDecoder(_Decoder):
    """Assembles WFT_Forces + WFT_Moments + WFT_Angle with the same sequence number."""

    def __init__(self, db: cantools.database.Database) -> None:
        super().__init__([_message(db, n) for n in ("WFT_Forces", "WFT_Moments", "WFT_Angle")])
        self._pending: dict[int, dict[str, Mapping[str, Any]]] = {}
        self._counts["incomplete"] = 0

    def feed(self, msg: can.Message, t_ns: int) -> WftReading | None:
        decoded = self._decode(msg)
        if decoded is None:
            return None
        name, values = decoded
        seq_key = {"WFT_Forces": "WFT_ForcesSeq", "WFT_Moments": "WFT_MomentsSeq",
                   "WFT_Angle": "WFT_AngleSeq"}[name]
        seq = int(values[seq_key])
        parts = self._pending.setdefault(seq, {})
        if name in parts:  # a repeated part before completion: another part was lost
            self._counts["incomplete"] += 1
        parts[name] = values
        if len(parts) < 3:
            while len(self._pending) > _MAX_PENDING:  # oldest first (insertion order)
                del self._pending[next(iter(self._pending))]
                self._counts["incomplete"] += 1
            return None
        del self._pending[seq]
        # samples older than this one can no longer complete in order
        for old in list(self._pending):
            if (seq - old) % 256 < 128:
                del self._pending[old]
                self._counts["incomplete"] += 1
        f, m, a = parts["WFT_Forces"], parts["WFT_Moments"], parts["WFT_Angle"]
        angle = float(a["WFT_WheelAngle"])
        self._counts["readings"] += 1
        return WftReading(
            t_ns=t_ns,
            fx_n=float(f["WFT_Fx"]), fy_n=float(f["WFT_Fy"]), fz_n=float(f["WFT_Fz"]),
            mx_nm=float(m["WFT_Mx"]), my_nm=float(m["WFT_My"]), mz_nm=float(m["WFT_Mz"]),
            wheel_angle_rad=int(a["WFT_Revolutions"]) * TWO_PI + angle,
            seq=seq,
            device_time_us=int(a["WFT_SampleTime"]),
        )


class GnssCanDecoder(_Decoder):
    """GNSS_Speed -> `GpsReading` (source CAN; `seq` is the frame's 8-bit counter)."""

    def __init__(self, db: cantools.database.Database) -> None:
        super().__init__([_message(db, "GNSS_Speed")])

    def feed(self, msg: can.Message, t_ns: int) -> GpsReading | None:
        decoded = self._decode(msg)
        if decoded is None:
            return None
        v = decoded[1]
        try:
            quality = FixQuality(int(v["GNSS_FixQuality"]))
        except ValueError:
            quality = FixQuality.INVALID
        self._counts["readings"] += 1
        return GpsReading(t_ns=t_ns, speed_m_s=float(v["GNSS_SpeedOverGround"]),
                          fix_quality=quality,
                          valid=bool(v["GNSS_Valid"]) and quality is not FixQuality.INVALID,
                          source=GpsSource.CAN, seq=int(v["GNSS_Seq"]))


class LaserCanDecoder(_Decoder):
    """Laser_Distance -> `LaserReading` (NaN distance when not valid)."""

    def __init__(self, db: cantools.database.Database) -> None:
        super().__init__([_message(db, "Laser_Distance")])

    def feed(self, msg: can.Message, t_ns: int) -> LaserReading | None:
        decoded = self._decode(msg)
        if decoded is None:
            return None
        v = decoded[1]
        valid = bool(v["Laser_Valid"])
        self._counts["readings"] += 1
        return LaserReading(t_ns, float(v["Laser_Distance"]) if valid else math.nan, valid)


SensorReading = WftReading | GpsReading | LaserReading


class CanSensorDecoder:
    """Dispatches frames to the WFT, GNSS and laser decoders; counts unknown ids."""

    def __init__(self, db: cantools.database.Database, *, wft: bool = True,
                 gnss: bool = True, laser: bool = True) -> None:
        self.decoders: list[WftDecoder | GnssCanDecoder | LaserCanDecoder] = []
        if wft:
            self.decoders.append(WftDecoder(db))
        if gnss:
            self.decoders.append(GnssCanDecoder(db))
        if laser:
            self.decoders.append(LaserCanDecoder(db))
        self._route = {fid: d for d in self.decoders for fid in d.frame_ids}
        self.unknown_id = 0

    def feed(self, msg: can.Message, t_ns: int) -> SensorReading | None:
        decoder = self._route.get(msg.arbitration_id)
        if decoder is None:
            self.unknown_id += 1
            return None
        return decoder.feed(msg, t_ns)

    def counters(self) -> dict[str, int]:
        out = {"unknown_id": self.unknown_id}
        for d in self.decoders:
            prefix = {WftDecoder: "wft", GnssCanDecoder: "gnss", LaserCanDecoder: "laser"}[
                type(d)
            ]
            out.update({f"{prefix}_{k}": v for k, v in d.counters().items()})
        return out

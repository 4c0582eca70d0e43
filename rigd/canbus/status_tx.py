"""Encoding rigd's health into the E2E-protected RigdStatus frame (configs/rigd.dbc)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cantools.database

from drivers.camera.base import CameraState
from rigd.canbus.e2e import STATUS_DATA_ID, protect
from rigd.canbus.protected_tx import ProtectedTx

MESSAGE_NAME = "RigdStatus"


@dataclass(frozen=True, slots=True)
class StatusReport:
    """What RigdStatus carries. Out-of-range values saturate; NaN latency sends the max."""

    camera_state: CameraState
    frame_rate_hz: float
    dropped_frames: int  # total since start; sent modulo 65536
    latency_p99_ms: float  # frame-to-CAN latency, 99th percentile; NaN: unknown
    queue_depth: int


def _clamp(value: float, lo: float, hi: float) -> float:
    return min(max(value, lo), hi)


def status_fields(report: StatusReport) -> dict[str, int | float]:
    rate = report.frame_rate_hz if math.isfinite(report.frame_rate_hz) else 0.0
    # unknown latency is reported as the worst value, never as a good one
    latency = report.latency_p99_ms if math.isfinite(report.latency_p99_ms) else 409.5
    return {
        "StatusCRC": 0,
        "StatusCounter": 0,
        "StatusCameraState": int(report.camera_state),
        "StatusFrameRate": _clamp(rate, 0.0, 6553.5),
        "StatusDroppedFrames": report.dropped_frames % 65536,
        "StatusLatencyP99": _clamp(latency, 0.0, 409.5),
        "StatusQueueDepth": max(0, min(report.queue_depth, 15)),
    }


def encode_status(
    message: cantools.database.Message,
    report: StatusReport,
    counter: int,
    data_id: int = STATUS_DATA_ID,
) -> bytes:
    """The 8 data bytes of RigdStatus with alive `counter` (0..14) and CRC."""
    return protect(data_id, message.encode(status_fields(report), strict=True), counter)


class StatusTx(ProtectedTx[StatusReport]):
    """Consecutive RigdStatus messages (`message(report)`); owns the status alive counter."""

    def __init__(self, db: cantools.database.Database, arbitration_id: int | None = None,
                 data_id: int = STATUS_DATA_ID) -> None:
        super().__init__(db, MESSAGE_NAME, encode_status, data_id, arbitration_id)

"""What the pipeline publishes to: CAN slip every frame, CAN status at 10 Hz, the recorder.

`CanSlipPublisher` is the pipeline's `SlipSender`: the ordered stage calls it first, for
every sample, valid or not (an invalid sample with its reason is what the brake controller
needs during a stall). `StatusPublisher.tick()` is called by the health loop at
`can.status_hz`. `RecorderPublisher` puts each frame, sample and its stage times on the
recorder's bounded queue (it never waits for the disk).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import can
import cantools.database

from rigd.canbus.bus import CanSender
from rigd.canbus.slip_tx import SlipTx
from rigd.canbus.status_tx import StatusReport, StatusTx
from rigd.measure.types import SlipSample
from rigd.record.writer import Recorder
from rigd.runtime.health import HealthMonitor, HealthSnapshot
from rigd.runtime.pipeline import Output

log = logging.getLogger(__name__)

#: called with every frame sent or received, and its direction ("tx" / "rx")
FrameHook = Callable[[can.Message, str], None]


def _send(sender: CanSender, msg: can.Message, on_frame: FrameHook | None) -> bool:
    """Send `msg` (never raises); a frame that went out is shown to `on_frame`."""
    ok = sender.send(msg)
    if ok and on_frame is not None:
        on_frame(msg, "tx")
    return ok


class CanSlipPublisher:
    """RigdSlip for every sample (the E2E counter advances per frame sent)."""

    def __init__(
        self,
        sender: CanSender,
        db: cantools.database.Database,
        slip_id: int | None = None,
        on_frame: FrameHook | None = None,
    ) -> None:
        self.sender = sender
        self.tx = SlipTx(db, slip_id)
        self._on_frame = on_frame

    def send_sample(self, sample: SlipSample) -> bool:
        return _send(self.sender, self.tx.message(sample), self._on_frame)


class StatusPublisher:
    """RigdStatus from the health figures (camera state, fps, drops, p99 latency)."""

    def __init__(
        self,
        sender: CanSender,
        db: cantools.database.Database,
        health: HealthMonitor,
        status_id: int | None = None,
        on_frame: FrameHook | None = None,
    ) -> None:
        self.sender = sender
        self.tx = StatusTx(db, status_id)
        self.health = health
        self.sent = 0
        self._on_frame = on_frame

    def tick(self, snap: HealthSnapshot | None = None) -> bool:
        s = snap or self.health.snapshot()
        report = StatusReport(
            camera_state=s.camera_state,
            frame_rate_hz=s.fps,
            dropped_frames=s.drops,
            latency_p99_ms=s.latency_ms.p99,
            queue_depth=s.queue_depth,
        )
        ok = _send(self.sender, self.tx.message(report), self._on_frame)
        self.sent += int(ok)
        return ok


def can_frame_dict(msg: can.Message, direction: str, t_ns: int) -> dict[str, Any]:
    """A CAN frame as the recording's /can message."""
    return {
        "arbitration_id": msg.arbitration_id,
        "is_extended": bool(msg.is_extended_id),
        "dlc": msg.dlc,
        "data": bytes(msg.data).hex(),
        "direction": direction,
        "channel": str(msg.channel or ""),
        "t_ns": t_ns,
    }


class RecorderPublisher:
    """Slip samples and per-frame stage times to MCAP (images: `Recorder.log_image` is the
    pipeline's `on_frame`, called for every frame received, dropped or not)."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder

    def publish(self, out: Output) -> None:
        rec = self.recorder
        now = time.monotonic_ns()
        rec.log("/slip", out.sample, now, out.sample.t_ns)
        if out.times is not None:
            t = out.times
            rec.log(
                "/diagnostics",
                {
                    "t_ns": now,
                    "stage_ms": {
                        "queue": t.queue_ms,
                        "extract": t.extract_ms,
                        "reorder": t.reorder_ms,
                        "update": t.update_ms,
                        "can": t.can_ms,
                    },
                    "frame_to_can_latency_ms": t.latency_ms,
                },
                now,
            )

    def can_frame(self, msg: can.Message, direction: str) -> None:
        now = time.monotonic_ns()
        self.recorder.log("/can", can_frame_dict(msg, direction, now), now)

    def health(self, s: HealthSnapshot, can_bus: dict[str, Any] | None = None) -> None:
        """The once-a-second summary: counters and percentiles over the window, and the
        CAN controller's state (`BusStateTracker.as_dict`)."""
        now = time.monotonic_ns()
        st = self.recorder.stats()
        self.recorder.log(
            "/diagnostics",
            {
                "t_ns": now,
                "fps": s.fps,
                "camera_state": s.camera_state,
                "queue_depths": {"frames": s.queue_depth, "frames_high_water": s.queue_high_water,
                                 "recorder": st.queue_depth},
                "drops": {"queue": s.queue_drops, "seq_gaps": s.seq_gaps, "stalls": s.stalls,
                          "disconnects": s.disconnects, "bad_frames": s.bad_frames,
                          "stale": s.stale, "overload": s.overload,
                          "can_errors": s.can_errors,
                          "recorder": st.dropped},
                "stage_ms": {name: {"p50": p.p50, "p99": p.p99, "max": p.max}
                             for name, p in s.stage_ms.items()},
                "frame_to_can_latency_ms": s.latency_ms.p99,
                "recorder": {"written": st.written, "dropped": st.dropped,
                             "bytes": st.bytes_written, "files": st.files,
                             "alarm": st.alarm or ""},
                "can_bus": can_bus or {},
            },
            now,
        )

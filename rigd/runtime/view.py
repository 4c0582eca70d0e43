"""The live view: slip, validity and decimated images in rerun, off the measurement path.

The ordered stage only puts a reference on a two-item `FrameQueue` (oldest dropped and
counted); a thread of its own talks to rerun. So a slow or absent viewer costs the
measurement nothing but that `put`. `mode = "serve"` starts rerun's gRPC server for a
viewer to connect to (`rerun --connect`), `mode = "save"` writes an .rrd file.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

from rigd.errors import ConfigError
from rigd.runtime.frame_queue import FrameQueue, QueueClosed
from rigd.runtime.pipeline import Output

log = logging.getLogger(__name__)


class LiveView:
    """A `Publisher` feeding rerun from its own thread."""

    def __init__(self, mode: str, every_n: int = 5, file: str = "",
                 config_file: str = "<config>") -> None:
        import rerun as rr

        self._rr = rr
        self.every_n = max(1, every_n)
        self.rec = rr.RecordingStream("rigd")
        if mode == "save":
            if not file:
                raise ConfigError(config_file, "view.file", "view.mode = 'save' needs a file")
            self.rec.save(file)
        elif mode == "serve":
            url = self.rec.serve_grpc()
            log.warning("live view: connect a viewer with `rerun --connect %s`", url)
        else:
            raise ConfigError(config_file, "view.mode", f"{mode!r} is not serve or save")
        self.mode = mode
        self._queue: FrameQueue[Output] = FrameQueue(2)
        self.shown = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="rigd-view", daemon=True)
        self._thread.start()

    @property
    def dropped(self) -> int:
        return self._queue.stats().dropped

    def publish(self, out: Output) -> None:
        self._queue.put(out)

    def _run(self) -> None:
        rr = self._rr
        while True:
            try:
                out = self._queue.get(timeout_s=0.5)
            except QueueClosed:
                return
            if out is None:
                continue
            try:
                self._show(rr, out)
                self.shown += 1
            except Exception:  # the view must never take the daemon down
                self.errors += 1
                if self.errors == 1:
                    log.exception("live view failed")

    def _show(self, rr: Any, out: Output) -> None:
        s = out.sample
        self.rec.set_time("frame", sequence=s.frame)
        self.rec.set_time("time", duration=s.t_ns * 1e-9)
        if math.isfinite(s.slip):
            self.rec.log("slip/dic", rr.Scalars([s.slip]))
        self.rec.log("slip/valid", rr.Scalars([1.0 if s.valid else 0.0]))
        self.rec.log("slip/reason", rr.Scalars([float(int(s.reason))]))
        if out.times is not None:
            self.rec.log("latency/frame_to_can_ms", rr.Scalars([out.times.latency_ms]))
        frame = out.frame
        if frame is not None and frame.seq % self.every_n == 0:
            self.rec.log("camera/image", rr.Image(frame.image))
            if math.isfinite(s.contact_y_px):
                w = frame.image.shape[1]
                self.rec.log("camera/image/contact",
                             rr.LineStrips2D([[[0.0, s.contact_y_px], [float(w), s.contact_y_px]]]))

    def close(self) -> None:
        self._queue.close()
        self._thread.join(timeout=5.0)
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception:
            log.exception("closing the live view failed")

"""`sim` backend: the synthetic contact-patch scene, rendered live, behind the camera API.

An emulated hardware trigger fires at `fps` on the monotonic clock from `open()`: frame
`seq` is the trigger count and `t_device_ns` the trigger time (on the host's monotonic
clock, as the rig's trigger line timestamps every sensor). A frame becomes readable
`transfer_latency_s` after its trigger. Like a real camera, the device buffers at most
`buffer_frames` frames: a reader that falls behind loses the oldest (counted as
`overruns`, and visible as sequence gaps).

Faults (all deterministic by `seed`), times in seconds since `open()`:

* `drop_probability`, `drop_seqs`: frames lost in transfer (sequence gaps).
* `late_probability`, `late_seqs`, `late_delay_s`: frames delivered late.
* `stall_s=(t0, t1)`: the trigger stops between t0 and t1 (no frames; `read_frame`
  raises `CameraTimeout` once its timeout passes); the count continues afterwards.
* `disconnect_s=(t0, t1)`: the device is gone: `read_frame` raises `CameraDisconnected`
  during the outage; afterwards frames continue (triggers kept counting, so the
  sequence jumps) and `reconnects` is incremented.
* `incomplete_probability`, `incomplete_seqs`: frames with lost packets: the image is
  cut off (zeros from a random row down) and the frame status is INCOMPLETE.
* `jitter_s`: trigger-time jitter (std); the truth has the real times.

`realtime=False` runs on a virtual clock (no sleeping) for fast tests and batch runs;
the timestamps are the same as in real time.

`render_process` (default: on when `realtime`): frames are rendered in a child process
(drivers.sim.render_process), the next one while the reader handles the current one if
it keeps up (on demand if it is behind, so no render is wasted on a frame it skips), so
rendering does not hold this process's GIL; the images are the same as rendered here.
This process then builds no textures or ray maps: trigger times and truth come from a
`drivers.sim.world.World` (`camera.world`; `camera.scene` shares it and builds its
pictures only if asked to render). A
slow child makes frames late (or a read time out), never wrong. If the child dies, reads
raise `CameraDisconnected` and the next reads restart it (counted in `reconnects` and
`render_process_lost`; the trigger kept counting, so the sequence jumps). Like any
multiprocessing "spawn" child it imports the main module again: a script that opens a
camera must do so under `if __name__ == "__main__":`.

Ground truth of any delivered frame: `truth_for(seq)`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.camera.base import Camera, CameraState, Frame, FrameStatus, check_fps, host_now_ns
from drivers.camera.errors import CameraDisconnected, CameraError, CameraTimeout
from drivers.sim.render_process import RenderProcessError, RenderServer
from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from drivers.sim.truth import TruthRow
from drivers.sim.world import World

log = logging.getLogger(__name__)

_RENDER_SLOTS = 4  # shared-memory slots: the frame being read, those ahead, stale ones
#: frames requested ahead of the reader, and only while it keeps up (it asked for its
#: last frame less than a period after the frame arrived: it reads the next one next). A
#: reader that is behind gets its frames rendered on demand: a frame rendered ahead that
#: it then skips (overruns) would be a wasted render on a core the daemon needs too.
#: Two ahead: the child renders at a lower priority (`_RENDER_NICE`), so it may lose the
#: CPU for a few milliseconds to the daemon; two periods of frames in hand absorb that.
_RENDER_AHEAD = 2
#: The render child's niceness: on the rig the camera costs the computer no CPU, so its
#: twin renders in the time the daemon and its measurement leave (a frame due is still
#: rendered first; only when the machine is saturated does it deliver late, not the
#: measurement run late).
_RENDER_NICE = 10
#: open(): the child imports numpy/OpenCV and builds its scene, ~1 s; its first start on a
#: machine also compiles the renderer's kernels (15 s measured on the 2-core VM, beside
#: nothing else; a slower or busier machine may take several times that)
_RENDER_START_S = 300.0
_RENDER_NOTICE_S = 5.0  # then the user is told why the camera takes so long to open
_RENDER_POLL_S = 0.05  # while the child restarts after a loss
_VIRTUAL_RENDER_WAIT_S = 30.0  # virtual clock: real seconds a frame's render may take


def _window(name: str, value: Sequence[float] | None) -> tuple[float, float] | None:
    if value is None:
        return None
    if len(value) != 2 or not (0 <= float(value[0]) < float(value[1])):
        raise CameraError(f"sim camera: {name} must be [t0, t1] with 0 <= t0 < t1 (seconds), "
                          f"got {value!r}")
    return float(value[0]), float(value[1])


class SimCamera(Camera):
    backend = "sim"

    def __init__(
        self,
        scenario: str = "braking-ramp",
        fps: float = 100.0,
        width: int = 640,
        height: int = 480,
        seed: int = 1,
        duration_s: float | None = None,
        overrides: dict[str, Any] | None = None,
        drop_probability: float = 0.0,
        drop_seqs: Sequence[int] = (),
        late_probability: float = 0.0,
        late_seqs: Sequence[int] = (),
        late_delay_s: float = 0.02,
        incomplete_probability: float = 0.0,
        incomplete_seqs: Sequence[int] = (),
        stall_s: Sequence[float] | None = None,
        disconnect_s: Sequence[float] | None = None,
        jitter_s: float = 0.0,
        buffer_frames: int = 4,
        transfer_latency_s: float = 0.002,
        realtime: bool = True,
        render_process: bool | None = None,
        **unknown: Any,
    ) -> None:
        super().__init__()
        if unknown:
            raise CameraError(
                f"sim camera: unknown option(s) {', '.join(sorted(unknown))} (known: "
                "scenario, fps, width, height, seed, duration_s, overrides, drop_probability, "
                "drop_seqs, late_probability, late_seqs, late_delay_s, incomplete_probability, "
                "incomplete_seqs, stall_s, disconnect_s, "
                "jitter_s, buffer_frames, transfer_latency_s, realtime, render_process)"
            )
        check_fps(fps, "sim")
        if not (0.0 <= drop_probability < 1.0 and 0.0 <= late_probability <= 1.0
                and 0.0 <= incomplete_probability <= 1.0):
            raise CameraError("sim camera: probabilities must be in [0, 1)")
        if buffer_frames < 1:
            raise CameraError(f"sim camera: buffer_frames must be >= 1, got {buffer_frames}")
        extra: dict[str, Any] = dict(overrides or {})
        extra.update(fps=float(fps), seed=int(seed), jitter_s=float(jitter_s))
        if (width, height) != (640, 480):
            extra.update(width_px=int(width), height_px=int(height))
        if duration_s is not None:
            extra["duration_s"] = float(duration_s)
        try:
            self.config = get_scenario(scenario, **extra)
        except (KeyError, ValueError, TypeError) as err:
            raise CameraError(f"sim camera: {err}") from err
        self.fps = float(fps)
        self.seed = int(seed)
        self.drop_probability = float(drop_probability)
        self.drop_seqs = frozenset(int(s) for s in drop_seqs)
        self.late_probability = float(late_probability)
        self.late_seqs = frozenset(int(s) for s in late_seqs)
        self.late_delay_s = float(late_delay_s)
        self.incomplete_probability = float(incomplete_probability)
        self.incomplete_seqs = frozenset(int(s) for s in incomplete_seqs)
        self.stall = _window("stall_s", stall_s)
        self.disconnect = _window("disconnect_s", disconnect_s)
        self.buffer_frames = int(buffer_frames)
        self.transfer_latency_s = float(transfer_latency_s)
        self.realtime = bool(realtime)
        #: render in a child process (the daemon's default); off: here, deterministic tests
        self.render_process = self.realtime if render_process is None else bool(render_process)
        self._renderer: RenderServer | None = None  # the running child, if any
        self._restarting: RenderServer | None = None  # a child starting after a loss
        self._render_unused = 0  # `unused` of the current server already counted
        self._opened = False  # between _open and _close: only then may a child be started
        self._world: World | None = None  # trigger times and truth (no textures)
        self._scene: Scene | None = None  # the renderer, built on its first render
        self._t0_ns = 0
        self._virtual_now_s = 0.0
        self._next_seq = 0
        self._in_outage = False
        self._rendered: tuple[int, npt.NDArray[np.uint8]] | None = None
        self._stall_seq = (
            math.ceil(self.stall[0] * self.fps - 1e-9) if self.stall is not None else None
        )

    # -- backend hooks ----------------------------------------------------------------
    def _open(self) -> None:
        self._stop_renderers()
        self._rendered = None
        if self.render_process:
            # This process keeps only the World (trigger times, truth): no textures.
            server = self._new_renderer()
            try:
                _ = self.world  # the trigger clock and the truth stay in this process
                if not server.wait_ready(_RENDER_NOTICE_S):
                    log.warning("sim camera: the render process is still starting after "
                                "%.0f s: its first start on this machine compiles the "
                                "renderer's kernels (once; cached by numba)", _RENDER_NOTICE_S)
                if not server.wait_ready(_RENDER_START_S - _RENDER_NOTICE_S):
                    raise CameraError(f"sim camera: render process did not start within "
                                      f"{_RENDER_START_S:.0f} s")
            except RenderProcessError as err:
                raise CameraError(f"sim camera: cannot start the render process: {err} "
                                  "(if it exited at once, see its error above: a script "
                                  "must open the camera under if __name__ == \"__main__\")"
                                  ) from err
            finally:
                if not server.ready:
                    server.stop()
            self._renderer = server
        else:
            # Build and warm up (textures and ray maps: the expensive part, at the first
            # render) before the trigger starts, and keep the frame.
            self._rendered = (0, self.scene.render_at(self.trigger_time_s(0), noise_key=0))
        self._opened = True
        self._t0_ns = host_now_ns()
        self._virtual_now_s = 0.0
        self._next_seq = 0
        self._in_outage = False
        if self._renderer is not None:
            try:  # the first frame is due right after the trigger starts: render it now
                self._prefetch(self._renderer, 0, _RENDER_AHEAD)
            except RenderProcessError as err:
                raise self._renderer_lost(err) from err

    def _close(self) -> None:
        self._opened = False
        self._rendered = None
        self._stop_renderers()

    # -- the render process ------------------------------------------------------------
    @property
    def render_pid(self) -> int | None:
        """Process id of the render child (None: rendering here, or not running)."""
        return None if self._renderer is None else self._renderer.pid

    def _new_renderer(self) -> RenderServer:
        server = RenderServer(self.config, slots=_RENDER_SLOTS, name="sim camera",
                              nice=_RENDER_NICE)
        self._render_unused = 0
        try:
            server.start()
        except (OSError, RenderProcessError) as err:
            raise CameraError(f"sim camera: cannot start the render process: {err}") from err
        return server

    def _stop_renderers(self) -> None:
        for server in (self._renderer, self._restarting):
            if server is not None:
                server.stop()
        self._renderer = self._restarting = None

    def _renderer_lost(self, err: RenderProcessError) -> CameraDisconnected:
        """Forget a dead child; the next read starts another (see `_restart_renderer`)."""
        if self._renderer is not None:
            self._renderer.stop()
            self._renderer = None
        self._rendered = None
        self.state = CameraState.DISCONNECTED
        self.count("render_process_lost")
        return CameraDisconnected(f"{err}; restarting it")

    def _restart_renderer(self, deadline_mono_s: float) -> None:
        """Start a new child (kept across reads while it builds its scene) until the
        monotonic deadline; `CameraDisconnected` while it is not ready."""

        def connect() -> bool:
            if self._restarting is None:
                self._restarting = self._new_renderer()
            try:
                ok = self._restarting.wait_ready(max(0.0, deadline_mono_s - time.monotonic()))
            except RenderProcessError as err:
                self._restarting.stop()
                self._restarting = None
                raise CameraDisconnected(str(err)) from err
            if ok:
                self._renderer, self._restarting = self._restarting, None
            return ok

        self.poll_reconnect(deadline_mono_s, connect, poll_s=_RENDER_POLL_S,
                            still_gone="sim camera: render process restarting",
                            back="sim camera: render process restarted")

    def _prefetch(self, server: RenderServer, first_seq: int, count: int) -> None:
        """Ask for the next `count` frames that will be delivered unless the reader falls
        behind (not the injected drops and outage frames), while slots are free."""
        for k in range(first_seq, first_seq + 4 * _RENDER_SLOTS):
            if count <= 0 or server.free_slots() == 0:
                return
            if self._dropped(k):
                continue
            t_k = self.trigger_time_s(k)
            if not self._in_window(self.disconnect, t_k):
                server.request(k, t_k)  # a no-op if already requested
                count -= 1

    def _image(self, seq: int, t_trig: float, deadline_s: float, ahead: bool
               ) -> npt.NDArray[np.uint8]:
        """The image of frame `seq`: from the render process, or rendered here. `ahead`:
        the reader asked less than a period after the frame arrived (it keeps up), so it
        will read the next frame next: worth rendering while it handles this one."""
        server = self._renderer
        if server is None:
            if self.render_process:  # closed (or the child lost) by another thread meanwhile
                raise CameraDisconnected("sim camera: render process stopped")
            return self.scene.render_at(t_trig, noise_key=seq)
        wait_s = (max(0.0, deadline_s - self._now_s()) if self.realtime
                  else _VIRTUAL_RENDER_WAIT_S)
        try:
            server.discard_below(seq)  # frames the reader skipped: not worth rendering
            image = server.take(seq, t_trig, wait_s)  # requests it if it was not
            if image is not None and ahead:  # rendered while the reader handles this one
                self._prefetch(server, seq + 1, _RENDER_AHEAD)
        except RenderProcessError as err:
            raise self._renderer_lost(err) from err
        finally:
            if server.unused > self._render_unused:  # rendered, then skipped by the reader
                self.count("render_unused", server.unused - self._render_unused)
                self._render_unused = server.unused
        if image is None:
            self._sleep_until(deadline_s)
            raise CameraTimeout(f"sim camera: frame {seq} not rendered within {wait_s:.3f} s "
                                "(render process behind)")
        return image

    @property
    def world(self) -> World:
        """Kinematics and geometry of the scene: trigger jitter and truth (no pictures)."""
        if self._world is None:
            self._world = World(self.config)
        return self._world

    @property
    def scene(self) -> Scene:
        """The renderer (sharing `world`); its textures and maps are built at its first
        render, so `scene.truth_at` alone costs no more than `world.truth_at`."""
        if self._scene is None:
            self._scene = Scene(self.config, world=self.world)
        return self._scene

    # -- trigger clock ----------------------------------------------------------------
    def trigger_time_s(self, seq: int) -> float:
        """Seconds after `open()` of trigger `seq` (stall and jitter included)."""
        k = int(seq)
        if self._stall_seq is not None and self.stall is not None and k >= self._stall_seq:
            nominal = self.stall[1] + (k - self._stall_seq) / self.fps
        else:
            nominal = k / self.fps
        jitter = self.world.time_s(k) - k / self.fps  # the scene's seeded trigger jitter
        return max(0.0, nominal + jitter)

    def truth_for(self, seq: int) -> TruthRow:
        """Ground truth of frame `seq` (image quantities in the undistorted image)."""
        return self.world.truth_at(self.trigger_time_s(seq), frame=int(seq))

    def _now_s(self) -> float:
        if self.realtime:
            return (time.monotonic_ns() - self._t0_ns) * 1e-9
        return self._virtual_now_s

    def _sleep_until(self, t_s: float) -> None:
        if self.realtime:
            dt = t_s - self._now_s()
            if dt > 0:
                time.sleep(dt)
        else:
            self._virtual_now_s = max(self._virtual_now_s, t_s)

    def _dropped(self, seq: int) -> bool:
        if seq in self.drop_seqs:
            return True
        if self.drop_probability > 0:
            u = np.random.default_rng([self.seed, 11, seq]).random()
            return bool(u < self.drop_probability)
        return False

    def _late_s(self, seq: int) -> float:
        late = seq in self.late_seqs
        if not late and self.late_probability > 0:
            late = bool(np.random.default_rng([self.seed, 12, seq]).random()
                        < self.late_probability)
        return self.late_delay_s if late else 0.0

    def _incomplete_row(self, seq: int, rows: int) -> int | None:
        hit = seq in self.incomplete_seqs
        rng = np.random.default_rng([self.seed, 13, seq])
        if not hit and self.incomplete_probability > 0:
            hit = bool(rng.random() < self.incomplete_probability)
        return int(rng.integers(rows // 4, rows)) if hit else None

    def _in_window(self, window: tuple[float, float] | None, t_s: float) -> bool:
        return window is not None and window[0] <= t_s < window[1]

    # -- reading ----------------------------------------------------------------------
    def _read_internal(self, timeout_s: float) -> Frame:
        if self.render_process and self._renderer is None:
            if not self._opened:  # e.g. closed by another thread while we read
                raise CameraError("sim camera: not open")
            self._restart_renderer(time.monotonic() + max(0.0, timeout_s))
        deadline = self._now_s() + max(0.0, timeout_s)
        while True:
            now = self._now_s()
            if self._in_window(self.disconnect, now):
                assert self.disconnect is not None
                self._in_outage = True
                self.state = CameraState.DISCONNECTED
                # A driver notices a vanished device quickly (I/O error), not at once.
                self._sleep_until(min(deadline, self.disconnect[1], now + 0.02))
                raise CameraDisconnected("sim camera: device disconnected (injected fault)")
            if self._in_outage:
                self._in_outage = False
                self.note_reconnect()
            seq = self._next_seq
            t_trig = self.trigger_time_s(seq)
            if self._in_window(self.disconnect, t_trig):
                assert self.disconnect is not None
                if now < self.disconnect[0]:
                    # The outage has not begun: wait for it (or for the timeout).
                    if deadline < self.disconnect[0]:
                        self._sleep_until(deadline)
                        raise CameraTimeout(f"sim camera: no frame within {timeout_s:.3f} s")
                    self._sleep_until(self.disconnect[0])
                    continue
                self.count("lost_disconnected")  # triggered while the device was away
                self._next_seq += 1
                continue
            # The device keeps `buffer_frames` frames; older ones are overwritten.
            oldest_kept = now - self.buffer_frames / self.fps
            if t_trig + self.transfer_latency_s < oldest_kept:
                self.count("overruns")
                self._next_seq += 1
                continue
            if self._dropped(seq):
                self.count("dropped_injected")
                self._next_seq += 1
                continue
            t_avail = t_trig + self.transfer_latency_s + self._late_s(seq)
            # A local: a close() from another thread clears `_rendered` while we sleep.
            rendered = self._rendered
            if rendered is None or rendered[0] != seq:
                # Render ahead of the deadline, so the delivery time is the trigger's.
                rendered = (seq, self._image(
                    seq, t_trig, deadline, ahead=now < t_avail + 1.0 / self.fps))
                self._rendered = rendered
            if t_avail > deadline:
                self._sleep_until(deadline)
                raise CameraTimeout(
                    f"sim camera: no frame within {timeout_s:.3f} s (trigger stopped?)"
                )
            self._sleep_until(t_avail)
            if self._in_window(self.disconnect, self._now_s()):
                continue  # the device vanished while the frame was in transfer
            if not self._opened:
                raise CameraError("sim camera: closed while reading")
            image = rendered[1]
            self._rendered = None
            status = FrameStatus.OK
            cut = self._incomplete_row(seq, image.shape[0])
            if cut is not None:
                image = image.copy()
                image[cut:] = 0  # the missing packets: the rest of the frame never came
                status = FrameStatus.INCOMPLETE
            self._next_seq = seq + 1
            if self._late_s(seq) > 0:
                self.count("late_injected")
            t_host = host_now_ns() if self.realtime else self._t0_ns + round(self._now_s() * 1e9)
            return Frame(
                seq=seq,
                t_device_ns=self._t0_ns + round(t_trig * 1e9),
                t_host_ns=t_host,
                image=image,
                status=status,
            )

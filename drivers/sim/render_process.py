"""Render the simulated scene in a child process, into a shared-memory ring of frame slots.

Why: rendering a 640x480 frame is several milliseconds of numpy/OpenCV work, and in the
daemon's process it competes for the GIL with the measurement. A child process renders on
the other core; the parent only copies finished images out of shared memory.

Protocol (one duplex pipe):

* parent -> child: `_Render(slot, seq, t_s)` render frame `seq` at scene time `t_s` into
  `slot` (queued requests lowest seq first: the one a reader waits for); `_Floor(seq)`
  requests below `seq` are no longer wanted (skip them, so a reader that fell behind does
  not leave the child rendering stale frames); `_Stop()`.
* child -> parent: `_Ready(pid)` once its `Scene` is built and warmed up, then one
  `_Done(slot, seq)` or `_Skipped(slot, seq)` per request, or `_Failed(text)` (then exits).

A slot belongs to the child from the request until its reply, then to the parent until the
parent has copied the image out (`take`); so the child never writes a slot the parent is
reading, and each slot carries the seq it holds, checked on every copy (seq and image must
correspond). The ring is preallocated: at most `slots` requests are outstanding.

Lifetime: the child is a daemon process (terminated at the parent's normal exit), ignores
SIGINT and SIGTERM (the parent decides when to stop), and exits when its pipe reaches
EOF, i.e. when the parent dies however it dies. The shared memory is unlinked as soon as
the child has attached (the mapping lives on in both processes), so nothing is left in
/dev/shm even if the parent is killed; before that, multiprocessing's resource tracker removes it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
import traceback
from collections import deque
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from multiprocessing.shared_memory import SharedMemory
from typing import NoReturn

import numpy as np
import numpy.typing as npt

from drivers.gc_freeze import freeze_startup_objects
from drivers.priority import change_own_priority
from drivers.sim.config import SceneConfig

U8 = npt.NDArray[np.uint8]

_HEADER_BYTES = 8  # per slot: the int64 seq the slot holds (-1: none)


class RenderProcessError(RuntimeError):
    """The render process failed (could not start, broke the protocol)."""


class RenderProcessLost(RenderProcessError):
    """The render process died or stopped answering; this server is finished."""


# -- messages (small, picklable) ---------------------------------------------------------
@dataclass(frozen=True, slots=True)
class _Render:
    slot: int
    seq: int
    t_s: float


@dataclass(frozen=True, slots=True)
class _Floor:
    seq: int


@dataclass(frozen=True, slots=True)
class _Stop:
    pass


@dataclass(frozen=True, slots=True)
class _Ready:
    pid: int


@dataclass(frozen=True, slots=True)
class _Done:
    slot: int
    seq: int


@dataclass(frozen=True, slots=True)
class _Skipped:
    slot: int
    seq: int


@dataclass(frozen=True, slots=True)
class _Failed:
    text: str


def _views(buf: memoryview | None, slots: int, shape: tuple[int, int]
           ) -> tuple[npt.NDArray[np.int64], U8]:
    """The ring's seq headers and image slots as arrays over the shared buffer."""
    if buf is None:
        raise RenderProcessError("shared memory is closed")
    seqs = np.ndarray((slots,), np.int64, buffer=buf)
    images = np.ndarray((slots, *shape), np.uint8, buffer=buf, offset=_HEADER_BYTES * slots)
    return seqs, images


# -- child -------------------------------------------------------------------------------
def _serve(config: SceneConfig, shm_name: str, slots: int, shape: tuple[int, int],
           conn: Connection, cv_threads: int | None, nice: int = 0) -> None:
    """The child's main: build the scene once, then render requests until stopped or EOF."""
    # Ctrl-C (the whole process group) and a service stop (the whole cgroup) are for the
    # parent, which stops this child when done; the pipe's EOF ends it if the parent dies
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        change_own_priority(nice)  # before its threads (OpenCV's) start: they inherit it
        import cv2

        from drivers.sim.scene import Scene

        if cv_threads is not None:
            cv2.setNumThreads(cv_threads)  # 1: leave the other core to the daemon
        shm = SharedMemory(name=shm_name)
        seqs, images = _views(shm.buf, slots, shape)
        scene = Scene(config)
        warm = scene.render_at(0.0, noise_key=0)  # first touch of textures and maps
        if warm.shape != shape or warm.dtype != np.uint8:
            raise RenderProcessError(f"scene renders {warm.shape} {warm.dtype}, "
                                     f"slots hold {shape} uint8")
    except BaseException as err:  # reported to the parent, then exit
        with contextlib.suppress(OSError):
            conn.send(_Failed(f"{type(err).__name__}: {err}"))
        return
    todo: deque[_Render] = deque()
    floor = -1
    freeze_startup_objects()  # no full collection's walk (tens of ms) between frames
    try:
        conn.send(_Ready(os.getpid()))
        while True:
            # Block only when idle; otherwise take whatever arrived (floors, a stop) first.
            while not todo or conn.poll(0):
                msg = conn.recv()
                if isinstance(msg, _Stop):
                    return
                if isinstance(msg, _Floor):
                    floor = max(floor, msg.seq)
                elif isinstance(msg, _Render):
                    todo.append(msg)
            # Lowest seq first: that is the frame a reader waits for; the rest is ahead.
            req = min(todo, key=lambda r: r.seq)
            todo.remove(req)
            if req.seq < floor:
                conn.send(_Skipped(req.slot, req.seq))
                continue
            seqs[req.slot] = -1  # while being written the slot holds no valid frame
            scene.render_at(req.t_s, noise_key=req.seq, out=images[req.slot])
            seqs[req.slot] = req.seq
            conn.send(_Done(req.slot, req.seq))
    except (EOFError, OSError):
        return  # the parent is gone (or closed the pipe): nothing left to render for
    except BaseException:  # reported to the parent, then exit
        with contextlib.suppress(OSError):
            conn.send(_Failed(traceback.format_exc(limit=4)))
    finally:
        del seqs, images  # release the exported buffer before closing the mapping
        shm.close()
        conn.close()


# -- parent ------------------------------------------------------------------------------
class RenderServer:
    """Parent-side handle of one render child. Not thread-safe: one reader."""

    # cv_threads 1: a render is ~4 ms on one thread (well inside the 10 ms period), and
    # OpenCV's second thread only added CPU (~10 %, sync and small chunks) on this 2-core
    # machine, where the daemon needs the other core. None: OpenCV's default.
    # nice > 0: the child's scheduling priority is lowered by that much (it then renders
    # in the CPU time the others leave; requests made ahead absorb the delays).
    def __init__(self, config: SceneConfig, *, slots: int = 4, cv_threads: int | None = 1,
                 hang_s: float = 5.0, name: str = "sim render", nice: int = 0) -> None:
        if slots < 1:
            raise RenderProcessError(f"{name}: slots must be >= 1, got {slots}")
        self.config = config
        self.slots = int(slots)
        self.shape = (int(config.camera.height_px), int(config.camera.width_px))
        self.cv_threads = cv_threads
        self.nice = max(0, int(nice))
        self.hang_s = float(hang_s)  # no answer this long with work queued: treat as dead
        self.name = name
        self._shm: SharedMemory | None = None
        self._unlinked = False
        self._seqs: npt.NDArray[np.int64] | None = None
        self._images: U8 | None = None
        self._conn: Connection | None = None
        self._proc: BaseProcess | None = None
        self._pid: int | None = None
        self._exitcode: int | None = None
        self._ready = False
        self._free: list[int] = list(range(self.slots))
        self._slot_of: dict[int, int] = {}  # wanted seq -> its slot (in flight or done)
        self._done: set[int] = set()  # wanted seqs whose image is in their slot
        self._orphans: dict[int, int] = {}  # unwanted seq -> slot, reply still to come
        self._in_flight = 0
        self._last_answer_s = 0.0
        self._floor = -1
        self.stopped = False
        #: frames rendered that nobody took (discarded after rendering): wasted work
        self.unused = 0

    # -- lifetime ---------------------------------------------------------------------
    def start(self) -> None:
        """Spawn the child (returns at once; see `wait_ready`)."""
        if self._proc is not None or self.stopped:
            raise RenderProcessError(f"{self.name}: already started")
        # spawn, not fork: the daemon has threads (and locks held by them) by now
        ctx = get_context("spawn")
        h, w = self.shape
        self._shm = SharedMemory(create=True, size=self.slots * (_HEADER_BYTES + h * w))
        self._seqs, self._images = _views(self._shm.buf, self.slots, self.shape)
        self._seqs[:] = -1
        parent_conn, child_conn = ctx.Pipe(duplex=True)
        proc = ctx.Process(
            target=_serve, name=f"{self.name} render", daemon=True,
            args=(self.config, self._shm.name, self.slots, self.shape, child_conn,
                  self.cv_threads, self.nice),
        )
        try:
            proc.start()
        except BaseException:
            parent_conn.close()
            child_conn.close()
            self._release_shm()
            self.stopped = True
            raise
        child_conn.close()  # the child holds its own copy; ours would hide the child's EOF
        self._conn, self._proc, self._pid = parent_conn, proc, proc.pid

    def wait_ready(self, timeout_s: float) -> bool:
        """True once the child has built its scene; False if not yet after `timeout_s`."""
        if self._ready:
            return True
        if self._conn is None:
            raise RenderProcessError(f"{self.name}: not started")
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            left = deadline - time.monotonic()
            if not self._wait_readable(max(0.0, left)):
                return False
            msg = self._recv()
            if isinstance(msg, _Ready):
                self._ready = True
                self._pid = msg.pid
                self._unlink()  # both sides are attached: the name is no longer needed
                self._last_answer_s = time.monotonic()
                return True
            self._unexpected(msg)

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the child and free the shared memory. Idempotent; never raises."""
        self.stopped = True
        proc, self._proc = self._proc, None
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(OSError, ValueError):
                conn.send(_Stop())
        if proc is not None:
            proc.join(timeout_s)
            if proc.is_alive():
                proc.terminate()
                proc.join(1.0)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
            self._exitcode = proc.exitcode
            with contextlib.suppress(ValueError):
                proc.close()  # its sentinel and pipe fds (ValueError: still running)
        if conn is not None:
            conn.close()
        self._release_shm()

    @property
    def pid(self) -> int | None:
        return self._pid

    @property
    def ready(self) -> bool:
        return self._ready and not self.stopped

    @property
    def shm_name(self) -> str | None:
        return None if self._shm is None else self._shm.name

    # -- frames -----------------------------------------------------------------------
    def requested(self, seq: int) -> bool:
        return seq in self._slot_of

    def free_slots(self) -> int:
        return len(self._free)

    def request(self, seq: int, t_s: float) -> bool:
        """Ask for frame `seq` at scene time `t_s`; False if no slot is free (try later).
        A seq already requested is not requested twice."""
        if seq in self._slot_of:
            return True
        if not self._free:
            return False
        self._require_ready()
        if seq < self._floor:
            raise RenderProcessError(f"{self.name}: frame {seq} requested below the floor "
                                     f"{self._floor} (seqs must not go back)")
        slot = self._free.pop()
        seqs = self._seqs  # a local: stop() from another thread may drop the views
        if seqs is not None:
            seqs[slot] = -1  # no stale header may pass for this request's answer
        self._send(_Render(slot, int(seq), float(t_s)))
        self._slot_of[seq] = slot
        if self._in_flight == 0:
            self._last_answer_s = time.monotonic()  # the hang clock starts with the work
        self._in_flight += 1
        return True

    def discard_below(self, seq: int) -> None:
        """Frames before `seq` are not wanted any more: free their slots (at once if
        rendered, else when the child answers) and tell the child to skip them."""
        if seq <= self._floor:
            return
        self._floor = seq
        stale = [s for s in self._slot_of if s < seq]
        for s in stale:
            slot = self._slot_of.pop(s)
            if s in self._done:
                self._done.discard(s)
                self._free.append(slot)
                self.unused += 1
            else:
                self._orphans[s] = slot
        if stale:
            self._send(_Floor(seq))

    def take(self, seq: int, t_s: float, timeout_s: float) -> U8 | None:
        """A copy of frame `seq` (requested now if it was not), or None if it is not
        rendered within `timeout_s`. `RenderProcessLost` if the child died or hung."""
        self._require_ready()
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            if seq not in self._slot_of and not self.request(seq, t_s) and not self._in_flight:
                self._evict_done()  # every slot holds a later prefetched frame: drop them
                continue
            # Answers that came while we were away first: they are progress, not a hang.
            # A slot whose header already shows the frame has its answer sent or about to
            # be: wait for it (up to the deadline: a child stopped between the header and
            # the answer must make the frame late, not block a recv for ever). Only the
            # answer makes the image ours: the header alone is no memory barrier.
            while seq not in self._done:
                if self._header_done(seq):
                    if not self._wait_readable(max(0.0, deadline - time.monotonic())):
                        break
                elif not self._readable_now():
                    break
                self._handle(self._recv())
            if seq in self._done:
                break
            now = time.monotonic()
            if self._in_flight and now - self._last_answer_s > self.hang_s:
                self._lose(f"no answer for {now - self._last_answer_s:.1f} s "
                           f"({self._in_flight} frames queued)")
            left = deadline - now
            if left <= 0:
                return None
            if self._wait_readable(min(left, self.hang_s)):
                self._handle(self._recv())
        seqs, images = self._seqs, self._images
        if seqs is None or images is None:
            raise RenderProcessLost(f"{self.name}: render process is stopped")
        slot = self._slot_of.pop(seq)
        self._done.discard(seq)
        image: U8 = images[slot].copy()  # the slot is reused once we let go of it
        held = int(seqs[slot])
        self._free.append(slot)
        if held != seq:
            raise RenderProcessError(f"{self.name}: slot {slot} holds frame {held}, "
                                     f"expected {seq} (protocol broken)")
        return image

    # -- internals --------------------------------------------------------------------
    def _header_done(self, seq: int) -> bool:
        slot = self._slot_of.get(seq)
        seqs = self._seqs  # a local: stop() from another thread may drop the views
        return slot is not None and seqs is not None and int(seqs[slot]) == seq

    def _evict_done(self) -> None:
        for s in [s for s in self._slot_of if s in self._done]:
            self._done.discard(s)
            self._free.append(self._slot_of.pop(s))
            self.unused += 1

    def _require_ready(self) -> None:
        if self.stopped or self._conn is None:
            raise RenderProcessLost(f"{self.name}: render process is stopped")
        if not self._ready:
            raise RenderProcessError(f"{self.name}: render process not ready yet")

    def _handle(self, msg: object) -> None:
        if isinstance(msg, _Done | _Skipped):
            self._in_flight -= 1
            self._last_answer_s = time.monotonic()
            if msg.seq in self._orphans:
                self._free.append(self._orphans.pop(msg.seq))
                self.unused += isinstance(msg, _Done)
            elif self._slot_of.get(msg.seq) == msg.slot and isinstance(msg, _Done):
                self._done.add(msg.seq)
            else:
                self._lose(f"answer for frame {msg.seq} in slot {msg.slot} that was not "
                           "asked for (protocol broken)")
            return
        self._unexpected(msg)

    def _unexpected(self, msg: object) -> NoReturn:
        if isinstance(msg, _Failed):
            self._lose(f"failed: {msg.text.strip()}")
        self._lose(f"unexpected message {msg!r}")

    def _live(self) -> tuple[Connection, BaseProcess]:
        """The pipe and the child, or `RenderProcessLost` if stopped (e.g. by a `stop`
        from another thread while a reader waits)."""
        conn, proc = self._conn, self._proc
        if conn is None or proc is None:
            raise RenderProcessLost(f"{self.name}: render process is stopped")
        return conn, proc

    def _wait_readable(self, timeout_s: float) -> bool:
        """Wait for a message or the child's exit; `RenderProcessLost` on exit."""
        conn, proc = self._live()
        try:
            sentinel = proc.sentinel
            ready = wait([conn, sentinel], timeout_s)
        except (OSError, ValueError):
            self._lose("stopped (pipe closed)")
        if conn in ready:
            return True  # a message (or EOF, seen by _recv)
        if sentinel in ready:
            self._lose("exited")
        return False

    def _readable_now(self) -> bool:
        conn, _ = self._live()
        try:
            return conn.poll(0)
        except (EOFError, OSError, ValueError):
            return True  # let _recv report it

    def _recv(self) -> object:
        conn, _ = self._live()
        try:
            msg: object = conn.recv()
        except (EOFError, OSError, ValueError):
            self._lose("exited")
        return msg

    def _send(self, msg: object) -> None:
        conn, _ = self._live()
        try:
            conn.send(msg)
        except (OSError, ValueError):
            self._lose("exited (pipe closed)")

    def _lose(self, why: str) -> NoReturn:
        """Stop everything and raise `RenderProcessLost` naming the child and the cause."""
        self.stop(timeout_s=0.5)
        code = self._exitcode
        how = ""
        if code is not None and code < 0:
            with contextlib.suppress(ValueError):
                how = f", killed by {signal.Signals(-code).name}"
        elif code is not None:
            how = f", exit code {code}"
        raise RenderProcessLost(f"{self.name}: render process (pid {self._pid}) {why}{how}")

    def _unlink(self) -> None:
        if self._shm is not None and not self._unlinked:
            self._unlinked = True
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()

    def _release_shm(self) -> None:
        self._seqs = self._images = None  # drop the views before closing the mapping
        if self._shm is not None:
            self._unlink()
            # BufferError: a reader thread still holds a view (stop() from another
            # thread); the mapping goes with the last view, the name is already gone.
            with contextlib.suppress(BufferError):
                self._shm.close()
            self._shm = None

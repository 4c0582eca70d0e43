"""The measurement in its own process: `MeasureProcess` is the pipeline's `Estimator`, with
the `SlipEstimator` running in a spawned child.

Why: the daemon's process runs a dozen threads (camera, CAN, recorder, sensor readers,
health, terminal) that all take the GIL now and then. The ordered stage releases the GIL
in every OpenCV call (a dozen per frame) and then has to win it back: behind a thread
running Python that costs up to the interpreter's switch interval (5 ms) each time, which
is how an 8 ms update became 15-30 ms in the daemon. In its own process the measurement
has a GIL of its own, shared only by its feature workers, which sit in OpenCV.

Frames travel through a shared-memory ring (one copy in, one copy out); the messages are
small. Protocol (two pipes):

* parent -> child, from any thread under one lock: `_Ring(name, slots, slot_bytes)` (the
  ring to attach), `_Extract(token, slot)` (frame `token` is in `slot`: extract its
  features in the child's worker pool), `_Update(token, t_ns, frame, req)`, `_Invalid(t_ns,
  frame, reason, req)` (in frame order, as the pipeline calls them), `_Discard(token)`
  (frame `token` will not be measured: the pipeline shed it), `_Stop()`.
* child -> parent, read by the ordered stage only: `_Ready(pid, nice, cpus)`, then one
  `_Result` per `_Update` / `_Invalid`, in order, carrying its request's `req`, or
  `_Failed(text)` before exiting.

Updates may be pipelined (`submit_update` / `submit_invalid`, then `collect` each ticket
in turn): the next frame's request reaches the child while the parent still reads,
sends and publishes the previous result, so a backlog drains at the child's pace. The
results carry their request's number: one that arrives before it is collected waits in
a stash, and a ticket of a child that has since been lost fails at once.

A slot's header holds the token it carries; the parent writes a slot only when its header
says free (-1) and the child frees it once it has copied the frame out, so a frame is
never overwritten before it is read, and the child checks that the slot holds the token
it was told (frame and features must correspond).

The child is a daemon process that exits when its pipe closes, so it never outlives the
daemon. If it dies or hangs, the call that notices raises `MeasureProcessLost` (the
pipeline turns that into an invalid sample) and the next call starts a new child: the
measurement restarts from scratch, as after a camera gap.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from multiprocessing.shared_memory import SharedMemory
from typing import Any, overload

import numpy as np
import numpy.typing as npt

from drivers.cpu_affinity import allowed_cpus, cpu_list, pin_process
from rigd.errors import RigdError
from rigd.measure.types import Reason, SlipSample
from rigd.runtime.rate_log import RateLimitedLog

log = logging.getLogger(__name__)

_HEADER_INTS = 8  # per slot: token, ndim, shape[0..2], 3 spare (int64)
_FREE = -1
_MAX_PENDING = 64  # extracted frames waiting for their update, at most


#: The child's start: its imports, then the estimator's compiled kernels, loaded from numba's
#: cache in ~2 s, but compiled on a machine's first start: 67 s measured on the 2-core VM
#: while it was busy, 27 s quiet with half compiled aside (rigd.measure.kernels); it had
#: timed out at 60 s, `rigd run` failing on a fresh machine. A child that dies is
#: seen at once (its sentinel); only a hung one waits this long.
_START_TIMEOUT_S = 600.0
_START_NOTICE_S = 5.0  # then the user is told why the start takes so long
_NO_REPLY = object()  # `_wait_reply`: the child sent nothing


class MeasureProcessError(RigdError, RuntimeError):
    """The measurement process could not start or broke the protocol (a RigdError: the
    commands report it without a traceback)."""


class MeasureProcessLost(MeasureProcessError):
    """The measurement process died or stopped answering (a new one starts on next use)."""


# -- messages ----------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class _Ring:
    name: str
    slots: int
    slot_bytes: int


@dataclass(frozen=True, slots=True)
class _Extract:
    token: int
    slot: int


@dataclass(frozen=True, slots=True)
class _Update:
    token: int
    t_ns: int
    frame: int
    req: int


@dataclass(frozen=True, slots=True)
class _Invalid:
    t_ns: int
    frame: int
    reason: int
    req: int


@dataclass(frozen=True, slots=True)
class _Discard:
    """An extracted frame that will not be measured (shed by the pipeline): drop it."""

    token: int


@dataclass(frozen=True, slots=True)
class _Stop:
    pass


@dataclass(frozen=True, slots=True)
class _Ready:
    pid: int
    nice: int  # the child's niceness once it applied `nice` (or failed to)
    cpus: tuple[int, ...]  # the CPUs it may run on once it applied `cpus` (or failed to)


@dataclass(frozen=True, slots=True)
class _Failed:
    text: str


@dataclass(frozen=True, slots=True)
class _Result:
    sample: SlipSample
    quality: dict[str, float]
    debug: Any  # PairDebug of the pair, when asked for (the live view), else None
    extract_ms: float  # the child's feature extraction of this frame (0 for _Invalid)
    update_ms: float  # the child's ordered update
    wait_ms: float  # the update waiting for its frame's features
    req: int  # the request it answers


@dataclass(frozen=True, slots=True)
class Token:
    """What `extract` hands the pipeline for `update`: the frame's number in this ring."""

    value: int
    generation: int  # which child it was sent to (a restarted child never saw it)


@dataclass(frozen=True, slots=True)
class Ticket:
    """An update or invalid request sent to the child, to `collect` its sample."""

    req: int
    generation: int  # the child it was sent to
    frame: int


def _ring_views(buf: memoryview, slots: int, slot_bytes: int
                ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8]]:
    headers = np.ndarray((slots, _HEADER_INTS), np.int64, buffer=buf)
    data = np.ndarray((slots, slot_bytes), np.uint8, buffer=buf,
                      offset=slots * _HEADER_INTS * 8)
    return headers, data


# -- child -------------------------------------------------------------------------------
@dataclass
class _ChildState:
    headers: npt.NDArray[np.int64] | None = None
    data: npt.NDArray[np.uint8] | None = None
    shm: SharedMemory | None = None
    futures: dict[int, Any] = field(default_factory=dict)
    slots: dict[int, int] = field(default_factory=dict)  # token -> the ring slot it is in
    #: extractions not finished yet (still reading their ring), whoever holds their future
    extracting: set[Any] = field(default_factory=set)

    def drop(self, token: int) -> None:
        """Frame `token`'s extraction will not be asked for: cancelled if it has not
        started (and its ring slot freed here, as the copy would have), else left to
        finish (it frees the slot) and its result dropped."""
        fut = self.futures.pop(token, None)
        slot = self.slots.pop(token, None)
        headers = self.headers
        if (fut is not None and fut.cancel() and slot is not None and headers is not None
                and int(headers[slot, 0]) == token):
            headers[slot, 0] = _FREE


def _child_main(config: Any, calibration: Any, seed: int, workers: int, debug: bool,
                cv_threads: int | None, nice: int, cpus: frozenset[int] | None,
                overlap: bool, bootstrap_aside: bool,
                requests: Connection, replies: Connection) -> None:
    """Build the estimator, then serve: extractions in a pool, updates in order."""
    # Ctrl-C and a service stop reach the whole process group / cgroup: they are for the
    # daemon, which drains the pipeline (its last updates still need this process) and
    # then stops it; if the daemon dies instead, the pipe's EOF ends this process.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # Before the pool's and OpenCV's threads start: they inherit this thread's priority
    # and CPUs. The CPUs are set on every thread the process has already (numpy's import,
    # in the spawn, started OpenBLAS's). Refused (no privilege, a CPU outside the
    # cpuset): the daemon logs it from _Ready, naming the config key.
    from drivers.gc_freeze import freeze_startup_objects
    from drivers.priority import change_own_priority

    change_own_priority(nice, warn=False)
    if cpus:
        pin_process(cpus, quiet=True)
    import queue
    from concurrent.futures import ThreadPoolExecutor
    from concurrent.futures import wait as futures_wait

    try:
        import cv2

        from rigd.measure.bootstrap_aside import BootstrapAside
        from rigd.measure.estimator import SlipEstimator, set_step_overlap

        if cv_threads is not None:
            cv2.setNumThreads(cv_threads)
        set_step_overlap(overlap)

        est = SlipEstimator(config, calibration, seed=seed)
        # the frame-order calls: bootstrapping pairs beside the stream, or in turn
        turn: SlipEstimator | BootstrapAside = BootstrapAside(est) if bootstrap_aside else est
    except BaseException as err:
        with contextlib.suppress(OSError):
            replies.send(_Failed(f"{type(err).__name__}: {err}"))
        return
    state = _ChildState()
    extract_errors = RateLimitedLog(log, "feature extraction failed in the measurement process")
    update_errors = RateLimitedLog(log, "estimator update failed")
    prepare_errors = RateLimitedLog(log, "preparing the next pair failed")
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="measure-extract")
    ordered: queue.SimpleQueue[_Update | _Invalid | None] = queue.SimpleQueue()

    def extract(msg: _Extract) -> tuple[Any, float]:
        t0 = time.perf_counter()
        headers, data = state.headers, state.data
        assert headers is not None and data is not None
        head = headers[msg.slot]
        if int(head[0]) != msg.token:
            raise MeasureProcessError(f"slot {msg.slot} holds frame {int(head[0])}, "
                                      f"expected {msg.token}")
        ndim = int(head[1])
        shape = tuple(int(s) for s in head[2:2 + ndim])
        n = int(np.prod(shape))
        image = data[msg.slot, :n].reshape(shape).copy()
        head[0] = _FREE  # copied out: the parent may reuse the slot
        features = est.extract(image)
        return features, (time.perf_counter() - t0) * 1e3

    def ordered_loop() -> None:
        while True:
            msg = ordered.get()
            if msg is None:
                if isinstance(turn, BootstrapAside):
                    turn.wait(5.0)  # not torn down mid-OpenCV call as the process exits
                return
            t0 = time.perf_counter()
            extract_ms = wait_ms = 0.0
            if isinstance(msg, _Invalid):
                sample = turn.invalid(msg.t_ns, msg.frame, Reason(msg.reason))
            else:
                fut = state.futures.pop(msg.token, None)
                state.slots.pop(msg.token, None)
                try:
                    if fut is None:
                        raise MeasureProcessError(f"frame {msg.token} was never extracted")
                    features, extract_ms = fut.result()
                except Exception as err:  # a bad frame costs one invalid sample
                    extract_errors(err)
                    features = None
                wait_ms = (time.perf_counter() - t0) * 1e3
                if features is None:
                    sample = turn.invalid(msg.t_ns, msg.frame, Reason.BAD_FRAME)
                else:
                    try:
                        sample = turn.update(features, msg.t_ns, msg.frame)
                    except Exception as err:
                        update_errors(err)
                        sample = turn.invalid(msg.t_ns, msg.frame, Reason.INCONSISTENT)
            update_ms = (time.perf_counter() - t0) * 1e3 - wait_ms
            replies.send(_Result(sample, dict(turn.last_quality),
                                 turn.last_debug if debug else None, extract_ms, update_ms,
                                 wait_ms, msg.req))
            try:
                # the next pair's own work, now that this sample is on its way
                turn.prepare_next()
            except Exception as err:  # the next update does it again, and reports
                prepare_errors(err)

    worker = threading.Thread(target=ordered_loop, name="measure-ordered", daemon=True)
    # the imports' and the estimator's objects out of every later collection: a full one
    # walked them for 64-68 ms, holding the GIL, in the middle of an update
    freeze_startup_objects()
    try:
        replies.send(_Ready(os.getpid(), os.getpriority(os.PRIO_PROCESS, 0),
                            tuple(sorted(allowed_cpus()))))
        worker.start()
        while True:
            msg = requests.recv()
            if isinstance(msg, _Stop):
                break
            if isinstance(msg, _Extract):
                fut = pool.submit(extract, msg)
                state.extracting.add(fut)
                fut.add_done_callback(state.extracting.discard)
                state.futures[msg.token] = fut
                state.slots[msg.token] = msg.slot
                if len(state.futures) > _MAX_PENDING:
                    # a frame the daemon never asked the sample of (it gave up on it) would
                    # hold its image for ever: the oldest go (the pipeline keeps a few in
                    # flight; tokens are numbered in the order extract was called)
                    for stale in sorted(state.futures)[:len(state.futures) - _MAX_PENDING]:
                        state.drop(stale)
            elif isinstance(msg, _Update | _Invalid):
                ordered.put(msg)
            elif isinstance(msg, _Discard):
                state.drop(msg.token)
            elif isinstance(msg, _Ring):
                # the frames sent before this message are in the old ring: copied out
                # before it is let go (closed under a copy in flight, the child died of
                # SIGSEGV now and then when the frames grew; a frame still queued was
                # read from the new ring, BAD_FRAME)
                futures_wait(state.extracting.copy())  # (the ordered thread may hold some)
                _attach(state, msg)
    except (EOFError, OSError):
        pass  # the daemon is gone: nothing left to measure for
    except BaseException:
        with contextlib.suppress(OSError):
            replies.send(_Failed(traceback.format_exc(limit=6)))
    finally:
        ordered.put(None)
        worker.join(2.0)
        pool.shutdown(wait=False, cancel_futures=True)
        state.headers = state.data = None
        if state.shm is not None:
            with contextlib.suppress(BufferError):
                state.shm.close()


def _attach(state: _ChildState, msg: _Ring) -> None:
    """Attach a (new) ring, once the frames of the old one are copied out (the caller)."""
    state.headers = state.data = None
    if state.shm is not None:
        with contextlib.suppress(BufferError):
            state.shm.close()
    shm = SharedMemory(name=msg.name)
    state.shm = shm
    assert shm.buf is not None
    state.headers, state.data = _ring_views(shm.buf, msg.slots, msg.slot_bytes)


# -- parent ------------------------------------------------------------------------------
class MeasureProcess:
    """The pipeline's `Estimator` protocol, served by a `SlipEstimator` in a child process.

    `extract` (any thread) copies the frame into the ring and returns at once; `update` and
    `invalid` (the ordered stage, one thread) wait for the child's sample. `last_debug`,
    `last_quality` and `last_times_ms` mirror the child's for the frame just updated.
    """

    def __init__(self, config: Any = None, calibration: Any = None, *, seed: int = 0,
                 workers: int = 2, slots: int = 8, debug: bool = False,
                 cv_threads: int | None = None, start_timeout_s: float = _START_TIMEOUT_S,
                 hang_s: float = 5.0, nice: int = 0, cpus: frozenset[int] | None = None,
                 overlap: bool = True, bootstrap_aside: bool = False,
                 start_notice_s: float = _START_NOTICE_S) -> None:
        if slots < 2:
            raise MeasureProcessError(f"measurement process: slots must be >= 2, got {slots}")
        self.config = config
        self.calibration = calibration
        self.seed = seed
        self.workers = max(1, int(workers))
        self.slots = int(slots)
        self.debug = debug
        #: OpenCV's own threads in the child (None: OpenCV's default)
        self.cv_threads = cv_threads
        #: the child's niceness relative to the thread that starts it (negative: more
        #: priority, where permitted; drivers/priority.py), and what it got (`child_nice`)
        self.nice = int(nice)
        self.child_nice: int | None = None
        #: the CPUs the child runs on (None: those of the thread that starts it;
        #: drivers/cpu_affinity.py), and those it got (`child_cpus`)
        self.cpus = frozenset(cpus) if cpus else None
        self.child_cpus: tuple[int, ...] | None = None
        #: the child's estimator overlaps its OpenCV steps on two threads (estimator.py
        #: set_step_overlap); off: the same results, less CPU on busy cores
        self.overlap = bool(overlap)
        #: bootstrapping pairs run beside the stream, the frames meanwhile answered
        #: unmeasured (rigd/measure/bootstrap_aside.py): live only, replay measures all
        self.bootstrap_aside = bool(bootstrap_aside)
        self.start_timeout_s = start_timeout_s
        self.start_notice_s = start_notice_s  # a start longer than this is explained
        self.hang_s = hang_s
        self.last_debug: Any = None
        self.last_quality: dict[str, float] = {}
        #: the child's figures for the last frame: extract, update, wait (ms)
        self.last_times_ms: dict[str, float] = {}
        self.restarts = 0
        # requests pipe, ring, token counter; reentrant: a failure found while holding it
        # tears the child down under it
        self._lock = threading.RLock()
        self._proc: BaseProcess | None = None
        self._requests: Connection | None = None
        self._replies: Connection | None = None
        self._generation = 0
        self._shm: SharedMemory | None = None
        self._unlink_pending = False
        self._ring_from_req = 0
        self._headers: npt.NDArray[np.int64] | None = None
        self._data: npt.NDArray[np.uint8] | None = None
        self._slot_bytes = 0
        self._next_token = 0
        self._next_req = 0
        #: requests sent to the current child and not collected yet, and the results that
        #: arrived before their ticket was collected (by request number)
        self._outstanding: set[int] = set()
        self._stash: dict[int, _Result] = {}
        #: requests whose collector stopped waiting (`collect` with a timeout): their
        #: answers are dropped when they come
        self._abandoned: set[int] = set()
        #: when the child last answered, or was last asked with nothing outstanding: a
        #: child silent for `hang_s` while asked is hung
        self._answered_at = time.monotonic()
        self._closed = False

    # -- lifetime ---------------------------------------------------------------------
    def start(self) -> MeasureProcess:
        """Spawn the child and wait until its estimator is built (compiled kernels
        loaded), so that the first frame does not pay for it."""
        with self._lock:
            self._start_locked()
        return self

    def close(self) -> None:
        """Stop the child and free the ring. Idempotent; never raises."""
        with self._lock:
            self._closed = True
            self._stop_child_locked()

    def __enter__(self) -> MeasureProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def ring_name(self) -> str | None:
        """The shared memory's name (unlinked once the child has attached)."""
        return None if self._shm is None else self._shm.name

    def _start_locked(self) -> None:
        if self._closed:
            raise MeasureProcessError("measurement process: closed")
        if self._proc is not None:
            return
        # spawn, not fork: the daemon has threads (and locks held by them) by now
        ctx = get_context("spawn")
        req_r, req_w = ctx.Pipe(duplex=False)
        rep_r, rep_w = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_child_main, name="rigd-measure", daemon=True,
                           args=(self.config, self.calibration, self.seed, self.workers,
                                 self.debug, self.cv_threads, self.nice, self.cpus,
                                 self.overlap,
                                 self.bootstrap_aside, req_r, rep_w))
        proc.start()
        req_r.close()  # the child's ends: ours would hide the child's exit (no EOF)
        rep_w.close()
        self._proc, self._requests, self._replies = proc, req_w, rep_r
        self._generation += 1
        notice_s = min(self.start_notice_s, self.start_timeout_s)
        started = time.monotonic()
        with contextlib.suppress(OSError, ValueError):
            if not wait([rep_r, proc.sentinel], notice_s):
                log.warning("the measurement process is still starting after %.0f s: its "
                            "first start on this machine compiles its kernels (once, 30-70 s "
                            "on two cores; cached in numba's cache directory)", notice_s)
        msg, ended = self._wait_reply(
            max(0.0, self.start_timeout_s - (time.monotonic() - started)))
        if msg is _NO_REPLY:  # no sample was lost: the caller's start failed
            raise self._lost("exited while starting" if ended else
                             f"did not start within {self.start_timeout_s:g} s",
                             restarting=False)
        if not isinstance(msg, _Ready):
            self._stop_child_locked()
            raise MeasureProcessError(f"measurement process: unexpected {msg!r} at start")
        self.child_nice = msg.nice
        wanted = max(-20, min(19, os.getpriority(os.PRIO_PROCESS, 0) + self.nice))
        if msg.nice != wanted and self.restarts == 0:
            log.warning("measurement process runs at nice %d, not %d as configured "
                        "([pipeline] measure_nice %+d): raising a priority needs root, "
                        "CAP_SYS_NICE or LimitNICE= in the service", msg.nice, wanted,
                        self.nice)
        self.child_cpus = msg.cpus
        if self.cpus and set(msg.cpus) != self.cpus and self.restarts == 0:
            log.warning("measurement process runs on CPUs %s, not %s as asked ([pipeline] "
                        "measure_cpu): outside this process's cpuset?", cpu_list(msg.cpus),
                        cpu_list(self.cpus))
        self._release_ring_locked()  # a new child attaches a new ring

    def _stop_child_locked(self) -> None:
        # its requests and answers: their tickets fail (generation) when collected
        self._outstanding.clear()
        self._stash.clear()
        self._abandoned.clear()
        proc, self._proc = self._proc, None
        requests, self._requests = self._requests, None
        replies, self._replies = self._replies, None
        if requests is not None:
            with contextlib.suppress(OSError, ValueError):
                requests.send(_Stop())
            requests.close()
        if proc is not None:
            proc.join(3.0)
            if proc.is_alive():
                proc.kill()
                proc.join(2.0)
            with contextlib.suppress(ValueError):
                proc.close()
        if replies is not None:
            replies.close()
        self._release_ring_locked()

    def _release_ring_locked(self) -> None:
        self._headers = self._data = None
        shm, self._shm = self._shm, None
        if shm is not None:
            with contextlib.suppress(BufferError):
                shm.close()
            if self._unlink_pending:
                with contextlib.suppress(FileNotFoundError):
                    shm.unlink()
        self._unlink_pending = False
        self._slot_bytes = 0

    def _lost(self, why: str, restarting: bool = True) -> MeasureProcessLost:
        """Tear the child down (the next call starts a new one) and say why."""
        code = None if self._proc is None else self._proc.exitcode
        self._stop_child_locked()
        self.restarts += 1
        detail = f" (exit code {code})" if code is not None else ""
        return MeasureProcessLost(f"measurement process {why}{detail}"
                                  + ("; restarting it" if restarting else ""))

    # -- the Estimator protocol -----------------------------------------------------------
    def extract(self, image: npt.NDArray[np.uint8]) -> Token:
        with self._lock:
            self._ensure_started_locked()
            if self._data is None or image.nbytes > self._slot_bytes:
                self._new_ring_locked(image.nbytes)
            headers, data = self._headers, self._data
            assert headers is not None and data is not None and self._requests is not None
            token = self._next_token
            self._next_token += 1
            slot = token % self.slots
            deadline = time.monotonic() + self.hang_s
            # The pipeline keeps only a few frames in flight, far fewer than the slots, so
            # this waits only if the child has stopped reading: then it is lost.
            while int(headers[slot, 0]) != _FREE:
                if time.monotonic() > deadline:
                    raise self._lost(f"has not read frame slot {slot} for {self.hang_s} s")
                time.sleep(0.0005)
            if image.ndim > 3:
                raise MeasureProcessError(f"image of {image.ndim} dimensions")
            img = np.ascontiguousarray(image, dtype=np.uint8)
            data[slot, :img.nbytes] = img.reshape(-1)
            headers[slot, 1] = img.ndim
            headers[slot, 2:2 + img.ndim] = img.shape
            headers[slot, 0] = token
            self._send_locked(_Extract(token, slot))
            return Token(token, self._generation)

    def update(self, features: Token, t_ns: int, frame: int) -> SlipSample:
        return self.collect(self.submit_update(features, t_ns, frame))

    def invalid(self, t_ns: int, frame: int, reason: Reason) -> SlipSample:
        return self.collect(self.submit_invalid(t_ns, frame, reason))

    # -- pipelined updates (the pipeline's ordered stage) ---------------------------------
    def submit_update(self, features: Token, t_ns: int, frame: int) -> Ticket:
        """Send frame `frame`'s update (requests are served in the order sent)."""
        with self._lock:
            if features.generation != self._generation or self._proc is None:
                # extracted by a child that is gone: measured afresh from the next frame
                self._ensure_started_locked()
                return self._submit_locked(
                    frame, lambda req: _Invalid(t_ns, frame, int(Reason.BAD_FRAME), req))
            return self._submit_locked(
                frame, lambda req: _Update(features.value, t_ns, frame, req))

    def discard(self, features: Token) -> None:
        """A frame `extract`ed that will not be measured: the child lets its copy go."""
        with self._lock:
            if features.generation == self._generation and self._proc is not None:
                self._send_locked(_Discard(features.value))

    def submit_invalid(self, t_ns: int, frame: int, reason: Reason) -> Ticket:
        with self._lock:
            self._ensure_started_locked()
            return self._submit_locked(
                frame, lambda req: _Invalid(t_ns, frame, int(reason), req))

    def _submit_locked(self, frame: int, message: Callable[[int], object]) -> Ticket:
        """Number the request, send it, and hand out the ticket to collect it by."""
        req = self._next_req
        self._next_req += 1
        self._send_locked(message(req))
        if not self._outstanding:
            self._answered_at = time.monotonic()
        self._outstanding.add(req)
        return Ticket(req, self._generation, frame)

    @overload
    def collect(self, ticket: Ticket) -> SlipSample: ...

    @overload
    def collect(self, ticket: Ticket, timeout_s: float | None) -> SlipSample | None: ...

    def collect(self, ticket: Ticket, timeout_s: float | None = None) -> SlipSample | None:
        """The sample of a submitted request (only the ordered stage collects, in order).
        With `timeout_s`: None if it has not come by then, and the request is given up
        (its sample dropped when it comes). `MeasureProcessLost` if the child it went to
        has been lost meanwhile, or has answered nothing for `hang_s` while asked."""
        deadline = None if timeout_s is None else time.monotonic() + max(0.0, timeout_s)
        while True:
            if ticket.generation != self._generation or self._proc is None:
                raise MeasureProcessLost(f"measurement process lost before it answered "
                                         f"for frame {ticket.frame}")
            msg = self._stash.pop(ticket.req, None)
            if msg is None:
                if deadline is not None and not self._answer_ready(deadline):
                    self._give_up(ticket)
                    return None
                msg = self._result()
                self._answered_at = time.monotonic()
            if msg.req in self._abandoned:  # its collector has stopped waiting
                self._abandoned.discard(msg.req)
                self._outstanding.discard(msg.req)
                continue
            if msg.req == ticket.req:
                self._outstanding.discard(ticket.req)
                break
            if msg.req not in self._outstanding or len(self._stash) >= _MAX_PENDING:
                with self._lock:  # answered twice, or for nothing we asked: out of step
                    raise self._lost(f"answered request {msg.req} while {ticket.req} "
                                     "was awaited (protocol broken)")
            self._stash[msg.req] = msg  # another outstanding request's: collected later
        self.last_quality = msg.quality
        self.last_debug = msg.debug
        self.last_times_ms = {"extract": msg.extract_ms, "update": msg.update_ms,
                              "wait": msg.wait_ms}
        return msg.sample

    # -- internals --------------------------------------------------------------------
    def _answer_ready(self, deadline: float) -> bool:
        """Whether an answer (or the child's end, which `_result` reports) is there by the
        monotonic `deadline`."""
        replies, proc = self._replies, self._proc
        if replies is None or proc is None:
            return True  # `_result` says why
        try:
            return bool(wait([replies, proc.sentinel], max(0.0, deadline - time.monotonic())))
        except (OSError, ValueError):
            return True

    def _give_up(self, ticket: Ticket) -> None:
        """Stop waiting for `ticket`'s answer; a child silent for `hang_s` is lost."""
        self._abandoned.add(ticket.req)
        if time.monotonic() - self._answered_at > self.hang_s:
            with self._lock:
                raise self._lost(f"gave no answer within {self.hang_s:.0f} s (update)")

    def _ensure_started_locked(self) -> None:
        if self._proc is None:
            self._start_locked()

    def _new_ring_locked(self, image_bytes: int) -> None:
        """A ring sized for this frame (the first, or one larger than the ring's slots)."""
        self._release_ring_locked()
        slot_bytes = max(int(image_bytes), 1)
        shm = SharedMemory(create=True, size=self.slots * (_HEADER_INTS * 8 + slot_bytes))
        assert shm.buf is not None
        self._shm, self._unlink_pending = shm, True
        # requests numbered from here on are sent after the ring: an answer to one of them
        # shows the child has read the ring message, and attached (answers to earlier ones
        # can come from its ordered thread while its reader has yet to attach)
        self._ring_from_req = self._next_req
        self._headers, self._data = _ring_views(shm.buf, self.slots, slot_bytes)
        self._headers[:] = 0
        self._headers[:, 0] = _FREE
        self._slot_bytes = slot_bytes
        self._send_locked(_Ring(shm.name, self.slots, slot_bytes))

    def _send_locked(self, msg: object) -> None:
        if self._requests is None:
            raise self._lost("is not running")
        try:
            self._requests.send(msg)
        except (OSError, ValueError) as err:
            raise self._lost(f"pipe broke ({err})") from err

    def _result(self) -> _Result:
        """The child's next answer to an update/invalid (only the ordered stage asks)."""
        msg = self._recv(self.hang_s, "update")
        if isinstance(msg, _Failed):
            with self._lock:
                raise self._lost(f"failed: {msg.text.strip()}")
        if not isinstance(msg, _Result):
            with self._lock:
                raise self._lost(f"answered {msg!r}")
        if self._unlink_pending and msg.req >= self._ring_from_req:
            # the child has answered a request sent after the ring message, so it is
            # attached: the name can go (nothing is left in /dev/shm however the daemon
            # ends). Unlinked on an earlier answer, the child's attach failed now and then
            # when the frame size grew mid-stream (the child lost, 2 s of BAD_FRAME).
            with self._lock:
                if self._shm is not None and self._unlink_pending:
                    with contextlib.suppress(FileNotFoundError):
                        self._shm.unlink()
                    self._unlink_pending = False
        return msg

    def _wait_reply(self, timeout_s: float) -> tuple[object, bool]:
        """The child's next message, or `_NO_REPLY` and whether the child has ended (its
        sentinel, or a broken pipe) rather than taken longer than `timeout_s`."""
        replies, proc = self._replies, self._proc
        if replies is None or proc is None:
            raise MeasureProcessLost("measurement process is not running")
        try:
            ready = wait([replies, proc.sentinel], timeout_s)
            if replies in ready:
                return replies.recv(), False
            return _NO_REPLY, bool(ready)
        except (EOFError, OSError, ValueError):
            return _NO_REPLY, True

    def _recv(self, timeout_s: float, what: str) -> object:
        msg, ended = self._wait_reply(timeout_s)
        if msg is not _NO_REPLY:
            return msg
        with self._lock:
            if not ended:
                raise self._lost(f"gave no answer within {timeout_s:.0f} s ({what})")
            raise self._lost(f"exited ({what})")


__all__ = ["MeasureProcess", "MeasureProcessError", "MeasureProcessLost", "Ticket", "Token"]

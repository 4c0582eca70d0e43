"""Health figures and the sd_notify client, against a real unix datagram socket."""

from __future__ import annotations

import math
import os
import socket
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import numpy.typing as npt
import pytest

from drivers.camera.base import Camera, CameraState, Frame
from drivers.camera.errors import CameraTimeout
from rigd.config import parse_config
from rigd.measure.types import Reason, SlipSample
from rigd.runtime.daemon import Daemon
from rigd.runtime.health import (
    HealthMonitor,
    LatencyHistogram,
    Percentiles,
    SdNotifier,
    StageTimes,
)


def _recv_all(sock: socket.socket, timeout_s: float = 0.5) -> list[bytes]:
    sock.settimeout(timeout_s)
    out = []
    while True:
        try:
            out.append(sock.recv(4096))
        except TimeoutError:
            return out


def test_notify_over_a_path_socket(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(str(path))
        n = SdNotifier(str(path))
        assert n.enabled
        assert n.ready(status="camera streaming")
        assert n.watchdog()
        assert n.status("fps 100.0 drops 0")
        n.close()
        got = _recv_all(server, 0.2)
    assert got == [b"READY=1\nSTATUS=camera streaming", b"WATCHDOG=1",
                   b"STATUS=fps 100.0 drops 0"]


def test_notify_over_an_abstract_socket() -> None:
    name = f"rigd-test-{uuid.uuid4().hex}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind("\0" + name)
        n = SdNotifier("@" + name)
        assert n.ready()
        n.close()
        assert _recv_all(server, 0.2) == [b"READY=1"]


def test_notify_is_a_no_op_without_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = SdNotifier()
    assert not n.enabled
    assert not n.ready()
    assert not n.watchdog()


def test_notify_to_a_vanished_socket_is_counted_not_raised(tmp_path: Path) -> None:
    n = SdNotifier(str(tmp_path / "gone.sock"))
    assert not n.watchdog()
    assert n.errors == 1
    n.close()


def test_watchdog_interval_follows_systemd(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "5000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert SdNotifier.watchdog_interval_s() == 2.5
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))  # meant for another process
    assert SdNotifier.watchdog_interval_s() is None
    monkeypatch.delenv("WATCHDOG_USEC")
    assert SdNotifier.watchdog_interval_s() is None


def test_percentiles_and_counters() -> None:
    assert Percentiles.of([]).n == 0
    p = Percentiles.of([float(i) for i in range(1, 101)])
    assert (p.p50, p.max, p.n) == (50.5, 100.0, 100)
    assert 99.0 <= p.p99 <= 100.0
    h = HealthMonitor(window=10)
    now = time.monotonic_ns()
    for i in range(30):
        h.frame_arrived(now, seq_gap=1 if i == 5 else 0)
        h.sample(0.1, True, 0, StageTimes(1, 2, 3, 4, 5, float(i)))
    h.queue(depth=2, high_water=7, dropped=4)
    s = h.snapshot()
    assert (s.frames, s.samples, s.valid, s.seq_gaps, s.queue_drops, s.drops) == (
        30, 30, 30, 1, 4, 5)
    # the window keeps the last 10 latencies only; the run's histogram all of them
    assert s.latency_ms.n == 10 and s.latency_ms.max == 29.0
    assert s.latency_run_ms.n == 30 and s.latency_run_ms.max == 29.0
    assert s.latency_run_ms.p50 == pytest.approx(14.0, abs=0.06)
    assert s.fps == 30.0
    assert s.camera_state is CameraState.STREAMING
    # frames arrive but no CAN send succeeded yet: the watchdog must not be fed
    assert not h.healthy(1.0)
    h.can_sent(True)
    assert h.healthy(1.0)


def test_window_percentiles_are_numpys_linear_ones() -> None:
    rng = np.random.default_rng(11)
    for n in (1, 2, 3, 10, 999, 1000):
        values = [float(v) for v in rng.gamma(2.0, 3.0, n)]
        p = Percentiles.of(values)
        p50, p99 = np.percentile(values, [50.0, 99.0])
        assert p.p50 == pytest.approx(p50, rel=1e-12) and p.p99 == pytest.approx(p99, rel=1e-12)
        assert (p.max, p.n) == (max(values), n)
    with_nan = Percentiles.of([1.0, float("nan"), 3.0])  # as numpy: nothing to rank
    assert math.isnan(with_nan.p50) and math.isnan(with_nan.p99) and math.isnan(with_nan.max)


def test_latency_histogram_percentiles_match_the_exact_ones_within_a_bin() -> None:
    rng = np.random.default_rng(5)
    values = np.concatenate([rng.gamma(4.0, 2.0, 20_000), [250.0, 5000.0]])  # a tail
    hist = LatencyHistogram(bin_ms=0.05, top_ms=2000.0)
    for v in values:
        hist.add(float(v))
    hist.add(float("nan"))  # not a latency: not counted
    p = hist.percentiles()
    ordered = np.sort(values)
    assert p.n == len(values) and p.max == 5000.0  # beyond the top bin: the max is exact
    for q, got in ((0.50, p.p50), (0.99, p.p99)):
        exact = ordered[int(np.ceil(q * len(values))) - 1]  # the order statistic
        # the upper edge of its bin: never below it, at most a bin above it
        assert exact <= got <= exact + 0.05 + 1e-9
    assert LatencyHistogram().percentiles().n == 0


# -- the daemon's notifications -------------------------------------------------------


class _Estimator:
    def extract(self, image: npt.NDArray[np.uint8]) -> int:
        return 0

    def update(self, features: int, t_ns: int, frame: int) -> SlipSample:
        return self.invalid(t_ns, frame, Reason.OK)

    def invalid(self, t_ns: int, frame: int, reason: Reason) -> SlipSample:
        ok = reason is Reason.OK
        return SlipSample(frame, t_ns, 0.01, -0.1 if ok else float("nan"), 0, 0, 0, 0, 0, 0,
                          0, 0, 0, ok, reason)


class _StreamThenStall(Camera):
    """100 Hz frames until `stall` is set, then timeouts."""

    backend = "test"

    def __init__(self) -> None:
        super().__init__()
        self.stall = threading.Event()
        self.seq = 0

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _read_internal(self, timeout_s: float) -> Frame:
        if self.stall.is_set():
            time.sleep(timeout_s)
            raise CameraTimeout("trigger stopped")
        time.sleep(0.01)
        self.seq += 1
        return Frame(self.seq, None, time.monotonic_ns(), np.zeros((8, 8), np.uint8))


def test_daemon_ready_watchdog_only_while_frames_arrive(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # ping every 50 ms
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    received: list[tuple[float, bytes]] = []
    done = threading.Event()

    def listen() -> None:
        server.settimeout(0.1)
        while not done.is_set():
            try:
                msg = server.recv(4096)
            except TimeoutError:
                continue
            received.append((time.monotonic(), msg))  # stamped on arrival

    listener = threading.Thread(target=listen)
    listener.start()
    cfg = parse_config(
        f"[can]\nchannel = 'health-{uuid.uuid4().hex}'\n[recording]\nenabled = false\n"
        "[health]\nmax_silence_s = 0.3\n[camera]\nstall_timeout_s = 0.05\n",
        "test.toml",
    )
    cam = _StreamThenStall()
    daemon = Daemon(cfg, camera=cam, estimator=_Estimator())
    marks: dict[str, float] = {}

    def script() -> None:
        time.sleep(1.5)
        marks["stall"] = time.monotonic()
        cam.stall.set()
        time.sleep(1.5)
        daemon.request_stop()

    t = threading.Thread(target=script)
    t.start()
    summary = daemon.run(duration_s=20)
    t.join()
    done.set()
    listener.join()
    server.close()

    msgs = [m for _, m in received]
    assert msgs[0] == b"READY=1\nSTATUS=camera streaming"
    assert msgs[-1] == b"STOPPING=1"
    assert any(m.startswith(b"STATUS=fps ") for m in msgs)
    pings = [ts for ts, m in received if m == b"WATCHDOG=1"]
    assert any(ts < marks["stall"] for ts in pings), "no watchdog while streaming"
    # after the stall is older than max_silence_s (plus a tick), the watchdog starves
    late = [ts for ts in pings if ts > marks["stall"] + 0.3 + 0.3]
    assert late == []
    assert summary.stalls > 0


def test_watchdog_starves_while_can_sends_fail_and_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from can.interfaces.virtual import VirtualBus

    failing = threading.Event()
    channel = f"health-{uuid.uuid4().hex}"

    class FlakyBus(VirtualBus):
        """A virtual bus that refuses to send while `failing` is set (bus-off)."""

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            if failing.is_set():
                raise can.CanOperationError("bus-off (injected)")
            super().send(msg, timeout)

    path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "100000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    received: list[tuple[float, bytes]] = []
    done = threading.Event()

    def listen() -> None:
        server.settimeout(0.1)
        while not done.is_set():
            try:
                msg = server.recv(4096)
            except TimeoutError:
                continue
            received.append((time.monotonic(), msg))  # stamped on arrival

    listener = threading.Thread(target=listen)
    listener.start()
    cfg = parse_config(
        f"[can]\nchannel = '{channel}'\n[recording]\nenabled = false\n"
        "[health]\nmax_silence_s = 0.3\n",
        "test.toml",
    )
    daemon = Daemon(cfg, camera=_StreamThenStall(), estimator=_Estimator(),
                    bus_opener=lambda: FlakyBus(channel=channel))

    marks: dict[str, float] = {}

    def script() -> None:
        time.sleep(1.2)
        marks["fail"] = time.monotonic()
        failing.set()
        time.sleep(1.2)
        failing.clear()
        marks["ok"] = time.monotonic()
        time.sleep(1.2)
        daemon.request_stop()

    t = threading.Thread(target=script)
    t.start()
    summary = daemon.run(duration_s=20)
    t.join()
    done.set()
    listener.join()
    server.close()

    pings = [ts for ts, m in received if m == b"WATCHDOG=1"]
    assert any(ts < marks["fail"] for ts in pings)
    assert [ts for ts in pings if marks["fail"] + 0.6 < ts < marks["ok"]] == []
    assert any(ts > marks["ok"] + 0.2 for ts in pings), "watchdog did not resume"
    # the measurement went on throughout: every frame became a sample
    assert summary.can_failed > 0
    assert summary.samples == summary.frames
    assert summary.error is None

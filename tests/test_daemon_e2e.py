"""End to end on the simulated rig: `rigd run`, the brake controller on the same virtual CAN
channel, the recording, SIGTERM, camera faults, queue overflow, and replay.

The brake controller here is the receiver the DBC describes: it decodes RigdSlip and
RigdStatus with configs/rigd.dbc and checks CRC and alive counter with the E2E receiver.
"""

from __future__ import annotations

import errno
import itertools
import math
import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, cast

import can
import numpy as np
import pytest
from test_record_writer import doctor  # sibling module (rootdir-less import)

from drivers.camera.base import Frame
from drivers.camera.sim import SimCamera
from rigd import cli
from rigd.canbus.dbc import load_dbc
from rigd.canbus.e2e import SLIP_DATA_ID, STATUS_DATA_ID, E2eReceiver, E2eStatus
from rigd.config import Config, parse_config
from rigd.measure.types import Reason
from rigd.record.reader import open_recording
from rigd.runtime.daemon import Daemon, RunSummary, format_summary
from rigd.runtime.pipeline import EventKind, Output

DB = load_dbc()
SLIP_ID = DB.get_message_by_name("RigdSlip").frame_id
STATUS_ID = DB.get_message_by_name("RigdStatus").frame_id


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def _config_text(channel: str, record_dir: Path, camera: dict[str, Any], *,
                 sensors: str = "sim", record: bool = True, extra: str = "") -> str:
    options = "\n".join(f"{k} = {_toml(v)}" for k, v in camera.items())
    sensor_tables = "".join(f"[sensors.{n}]\nsource = \"{sensors}\"\n"
                            for n in ("gps", "laser", "wft"))
    return (
        "[camera]\nbackend = \"sim\"\nstall_timeout_s = 0.1\nreconnect_interval_s = 0.02\n"
        f"[camera.options]\n{options}\n"
        f"[can]\ninterface = \"virtual\"\nchannel = \"{channel}\"\n"
        f"[recording]\nenabled = {_toml(record)}\ndirectory = \"{record_dir}\"\n"
        f"{sensor_tables}{extra}"
    )


def _write_config(tmp_path: Path, camera: dict[str, Any], **kw: Any) -> tuple[Path, str]:
    channel = f"e2e-{uuid.uuid4().hex}"
    path = tmp_path / "rig.toml"
    path.write_text(_config_text(channel, tmp_path / "rec", camera, **kw))
    return path, channel


@dataclass(frozen=True)
class Heard:
    t_ns: int
    msg: can.Message


class BrakeController:
    """Listens on the virtual channel like the brake controller would."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.heard: list[Heard] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.heard.append(Heard(time.monotonic_ns(), msg))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()

    def decoded(self, frame_id: int) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        for h in self.heard:
            if h.msg.arbitration_id == frame_id:
                values = DB.decode_message(frame_id, bytes(h.msg.data), decode_choices=False)
                assert isinstance(values, dict)
                out.append(dict(values))
        return out

    def e2e(self, frame_id: int, data_id: int, timeout_s: float = 10.0) -> list[E2eStatus]:
        rx = E2eReceiver(data_id, timeout_ns=round(timeout_s * 1e9))
        return [rx.check(h.msg.data, h.t_ns).status
                for h in self.heard if h.msg.arbitration_id == frame_id]

    def median_interval_s(self, frame_id: int) -> float:
        t = [h.t_ns for h in self.heard if h.msg.arbitration_id == frame_id]
        assert len(t) > 10, f"too few frames 0x{frame_id:X} to time"
        return float(statistics.median(b - a for a, b in itertools.pairwise(t))) * 1e-9


def _slips(path: Path) -> list[dict[str, Any]]:
    return [dict(obj) for _, _, _, obj in open_recording(path).iter(["/slip"])]


def _only_recording(directory: Path) -> Path:
    files = sorted(directory.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def _check_never_wrongly_valid(slip_frames: list[dict[str, Any]]) -> None:
    for f in slip_frames:
        if f["SlipValid"] == 1:
            assert int(f["SlipReason"]) == 0 and math.isfinite(float(f["SlipRatio"]))
        else:
            assert int(f["SlipReason"]) != 0
            assert float(f["SlipRatio"]) == 0.0


# -- rigd run on the simulated rig ----------------------------------------------------


def test_rigd_run_brake_controller_sees_every_sample_and_the_recording_has_them(
    tmp_path: Path,
) -> None:
    cfg, channel = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0})
    brake = BrakeController(channel)
    can_log = tmp_path / "can.asc"
    try:
        status = cli.main(["run", "--config", str(cfg), "--duration", "3",
                           "--can-log", str(can_log)])
    finally:
        brake.stop()
    assert status == 0
    rec = _only_recording(tmp_path / "rec")
    recording = open_recording(rec)
    assert recording.finished
    counts = recording.message_counts()
    assert counts.get("/camera/image", 0) > 0
    samples = _slips(rec)
    assert samples, "no /slip in the recording"

    slip_frames = brake.decoded(SLIP_ID)
    # one RigdSlip per published sample, in the same order, nothing lost on the way
    assert len(slip_frames) == len(samples)
    statuses = brake.e2e(SLIP_ID, SLIP_DATA_ID)
    assert statuses[0] is E2eStatus.INITIAL
    assert set(statuses[1:]) == {E2eStatus.OK}
    # the rates the brake controller relies on: one RigdSlip per frame (25 Hz here), the
    # status at 10 Hz; and no silence longer than a receiver's freshness limit of 0.5 s
    assert 0.032 < brake.median_interval_s(SLIP_ID) < 0.048
    assert 0.085 < brake.median_interval_s(STATUS_ID) < 0.115
    strict = brake.e2e(SLIP_ID, SLIP_DATA_ID, timeout_s=0.5)
    assert strict[0] is E2eStatus.INITIAL and set(strict[1:]) == {E2eStatus.OK}
    for f, s in zip(slip_frames, samples, strict=True):
        assert f["SlipFrameSeq"] == s["frame"] % 256
        # a sample is sent as valid exactly when it is valid, and with its reason
        assert f["SlipValid"] == int(bool(s["valid"]))
        if not s["valid"]:
            assert int(f["SlipReason"]) == s["reason"] != 0
        else:
            assert abs(float(f["SlipRatio"]) - s["slip"]) < 1e-3
    _check_never_wrongly_valid(slip_frames)
    # the first pair bootstraps beside the stream: its frame goes out at once, unmeasured
    # (on a loaded machine, frames that waited too long for the start-up before it are
    # shed, OVERLOAD)
    reasons = [s["reason"] for s in samples if s["reason"] != Reason.OVERLOAD]
    assert reasons[:2] == [Reason.STARTING, Reason.BOOTSTRAPPING]
    assert any(s["valid"] for s in samples[2:])
    # every frame received is in the recording; each has a sample unless the queue dropped it
    assert counts["/camera/image"] >= len(samples)
    # the status message, with its own counter
    st = brake.e2e(STATUS_ID, STATUS_DATA_ID)
    assert len(st) >= 5 and set(st[1:]) == {E2eStatus.OK}
    # the simulated sensors went through their real parsers into the recording
    assert counts.get("/gps", 0) > 0 and counts.get("/laser", 0) > 0
    assert counts.get("/wft", 0) > 0 and counts.get("/slip/reference", 0) > 0
    # --can-log: every frame sent (slip, status) and received (the WFT twin's frames)
    logged = list(can.LogReader(str(can_log)))
    sent = [m for m in logged if not m.is_rx]
    assert len([m for m in sent if m.arbitration_id == SLIP_ID]) == len(slip_frames)
    assert len([m for m in sent if m.arbitration_id == STATUS_ID]) == len(st)
    assert any(m.is_rx for m in logged)
    # and the recording keeps them on /can too
    assert counts.get("/can", 0) >= len(slip_frames) + len(st)
    # /diagnostics: every frame's stage times, and once a second the health summary (the
    # camera's rate, the counters, the window's p99 latency)
    diags = [dict(o) for _, _, _, o in recording.iter(["/diagnostics"])]
    per_frame = [d for d in diags if "fps" not in d]
    assert len(per_frame) == counts["/slip"] and all(
        d["frame_to_can_latency_ms"] > 0 and set(d["stage_ms"]) == {
            "queue", "extract", "reorder", "update", "can"} for d in per_frame)
    health = [d for d in diags if "fps" in d]
    assert len(health) >= 2 and 20.0 < health[-1]["fps"] <= 30.0
    assert {"queue", "seq_gaps", "stale", "overload", "can_errors"} <= set(health[-1]["drops"])
    assert health[-1]["camera_state_name"] == "STREAMING"
    # the daemon's own file (every topic: images, sensors, /can, /diagnostics) passes the
    # Foxglove-side checks, not only files the recorder wrote alone
    result = doctor(rec)
    assert result.returncode == 0, result.stdout + result.stderr
    # rerun-sdk is a dependency: its command sits beside this interpreter
    rerun = Path(sys.executable).with_name("rerun")
    conv = subprocess.run([str(rerun), "mcap", "convert", str(rec), "-o",
                           str(tmp_path / "run.rrd")], capture_output=True, text=True,
                          timeout=120)
    assert conv.returncode == 0, conv.stderr



def test_rigd_run_with_no_arguments_is_the_simulated_rig_with_a_live_readout(
        tmp_path: Path) -> None:
    """The README's main job, as typed in a terminal: `rigd run` with no configuration
    runs the embedded simulated rig, refreshes one readout line on the terminal (slip,
    validity, fps, drops, latency) and records under ./recordings."""
    import pty

    rigd = Path(sys.executable).with_name("rigd")
    assert rigd.exists(), f"no rigd entry point beside {sys.executable}"
    master, slave = pty.openpty()
    log_path = tmp_path / "stderr.log"
    with log_path.open("wb") as err:
        proc = subprocess.Popen([str(rigd), "run", "--duration", "4"], cwd=tmp_path,
                                stdin=subprocess.DEVNULL, stdout=slave, stderr=err)
    os.close(slave)
    chunks: list[bytes] = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(60) == 0, log_path.read_text(errors="replace")
    out = b"".join(chunks).decode(errors="replace")
    # refreshed in place: carriage return, erase line, the readout
    lines = [seg for seg in out.split("\r\x1b[2K") if seg.startswith("slip ")]
    assert len(lines) >= 2, out
    for key in ("fps", "drops", "latency p99", "camera"):
        assert key in lines[-1], lines[-1]
    assert re.search(r"slip [ +-]\d\.\d{3} valid", out), out  # the sim measures: valid slip
    assert re.search(r"ran \d\.\d s: \d+ frames", out), out  # and the summary at the end
    recordings = list((tmp_path / "recordings").glob("*.mcap"))
    assert len(recordings) == 1 and open_recording(recordings[0]).finished

@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_sigterm_mid_run_leaves_a_clean_finished_file(tmp_path: Path,
                                                      signum: signal.Signals) -> None:
    """systemd's stop (SIGTERM) and Ctrl-C (SIGINT) alike: the run drains and finishes."""
    cfg, channel = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0},
                                 sensors="off")
    rec_dir = tmp_path / "rec"
    brake = BrakeController(channel)

    def terminate() -> None:
        # wait until frames are being processed, then stop the daemon as systemd does
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(
            h.msg.arbitration_id == SLIP_ID for h in brake.heard
        ):
            time.sleep(0.05)
        time.sleep(1.0)
        os.kill(os.getpid(), signum)

    killer = threading.Thread(target=terminate)
    killer.start()
    t0 = time.monotonic()
    try:
        status = cli.main(["run", "--config", str(cfg), "--duration", "120"])
    finally:
        killer.join()
        brake.stop()
    assert status == 0
    assert time.monotonic() - t0 < 120, f"{signum.name} did not stop the run"
    rec = _only_recording(rec_dir)
    recording = open_recording(rec)
    assert recording.finished and recording.indexed
    samples = _slips(rec)
    # the queued frames were processed and recorded before the file was finished
    assert len(samples) == len(brake.decoded(SLIP_ID)) > 0


# -- faults -------------------------------------------------------------------------


def _fault_config(tmp_path: Path, camera: dict[str, Any], extra: str = "") -> tuple[Config, str]:
    channel = f"e2e-{uuid.uuid4().hex}"
    text = _config_text(channel, tmp_path / "rec", camera, sensors="off", record=False,
                        extra=extra)
    return parse_config(text, "fault.toml"), channel


def _run_until(daemon: Daemon, brake: BrakeController, done: Callable[[Frame], bool],
               seen: list[Output] | None = None) -> RunSummary:
    """Run a daemon on a virtual-clock camera until a published frame is `done`, then stop
    it and the brake controller; every output published is appended to `seen`."""

    class Watch:
        def publish(self, out: Output) -> None:
            if seen is not None:
                seen.append(out)
            if out.kind is EventKind.FRAME and out.frame is not None and done(out.frame):
                daemon.request_stop()

    daemon._extra.append(Watch())
    try:
        return daemon.run(duration_s=60)
    finally:
        brake.stop()


def test_configured_can_ids_and_recording_settings_reach_the_bus_and_the_file(
        tmp_path: Path) -> None:
    """`[can] slip_id`/`status_id` are the identifiers the brake controller hears (the E2E
    data IDs stay fixed, as the DBC says), and `[recording] image_every_n` and
    `compression` are what the file holds."""
    from mcap.reader import make_reader

    channel = f"e2e-{uuid.uuid4().hex}"
    cfg = parse_config(
        "[camera]\nbackend = \"sim\"\n"
        f"[can]\ninterface = \"virtual\"\nchannel = \"{channel}\"\n"
        "slip_id = 0x200\nstatus_id = 0x201\n"
        f"[recording]\ndirectory = \"{tmp_path / 'rec'}\"\nimage_every_n = 4\n"
        "compression = \"lz4\"\n"
        + "".join(f"[sensors.{n}]\nsource = \"off\"\n" for n in ("gps", "laser", "wft")),
        "ids.toml")
    cam = SimCamera("constant", fps=25.0, realtime=False, duration_s=2.0)
    brake = BrakeController(channel)
    summary = _run_until(Daemon(cfg, camera=cam, lossless=True), brake,
                         lambda frame: frame.seq >= 40)
    ids = {h.msg.arbitration_id for h in brake.heard}
    assert {0x200, 0x201} <= ids and not {SLIP_ID, STATUS_ID} & ids
    slip = DB.get_message_by_name("RigdSlip")
    frames = [slip.decode(bytes(h.msg.data)) for h in brake.heard
              if h.msg.arbitration_id == 0x200]
    assert len(frames) == summary.samples > 20
    assert set(brake.e2e(0x200, SLIP_DATA_ID)[1:]) == {E2eStatus.OK}
    assert set(brake.e2e(0x201, STATUS_DATA_ID)[1:]) <= {E2eStatus.OK}
    rec = _only_recording(tmp_path / "rec")
    counts = open_recording(rec).message_counts()
    n_frames = counts["/camera/frame_info"]
    assert counts["/camera/image"] == -(-n_frames // 4)  # every 4th image, the first kept
    with rec.open("rb") as fh:
        summary_section = make_reader(fh).get_summary()
    assert summary_section is not None and summary_section.chunk_indexes
    assert {c.compression for c in summary_section.chunk_indexes} == {"lz4"}


def test_camera_stall_and_disconnect_then_valid_again(tmp_path: Path) -> None:
    # a virtual-clock camera and a lossless queue: every frame is measured, so the
    # sequence of reasons on CAN is the camera's story, not the machine's load
    cfg, channel = _fault_config(tmp_path, {})
    cam = SimCamera("slow-drive", fps=25.0, realtime=False,
                    stall_s=(0.5, 0.8), disconnect_s=(1.3, 1.6), duration_s=4.0)
    brake = BrakeController(channel)
    seen: list[Output] = []
    summary = _run_until(Daemon(cfg, camera=cam, lossless=True), brake,
                         lambda frame: cam.trigger_time_s(frame.seq) > 2.1, seen)
    frames = brake.decoded(SLIP_ID)
    assert len(frames) == summary.samples == len(seen)
    assert set(brake.e2e(SLIP_ID, SLIP_DATA_ID)[1:]) == {E2eStatus.OK}
    _check_never_wrongly_valid(frames)
    reasons = [int(f["SlipReason"]) for f in frames]
    valid = [f["SlipValid"] == 1 for f in frames]
    stalled = [i for i, r in enumerate(reasons) if r == Reason.CAMERA_STALLED]
    gone = [i for i, r in enumerate(reasons) if r == Reason.CAMERA_DISCONNECTED]
    assert stalled and gone
    assert summary.stalls == len(stalled) and summary.disconnects == len(gone)
    assert summary.invalid_by_reason["CAMERA_STALLED"] == len(stalled)
    assert summary.invalid_by_reason["CAMERA_DISCONNECTED"] == len(gone)
    assert f"CAMERA_STALLED {len(stalled)}" in format_summary(summary)
    # valid before the stall, again between stall and disconnect, and after it
    assert any(valid[: stalled[0]])
    assert any(valid[stalled[-1] + 1: gone[0]])
    assert any(valid[gone[-1] + 1:])
    # the invalid samples during the faults are contiguous runs of the fault's reason
    assert stalled == list(range(stalled[0], stalled[-1] + 1))
    assert gone == list(range(gone[0], gone[-1] + 1))
    # the first frame after each fault starts a new pair: never valid
    assert not valid[stalled[-1] + 1] and not valid[gone[-1] + 1]


def test_frames_the_measurement_refuses_are_counted_by_reason(tmp_path: Path) -> None:
    """A calibration made for another image size fails every frame's extraction: each is
    sent as BAD_FRAME, never valid, and the summary says so (the camera's own "bad frames"
    count, of frames it delivered broken, stays 0)."""
    from rigd.measure.undistort import Calibration

    k = np.array([[760.0, 0.0, 640.0], [0.0, 760.0, 480.0], [0.0, 0.0, 1.0]])
    cal = tmp_path / "cal.json"
    Calibration(k, np.zeros(5), (1280, 960), 0.1).save(cal)
    cfg, channel = _fault_config(tmp_path, {}, extra=f'[calibration]\nfile = "{cal}"\n')
    cam = SimCamera("slow-drive", fps=25.0, realtime=False)
    brake = BrakeController(channel)
    try:
        summary = Daemon(cfg, camera=cam, lossless=True).run(duration_s=1.0)
    finally:
        brake.stop()
    frames = brake.decoded(SLIP_ID)
    n = summary.samples
    assert len(frames) == n > 10
    assert {int(f["SlipReason"]) for f in frames} == {Reason.BAD_FRAME}
    assert not any(f["SlipValid"] for f in frames)
    assert summary.invalid_by_reason == {"BAD_FRAME": n} and summary.bad_frames == 0
    assert f"invalid samples: BAD_FRAME {n}" in format_summary(summary)


class _OrderedSim(SimCamera):
    """SimCamera noting, per frame, how many outputs had been published when it arrived."""

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.published = 0
        self.at_arrival: dict[int, int] = {}

    def read_frame(self, timeout_s: float = 1.0) -> Frame:
        frame = super().read_frame(timeout_s)
        self.at_arrival[frame.seq] = self.published
        return frame


def test_queue_overflow_is_counted_and_latency_stays_bounded(tmp_path: Path) -> None:
    depth, workers = 2, 1
    cfg, channel = _fault_config(
        tmp_path, {}, extra=f"[pipeline]\nqueue_depth = {depth}\nworkers = {workers}\n")
    # frames three times as fast as the rig's, and a publisher taking 20 ms an output
    # (the ordered stage then passes at most 50 a second): more than the pipeline can take,
    # however fast or slow this machine renders and measures (a loaded VM rendered 88 of
    # the 300 a second, and the measurement's own shedding then kept up without the queue)
    cam = _OrderedSim(scenario="braking-ramp", fps=300.0)
    ahead: list[int] = []

    class Watch:
        def publish(self, out: Output) -> None:
            if out.kind is EventKind.FRAME and out.frame is not None:
                # outputs published between this frame's arrival and its own output: the
                # items that were ahead of it (queued, in flight, being processed)
                ahead.append(cam.published - cam.at_arrival[out.frame.seq])
            cam.published += 1
            time.sleep(0.02)

    brake = BrakeController(channel)
    daemon = Daemon(cfg, camera=cam, extra_publishers=[Watch()])
    try:
        summary = daemon.run(duration_s=2.5)
    finally:
        brake.stop()
    # the pipeline cannot keep up: the queue sheds
    assert summary.queue_drops > 0
    # every queued item is either published or counted as dropped
    assert summary.samples == (summary.frames + summary.stalls + summary.disconnects
                               - summary.queue_drops)
    assert len(brake.decoded(SLIP_ID)) == summary.samples
    # bounded latency: however far behind, a frame never waits for more than the queue,
    # the items in flight (workers + 1), the one the dispatcher holds and the one being
    # measured; so its latency is at most that many measurement times
    assert ahead and max(ahead) <= depth + (workers + 1) + 2


# -- replay -------------------------------------------------------------------------


def test_replay_fast_twice_gives_identical_slip(tmp_path: Path) -> None:
    cfg, _ = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0})
    assert cli.main(["run", "--config", str(cfg), "--duration", "2"]) == 0
    original = _only_recording(tmp_path / "rec")
    n_images = open_recording(original).message_counts()["/camera/image"]
    runs = []
    for i in range(2):
        out = tmp_path / f"replay{i}"
        assert cli.main(["replay", str(original), "--fast", "--config", str(cfg),
                         "-o", str(out)]) == 0
        rec = _only_recording(out)
        assert open_recording(rec).finished
        runs.append(rec)
    a, b = (_slips(r) for r in runs)
    # every recorded frame was measured (fast replay never drops, and bootstraps in turn:
    # the live run sent its bootstrap's frame unmeasured) ...
    assert len(a) == n_images
    assert Reason.BOOTSTRAPPING in {s["reason"] for s in _slips(original)}
    assert Reason.BOOTSTRAPPING not in {s["reason"] for s in a}
    # ... and the same input gave the same output, field for field (NaN == NaN here)
    assert [_nan_safe(s) for s in a] == [_nan_safe(s) for s in b]
    assert any(s["valid"] for s in a)
    # the recorded sensor messages went into the new recording too
    counts = open_recording(runs[0]).message_counts()
    assert counts.get("/gps", 0) > 0 and counts.get("/wft", 0) > 0



def test_replay_recomputes_the_reference_slip_from_the_recorded_readings(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Replay sends the recorded GPS, laser and WFT readings through the SensorHub as live
    ones: they are recorded again unchanged, and eq. 1 runs on them again (not a copy of
    the recorded reference: a different laser mount in the replay's configuration moves
    every R_e by exactly the difference)."""
    cfg, _ = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0})
    assert cli.main(["run", "--config", str(cfg), "--duration", "2"]) == 0
    original = _only_recording(tmp_path / "rec")
    moved = tmp_path / "moved.toml"
    assert "[sensors.laser]\n" in cfg.read_text()
    moved.write_text(cfg.read_text().replace("[sensors.laser]\n",
                                             "[sensors.laser]\nmount_offset_m = 0.05\n"))
    outs = []
    for name, conf in (("same", cfg), ("moved", moved)):
        capsys.readouterr()
        assert cli.main(["replay", str(original), "--fast", "--config", str(conf),
                         "-o", str(tmp_path / name)]) == 0
        assert "0 malformed and 0 undecodable messages skipped" in capsys.readouterr().out
        outs.append(_only_recording(tmp_path / name))
    same, shifted = outs

    def topic(path: Path, name: str) -> list[dict[str, Any]]:
        return [_nan_safe(dict(o)) for _, _, _, o in open_recording(path).iter([name])]

    for name in ("/gps", "/laser", "/wft"):  # the readings, field for field
        recorded = topic(original, name)
        assert recorded and topic(same, name) == recorded, name
    ref0, ref1, ref2 = (topic(p, "/slip/reference") for p in (original, same, shifted))
    # one reference sample per WFT reading, as live
    assert len(ref0) == len(ref1) == len(ref2) == len(topic(original, "/wft"))
    # the same readings in (in recorded order) give eq. 1's live output again (live, a
    # reading stamped just before another can reach the hub just after it: not quite all)
    agree = sum(a == b for a, b in zip(ref0, ref1, strict=True))
    assert agree >= 0.95 * len(ref0), (agree, len(ref0))
    finite = [(a, b) for a, b in zip(ref1, ref2, strict=True) if a["r_e_m"] != "nan"]
    assert len(finite) > 20
    for a, b in finite:
        assert abs(b["r_e_m"] - a["r_e_m"] - 0.05) < 1e-9


def test_paced_replay_takes_the_recorded_time(tmp_path: Path) -> None:
    """Without --fast, replay keeps the recorded pace (frames at their recorded host
    times, as the live camera delivered them): it lasts as long as the recording's
    frames span, and measures them as live (at 25 Hz nothing is dropped)."""
    cfg, _ = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0}, sensors="off")
    assert cli.main(["run", "--config", str(cfg), "--duration", "2"]) == 0
    original = _only_recording(tmp_path / "rec")
    times = [log_ns for _, log_ns, _, _ in open_recording(original).iter(["/camera/image"])]
    span_s = (times[-1] - times[0]) * 1e-9
    assert span_s > 1.5
    assert cli.main(["replay", str(original), "--config", str(cfg),
                     "-o", str(tmp_path / "paced")]) == 0
    paced = _only_recording(tmp_path / "paced")
    # the new recording's frames span the same time (a --fast replay takes a fraction)
    new = [log_ns for _, log_ns, _, _ in open_recording(paced).iter(["/camera/image"])]
    new_span_s = (new[-1] - new[0]) * 1e-9
    assert len(new) == len(times) and 0.95 * span_s < new_span_s < span_s + 1.0
    assert len(_slips(paced)) == len(times)

def _copy_recording(src: Path, dst: Path,
                    mutate: Callable[[str, int, bytes], bytes]) -> None:
    """`src` written again to `dst` by the mcap library, each payload through
    `mutate(topic, index on its topic, data)`."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with src.open("rb") as fin, dst.open("wb") as fout:
        w = Writer(fout)
        w.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        counts: dict[str, int] = {}
        for schema, ch, m in make_reader(fin).iter_messages(log_time_order=True):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                       schema.data)
            if ch.id not in channels:
                channels[ch.id] = w.register_channel(
                    ch.topic, ch.message_encoding,
                    schemas[schema.id] if schema is not None else 0, ch.metadata)
            i = counts[ch.topic] = counts.get(ch.topic, -1) + 1
            w.add_message(channels[ch.id], m.log_time, mutate(ch.topic, i, m.data),
                          m.publish_time, m.sequence)
        w.finish()


def test_replay_counts_and_skips_malformed_messages_and_stops_at_a_corrupt_chunk(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Recorded failures: a /gps message that was a JSON number, a /gps speed of "fast"
    and a /camera/image payload of garbage each killed the replay's acquisition thread
    (PIPELINE FAILED, a traceback); a flipped bit in a chunk did too. Now the first two
    are counted (malformed, undecodable) and skipped; the corrupt chunk ends the replay
    there, exit 2 naming it, the new recording finished with what came before."""
    cfg, _ = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0})
    assert cli.main(["run", "--config", str(cfg), "--duration", "2"]) == 0
    original = _only_recording(tmp_path / "rec")
    n_images = open_recording(original).message_counts()["/camera/image"]

    def spoil(topic: str, i: int, data: bytes) -> bytes:
        if topic == "/gps" and i == 2:
            return b"5"
        if topic == "/gps" and i == 4:
            return data.replace(b'"speed_m_s":', b'"speed_m_s":"fast","was":')
        if topic == "/camera/image" and i == 10:
            return b"\xff\x13garbage"
        return data

    spoiled = tmp_path / "spoiled.mcap"
    _copy_recording(original, spoiled, spoil)
    capsys.readouterr()
    assert cli.main(["replay", str(spoiled), "--fast", "--config", str(cfg),
                     "-o", str(tmp_path / "out")]) == 0
    assert "1 malformed and 2 undecodable messages skipped" in capsys.readouterr().out
    assert len(_slips(_only_recording(tmp_path / "out"))) == n_images - 1

    flipped = tmp_path / "flipped.mcap"
    data = bytearray(original.read_bytes())
    data[len(data) // 2] ^= 0xFF
    flipped.write_bytes(bytes(data))
    assert cli.main(["replay", str(flipped), "--fast", "--config", str(cfg),
                     "-o", str(tmp_path / "out2")]) == 2
    assert "corrupt recording" in capsys.readouterr().err
    rec = _only_recording(tmp_path / "out2")
    assert open_recording(rec).finished and 0 < len(_slips(rec)) < n_images


def _nan_safe(d: dict[str, Any]) -> dict[str, Any]:
    return {k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


def test_a_folder_of_unreadable_images_exits_2_naming_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Recorded failure: "ran 0.0 s: 0 frames (unreadable 2)" and exit 0."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for name in ("a.png", "b.png"):
        (folder / name).write_bytes(b"not a png" * 10)
    cfg = tmp_path / "file.toml"
    cfg.write_text(f"[camera]\nbackend = \"file\"\n[camera.options]\npath = \"{folder}\"\n"
                   f"[can]\ninterface = \"virtual\"\nchannel = \"e2e-{uuid.uuid4().hex}\"\n"
                   "[recording]\nenabled = false\n"
                   + "".join(f"[sensors.{n}]\nsource = \"off\"\n" for n in ("gps", "laser", "wft")))
    assert cli.main(["run", "--config", str(cfg), "--duration", "5"]) == 2
    err = capsys.readouterr().err
    assert str(folder) in err and "2 unreadable" in err


def test_an_unusable_record_dir_or_can_log_is_named_as_given(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--record-dir was reported as the configuration file's `recording.directory`; a
    CAN log that cannot be opened is named (and now opened before the bus)."""
    cfg, _ = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0})
    assert cli.main(["run", "--config", str(cfg), "--duration", "1",
                     "--record-dir", "/proc/rigd-nowhere"]) == 2
    err = capsys.readouterr().err
    assert "recording to /proc/rigd-nowhere" in err and "recording.directory" not in err
    assert cli.main(["run", "--config", str(cfg), "--duration", "1", "--no-record",
                     "--can-log", "/proc/rigd-nowhere/can.asc"]) == 2
    err = capsys.readouterr().err
    assert "/proc/rigd-nowhere/can.asc" in err


def test_replay_of_a_missing_file_names_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                           ) -> None:
    missing = tmp_path / "nope.mcap"
    assert cli.main(["replay", str(missing), "--fast", "-o", str(tmp_path / "o")]) == 2
    assert str(missing) in capsys.readouterr().err


class _FillingDisk:
    """A file on a disk that is full after `capacity` bytes (ENOSPC, as the kernel says)."""

    def __init__(self, path: Path, capacity: int) -> None:
        self._f = open(path, "xb", buffering=0)  # noqa: SIM115 (closed in close())
        self.left = capacity

    def write(self, data: Any) -> int:
        n = len(data)
        if n > self.left:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.left -= n
        written = self._f.write(data)
        return n if written is None else written

    def tell(self) -> int:
        return self._f.tell()

    def fileno(self) -> int:
        return self._f.fileno()

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _filling_disk(capacity: int) -> Callable[[Path], IO[bytes]]:
    return lambda path: cast("IO[bytes]", _FillingDisk(path, capacity))


def test_disk_full_stops_the_recording_with_an_alarm_and_can_goes_on(tmp_path: Path) -> None:
    cfg_path, channel = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0},
                                      sensors="off")
    from rigd.config import load_config

    cfg = load_config(cfg_path)
    brake = BrakeController(channel)
    daemon = Daemon(cfg, recorder_open_file=_filling_disk(3 * 1024 * 1024))
    try:
        summary = daemon.run(duration_s=3.0)
    finally:
        brake.stop()
    assert summary.recorder["alarm"], "the full disk went unnoticed"
    assert summary.recorder["errors"] >= 1
    # the brake controller kept getting every sample, in sequence
    frames = brake.decoded(SLIP_ID)
    assert len(frames) == summary.samples > 0
    assert set(brake.e2e(SLIP_ID, SLIP_DATA_ID)[1:]) == {E2eStatus.OK}


def test_unknown_and_malformed_can_frames_are_counted_and_skipped(tmp_path: Path) -> None:
    cfg_path, channel = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0},
                                      sensors="sim")
    from rigd.config import load_config

    cfg = load_config(cfg_path)
    forces_id = DB.get_message_by_name("WFT_Forces").frame_id
    garbage = [
        can.Message(arbitration_id=0x7AB, data=b"\x01\x02", is_extended_id=False),  # unknown
        can.Message(arbitration_id=forces_id, data=b"\xff\xff", is_extended_id=False),  # short
        can.Message(arbitration_id=forces_id, is_error_frame=True),
        can.Message(arbitration_id=0x1ABCDEF, data=bytes(8), is_extended_id=True),
    ]
    daemon = Daemon(cfg)
    stop = threading.Event()
    rounds: list[int] = []

    def inject() -> None:
        # once the daemon is on the bus (slip frames heard), for one second: every frame
        # sent reaches its receive queue, and it has time to read them all before it stops
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            while not stop.wait(0.02) and not brake.decoded(SLIP_ID):
                pass
            t_end = time.monotonic() + 1.0
            while not stop.wait(0.05) and time.monotonic() < t_end:
                for m in garbage:
                    bus.send(m)
                rounds.append(1)
        finally:
            bus.shutdown()

    brake = BrakeController(channel)
    t = threading.Thread(target=inject)
    t.start()
    try:
        summary = daemon.run(duration_s=4.0)
    finally:
        stop.set()
        t.join()
        brake.stop()
    assert summary.error is None and daemon.can_rx_errors == 0
    counters = daemon.sensors.counters()["can"]
    assert counters["unknown_id"] > 0
    assert counters["wft_bad_dlc"] > 0 and counters["wft_bad_frame"] > 0
    # the real transducer frames still decoded, and slip kept flowing
    assert daemon.sensors.readings["/wft"] > 0
    assert len(brake.decoded(SLIP_ID)) == summary.samples > 0
    # the bus's own account: every error frame put on it was heard and counted
    assert summary.can_rx["error_frames"] == len(rounds) > 0
    assert summary.can_rx["frames"] > 4 * len(rounds) and summary.can_rx["failures"] == 0
    assert f"({len(rounds)} error frames)" in format_summary(summary)
    # and the summary says what the sensors' decoder skipped (it said only "received N")
    line = next(ln for ln in format_summary(summary).splitlines()
                if ln.startswith("can sensors:"))
    assert f"unknown_id {counters['unknown_id']}" in line
    assert f"wft_bad_dlc {counters['wft_bad_dlc']}" in line


def test_controller_state_changes_are_reported_and_slip_goes_on(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The CAN controller going warning, error-passive, bus-off and back (SocketCAN error
    frames, as python-can's socketcan delivers them, here on the virtual bus): each change
    logged (bus-off as an error), the state in /diagnostics and the run summary, and the
    slip stream to the brake controller unbroken."""
    import logging

    cfg_path, channel = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0},
                                      sensors="off")
    from rigd.config import load_config

    def err(classes: int, ctrl: int = 0, tx: int = 0) -> can.Message:
        return can.Message(arbitration_id=classes, is_error_frame=True,
                           data=bytes([0, ctrl, 0, 0, 0, 0, tx, 0]))

    crtl_cnt, busoff, restarted = 0x004 | 0x200, 0x040, 0x100
    sequence = [err(crtl_cnt, 0x08, 97), err(crtl_cnt, 0x20, 130), err(busoff),
                err(restarted)]
    daemon = Daemon(load_config(cfg_path))
    brake = BrakeController(channel)
    sent: list[can.Message] = []

    def inject() -> None:
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            deadline = time.monotonic() + 5.0
            while not brake.decoded(SLIP_ID) and time.monotonic() < deadline:
                time.sleep(0.02)
            for msg in sequence:
                bus.send(msg)
                sent.append(msg)
                time.sleep(0.1)
        finally:
            bus.shutdown()

    t = threading.Thread(target=inject)
    t.start()
    with caplog.at_level(logging.INFO, logger="rigd.runtime.daemon"):
        try:
            summary = daemon.run(duration_s=3.5)
        finally:
            t.join()
            brake.stop()
    assert len(sent) == len(sequence)
    assert summary.can_bus["state"] == "ACTIVE" and summary.can_bus["worst"] == "BUS_OFF"
    assert summary.can_bus["changes"] == 4
    text = format_summary(summary)
    assert "controller active (worst bus-off, 4 state changes)" in text
    states = [(r.levelno, r.getMessage()) for r in caplog.records if "controller" in r.getMessage()]
    assert [m.split("controller ")[1].split(" ")[0] for _, m in states] == [
        "warning", "passive", "bus-off", "active"]
    assert states[2][0] == logging.ERROR and states[1][0] == logging.WARNING
    assert "TX errors 130" in states[1][1]
    diags = [obj for _, _, _, obj in open_recording(_only_recording(tmp_path / "rec")).iter(
        ["/diagnostics"]) if "can_bus" in obj]
    assert diags and diags[-1]["can_bus"]["worst"] == "BUS_OFF"
    # the slip stream went on through it, every sample in sequence
    assert len(brake.decoded(SLIP_ID)) == summary.samples > 0
    assert set(brake.e2e(SLIP_ID, SLIP_DATA_ID)[1:]) == {E2eStatus.OK}


def test_the_kernels_account_of_the_controller_is_polled_and_reported(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Once a second the daemon reads the controller's state from the kernel (here the
    link messages the kernel would send, through the same decoding): a controller already
    bus-off at start, with restart-ms 0, is reported as an error with the way out; its
    going error-passive, an unreadable poll, and its return to active are each reported,
    and the slip stream to the brake controller goes on throughout."""
    import logging

    from test_can_link_state import BUS_OFF, ERROR_ACTIVE, ERROR_PASSIVE, kernel_link

    from rigd.canbus.link_state import LinkState, LinkStateError, link_state_of
    from rigd.config import load_config

    answers: list[Any] = [kernel_link("can", BUS_OFF, tx=256, rx=0, restart_ms=0),
                          kernel_link("can", ERROR_PASSIVE, tx=130, rx=0, restart_ms=0),
                          LinkStateError("CAN interface 'can0': netlink busy"),
                          kernel_link("can", ERROR_ACTIVE, tx=0, rx=0, restart_ms=0)]
    reads = 0

    def reader() -> LinkState:
        nonlocal reads
        answer = answers[min(reads, len(answers) - 1)]
        reads += 1
        if isinstance(answer, LinkStateError):
            raise answer
        link = link_state_of(answer)
        assert link is not None
        return link

    cfg_path, channel = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0},
                                      sensors="off")
    daemon = Daemon(load_config(cfg_path), link_reader=reader)
    brake = BrakeController(channel)
    with caplog.at_level(logging.INFO, logger="rigd.runtime.daemon"):
        try:
            summary = daemon.run(duration_s=4.5)
        finally:
            brake.stop()
    assert summary.error is None and reads >= 4
    states = [(r.levelno, r.getMessage()) for r in caplog.records
              if re.search(r"controller \S+ \(TX errors", r.getMessage())]
    assert [m.split("controller ")[1].split(" ")[0] for _, m in states] == [
        "bus-off", "passive", "active"]
    assert states[0][0] == logging.ERROR and "TX errors 256" in states[0][1]
    assert any("restart-ms is 0" in r.getMessage() and "type can restart" in r.getMessage()
               for r in caplog.records if r.levelno == logging.ERROR)
    assert daemon.can_link_errors == 1
    assert any("state unread (1 times so far): CAN interface 'can0': netlink busy"
               in r.getMessage() for r in caplog.records)
    assert summary.can_bus["worst"] == "BUS_OFF" and summary.can_bus["state"] == "ACTIVE"
    assert summary.can_bus["changes"] == 3
    # the slip stream went on through it, every sample in sequence
    assert len(brake.decoded(SLIP_ID)) == summary.samples > 0
    assert set(brake.e2e(SLIP_ID, SLIP_DATA_ID)[1:]) == {E2eStatus.OK}


# -- live view ------------------------------------------------------------------------


def test_run_and_replay_save_a_live_view_rerun_accepts(tmp_path: Path) -> None:
    import shutil
    import subprocess

    cfg, _ = _write_config(tmp_path, {"scenario": "slow-drive", "fps": 25.0})
    live = tmp_path / "live.rrd"
    assert cli.main(["run", "--config", str(cfg), "--duration", "1.5", "--view", str(live)]) == 0
    original = _only_recording(tmp_path / "rec")
    replayed = tmp_path / "replay.rrd"
    assert cli.main(["replay", str(original), "--fast", "--config", str(cfg), "-o",
                     str(tmp_path / "out"), "--view", str(replayed)]) == 0
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    for path in (live, replayed):
        assert path.stat().st_size > 1000
        if not Path(rerun).exists():
            pytest.skip("rerun CLI not installed")
        res = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True,
                             text=True, timeout=120, check=False)
        assert res.returncode == 0, res.stderr

"""The daemon under faults a real rig produces: the laser/reference configuration reaching
the sensors, GPS and laser on CAN, a bad camera option (named by file and key), garbage
on the serial lines of GPS and laser (real pty devices), a kill -9 in the middle of a
run (the recording must be readable and recoverable) and a stall of the whole host.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.gps.nmea import with_checksum
from drivers.gps.types import KNOT_M_S
from drivers.laser.ild import distance_to_value, encode_value, value_to_distance_m
from rigd import cli
from rigd.canbus.dbc import load_dbc
from rigd.config import ReferenceSection, parse_config
from rigd.errors import ConfigError
from rigd.measure.types import Reason
from rigd.record.reader import open_recording
from rigd.reference import ReferenceConfig
from rigd.runtime.daemon import Daemon
from rigd.runtime.sensors import SensorHub

REPO = Path(__file__).resolve().parents[1]


def _base_config(record_dir: Path, *, sensors: str, extra: str = "",
                 camera: str = 'scenario = "slow-drive"\nfps = 25.0\n') -> str:
    """A simulated camera on a fresh virtual CAN channel; `sensors` holds the [sensors.*]
    tables (each test wires its own)."""
    return (
        "[camera]\nbackend = \"sim\"\nstall_timeout_s = 0.1\nreconnect_interval_s = 0.02\n"
        f"[camera.options]\n{camera}"
        f"[can]\ninterface = \"virtual\"\nchannel = \"faults-{uuid.uuid4().hex}\"\n"
        f"[recording]\ndirectory = \"{record_dir}\"\n"
        f"{sensors}{extra}"
    )


def _only_recording(directory: Path) -> Path:
    files = sorted(directory.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def _messages(path: Path, topic: str) -> list[dict[str, Any]]:
    return [dict(obj) for _, _, _, obj in open_recording(path).iter([topic])]


class Pty:
    """A pseudo-terminal standing in for a USB serial adapter: the daemon opens `path` (the
    slave) like /dev/ttyUSB0; the test writes the sensor's bytes into the master."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        # raw from the start: no echo, no CR->LF mapping, no line buffering of binary
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.written = 0

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:  # blocking master: a full pty buffer waits for the daemon to read
            n = os.write(self.master, view)
            view = view[n:]
        self.written += len(data)

    def opened_elsewhere(self) -> bool:
        """True once another fd of this process (the daemon's reader) has the slave open."""
        mine = 0
        for fd in os.listdir("/proc/self/fd"):
            with contextlib.suppress(OSError):
                if os.readlink(f"/proc/self/fd/{fd}") == self.path:
                    mine += 1
        return mine > 1  # our own slave fd is one of them

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


# -- 1. laser and reference configuration ----------------------------------------------

_RIG_KEYS = """
[sensors.laser]
source = "{source}"
url = "{url}"
protocol = "ild"
mount_offset_m = 0.1
measuring_range_m = 0.2
start_of_range_m = 0.06
[reference]
omega_cutoff_hz = 2.5
angle_sign = -1
wft_max_age_s = 0.05
laser_max_age_s = 0.3
gps_max_age_s = 1.0
max_wft_gap_s = 0.2
settle_samples = 5
min_speed_m_s = 1.5
"""


def test_laser_and_reference_keys_reach_the_serial_reader_and_the_reference() -> None:
    pty = Pty()
    text = _RIG_KEYS.format(source="serial", url=pty.path) + (
        "[sensors.gps]\nsource = \"off\"\n[sensors.wft]\nsource = \"off\"\n")
    cfg = parse_config(text, "rig-keys.toml")
    assert cfg.sensors.laser.mount_offset_m == 0.1
    assert cfg.reference.angle_sign == -1.0
    got: list[Any] = []
    ready = threading.Event()

    def sink(topic: str, reading: Any) -> None:
        got.append((topic, reading))
        ready.set()

    hub = SensorHub(cfg, load_dbc(), sink)
    assert hub.reference.config == ReferenceConfig(
        laser_offset_m=0.1, omega_cutoff_hz=2.5, angle_sign=-1.0, wft_max_age_s=0.05,
        laser_max_age_s=0.3, gps_max_age_s=1.0, max_wft_gap_s=0.2, settle_samples=5,
        min_speed_m_s=1.5)
    x = distance_to_value(0.1234, 0.2, 0.06)
    try:
        hub.start()
        deadline = time.monotonic() + 10.0
        while not pty.opened_elsewhere() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # pyserial flushes its input once it has configured the port
        pty.write(encode_value(x) * 3)
        assert ready.wait(10.0)
        deadline = time.monotonic() + 5.0
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        hub.stop()
        pty.close()
    assert len(got) == 3
    for topic, reading in got:
        assert topic == "/laser" and reading.valid
        # decoded with this sensor's range (an ILD1420-200), not the reader's default
        assert reading.distance_m == pytest.approx(value_to_distance_m(x, 0.2, 0.06), abs=1e-12)
        assert reading.distance_m == pytest.approx(0.1234, abs=5e-6)
    assert value_to_distance_m(x, 0.5, 0.1) != pytest.approx(0.1234, abs=1e-3)


def test_reference_section_defaults_are_reference_config_defaults() -> None:
    d = ReferenceConfig()
    r = ReferenceSection()
    for name in ("omega_cutoff_hz", "angle_sign", "wft_max_age_s", "laser_max_age_s",
                 "gps_max_age_s", "max_wft_gap_s", "settle_samples", "min_speed_m_s"):
        assert getattr(r, name) == getattr(d, name), name
    cfg = parse_config("", "empty.toml")
    assert SensorHub(cfg, load_dbc(), lambda t, r: None).reference.config == d


def test_simulated_rig_reports_its_mount_offset_and_range_consistently(tmp_path: Path) -> None:
    """The sim laser twin (ILD) and the reference use the configured mount and range: the
    recorded laser distance is the scene's wheel-centre height (0.295..0.302 m in this
    scenario) minus the offset, and eq. 1's R_e is the height again."""
    text = _base_config(tmp_path / "rec", sensors=(
        _RIG_KEYS.format(source="sim", url="")
        + "[sensors.gps]\nsource = \"sim\"\n[sensors.wft]\nsource = \"sim\"\n"))
    cfg = parse_config(text, "sim-keys.toml")
    daemon = Daemon(cfg)
    summary = daemon.run(duration_s=1.5)
    assert summary.error is None
    assert daemon.sensors.reference.config.laser_offset_m == 0.1
    rec = _only_recording(tmp_path / "rec")
    lasers = _messages(rec, "/laser")
    assert len(lasers) > 20
    for m in lasers:
        assert m["valid"] and 0.19 < m["distance_m"] < 0.21, m
    refs = [m for m in _messages(rec, "/slip/reference") if m["r_e_m"] is not None
            and math.isfinite(m["r_e_m"])]
    assert len(refs) > 20
    for m in refs:
        assert 0.29 < m["r_e_m"] < 0.31, m



def test_gps_and_laser_on_can_reach_the_recording_and_the_reference(tmp_path: Path) -> None:
    """`source = "can"`: a GNSS speed sensor and a laser behind a CAN interface, next to
    the (simulated) WFT. Their frames, put on the daemon's bus by a test node and
    decoded through the DBC, become /gps and /laser readings and feed eq. 1's speed
    and rolling radius."""
    import can

    from drivers.can_sensors.encode import gnss_frame, laser_frame

    text = _base_config(tmp_path / "rec", sensors=(
        "[sensors.gps]\nsource = \"can\"\n[sensors.laser]\nsource = \"can\"\n"
        "mount_offset_m = 0.01\n[sensors.wft]\nsource = \"sim\"\n"))
    cfg = parse_config(text, "can-sensors.toml")
    db = load_dbc()
    speed_m_s, distance_m = 7.25, 0.287
    stop = threading.Event()

    def node() -> None:  # the sensors' CAN outputs: GNSS at 20 Hz, laser at 100 Hz
        bus = can.Bus(interface="virtual", channel=cfg.can.channel)
        try:
            k = 0
            while not stop.wait(0.01):
                bus.send(laser_frame(db, distance_m, k))
                if k % 5 == 0:
                    bus.send(gnss_frame(db, speed_m_s, 4, True, k // 5))
                k += 1
        finally:
            bus.shutdown()

    sender = threading.Thread(target=node, daemon=True)
    sender.start()
    try:
        summary = Daemon(cfg).run(duration_s=2.0)
    finally:
        stop.set()
        sender.join(5)
    assert summary.error is None
    rec = _only_recording(tmp_path / "rec")
    gps = _messages(rec, "/gps")
    lasers = _messages(rec, "/laser")
    assert len(gps) > 10 and len(lasers) > 50
    assert all(abs(m["speed_m_s"] - speed_m_s) < 1e-3 and m["fix_quality"] == 4 for m in gps)
    assert all(m["valid"] and abs(m["distance_m"] - distance_m) < 1e-5 for m in lasers)
    refs = [m for m in _messages(rec, "/slip/reference")
            if m["r_e_m"] is not None and math.isfinite(m["r_e_m"])]
    assert len(refs) > 20
    for m in refs:  # R_e = laser distance + mount offset; V from the GNSS
        assert abs(m["r_e_m"] - (distance_m + 0.01)) < 1e-5
        assert abs(m["speed_m_s"] - speed_m_s) < 1e-3
    # every GNSS and laser frame heard became a reading: none malformed or out of range
    counts = summary.sensors["can"]
    for sensor in ("gnss", "laser"):
        assert counts[f"{sensor}_readings"] == counts[f"{sensor}_frames"] > 0, counts
        for problem in ("bad_dlc", "bad_frame", "decode_errors", "out_of_range"):
            assert counts[f"{sensor}_{problem}"] == 0, counts

@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[sensors.laser]\nmount_offset_m = \"0.1\"\n", "sensors.laser.mount_offset_m"),
        ("[sensors.laser]\nmount_offset_m = 7.0\n", "sensors.laser.mount_offset_m"),
        ("[sensors.laser]\nmeasuring_range_m = 0\n", "sensors.laser.measuring_range_m"),
        ("[sensors.laser]\nstart_of_range_m = -0.1\n", "sensors.laser.start_of_range_m"),
        ("[sensors.laser]\nstart_of_range_m = nan\n", "sensors.laser.start_of_range_m"),
        ("[sensors.gps]\nmount_offset_m = 0.1\n", "sensors.gps.mount_offset_m"),
        ("[reference]\nomega_cutoff_hz = 0\n", "reference.omega_cutoff_hz"),
        ("[reference]\nomega_cutoff_hz = 500.0\n", "reference.omega_cutoff_hz"),
        ("[reference]\nangle_sign = 0.5\n", "reference.angle_sign"),
        ("[reference]\nangle_sign = true\n", "reference.angle_sign"),
        ("[reference]\ngps_max_age_s = -1\n", "reference.gps_max_age_s"),
        ("[reference]\nsettle_samples = 2.5\n", "reference.settle_samples"),
        ("[reference]\nmin_speed_m_s = 0\n", "reference.min_speed_m_s"),
        ("[reference]\nlaser_offset_m = 0.1\n", "reference.laser_offset_m"),
        ("reference = 3\n", "reference"),
    ],
)
def test_bad_laser_and_reference_values_name_file_and_key(text: str, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(text, "/etc/rigd/rig.toml")
    assert info.value.key == key
    assert str(info.value).startswith(f"/etc/rigd/rig.toml: {key}: ")



@pytest.mark.parametrize(
    ("table", "key", "says"),
    [
        ('[camera]\nbackend = "sim"\n[camera.options]\nscenaro = "lockup"\n',
         "camera.options", "scenaro"),
        ('[camera]\nbackend = "sim"\n[camera.options]\nscenario = "no-such-scene"\n',
         "camera.options", "no-such-scene"),
        ('[camera]\nbackend = "sim"\n[camera.options]\nbuffer_frames = 0\n',
         "camera.options", "buffer_frames"),
        ('[camera]\nbackend = "u3v"\n[camera.options]\nexposure_us = -5\n',
         "camera.options", "exposure_us"),
        ('[camera]\nbackend = "v4l2"\n[camera.options]\ndevise = "/dev/video0"\n',
         "camera.options", "devise"),
    ],
)
def test_rigd_run_names_the_file_and_key_of_a_bad_camera_option(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], table: str, key: str,
        says: str) -> None:
    """The options are the backend's keyword arguments, checked by the backend when the
    camera is created: its refusal (whatever the backend raises) is a configuration error
    of `rigd run`, with exit code 2, before the measurement process or the bus starts."""
    cfg = tmp_path / "rig.toml"
    cfg.write_text(table + f'[can]\ninterface = "virtual"\nchannel = "bad-{uuid.uuid4().hex}"\n'
                   f'[recording]\ndirectory = "{tmp_path}"\n')
    assert cli.main(["run", "--config", str(cfg), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}: {key}: " in err and says in err, err
    assert "Traceback" not in err and not list(tmp_path.glob("*.mcap"))


# -- 2. garbage on the serial lines ----------------------------------------------------

def _nmea_epoch(k: int) -> tuple[bytes, list[float]]:
    """RMC + VTG with speed 20 + k/16 knots (exact in binary): the bytes and the speeds."""
    knots = 20.0 + k / 16.0
    tod = f"1200{k % 60:02d}.00"
    lines = [
        with_checksum(f"GPRMC,{tod},A,3354.9120,S,01851.8120,E,{knots:.4f},90.0,141226,,,A"),
        with_checksum(f"GPVTG,90.0,T,,M,{knots:.4f},N,{knots * 1.852:.4f},K,A"),
    ]
    return "".join(line + "\r\n" for line in lines).encode(), [knots * KNOT_M_S] * 2


def _gps_garbage(rng: random.Random, k: int) -> tuple[bytes, str]:
    kind = k % 4
    if kind == 0:
        # random binary, without the UBX sync byte 0xB5: a false UBX sync makes the parser
        # wait for the claimed length (up to 4 kB) before rescanning, which only delays
        return bytes(b for b in rng.randbytes(64) if b != 0xB5), "random"
    if kind == 1:  # a sentence cut by line noise, then one cut by the next '$'
        return b"$GPRMC,120000.00,A,3354.91\x00\xff$GPVTG,90.0,T,,M,77", "broken"
    if kind == 2:  # a plausible sentence (99 knots) whose checksum is wrong
        good = with_checksum("GPRMC,120000.00,A,3354.9120,S,01851.8120,E,99.0000,90.0,141226,,,A")
        bad = good[:-2] + ("00" if good[-2:] != "00" else "01")
        return (bad + "\r\n").encode(), "bad_checksum"
    return (("$GPRMC," + "9" * 200 + "*00\r\n").encode()), "too_long"  # > 128 bytes


def _laser_garbage(rng: random.Random, k: int) -> tuple[bytes, str]:
    kind = k % 4
    if kind == 0:
        # random binary (high-bit and control bytes: never digits, so it cannot form a
        # number), ended by a terminator as a real line break would
        data = bytes(b for b in rng.randbytes(48) if b >= 0x80 or b < 0x20)
        return data.replace(b"\r", b"").replace(b"\n", b"") + b"\r\n", "random"
    if kind == 1:
        return b"D 0.2x13\r\nD -0.5\r\nD nan\r\n", "broken"
    if kind == 2:
        return b"D " + b"9" * 80 + b"\r\n", "too_long"
    return b"\x00\x01\x02\r\n", "control"


def test_garbage_on_real_serial_ports_gives_only_the_valid_readings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gps, laser = Pty(), Pty()
    sensors = (
        f"[sensors.gps]\nsource = \"serial\"\nurl = \"{gps.path}\"\nprotocol = \"nmea\"\n"
        f"[sensors.laser]\nsource = \"serial\"\nurl = \"{laser.path}\"\nprotocol = \"ascii\"\n"
        "[sensors.wft]\nsource = \"off\"\n"
    )
    cfg = tmp_path / "serial.toml"
    cfg.write_text(_base_config(tmp_path / "rec", sensors=sensors))
    expected_speeds: list[float] = []
    expected_distances: list[float] = []
    written: dict[str, int] = {}
    errors: list[BaseException] = []

    def writer() -> None:
        try:
            deadline = time.monotonic() + 30.0
            while not (gps.opened_elsewhere() and laser.opened_elsewhere()):
                if time.monotonic() > deadline:
                    raise TimeoutError("the daemon never opened the ptys")
                time.sleep(0.01)
            time.sleep(0.3)  # pyserial flushes its input when it has configured the port
            rng = random.Random(3)
            for k in range(40):
                data, speeds = _nmea_epoch(k)
                junk, kind = _gps_garbage(rng, k)
                written[f"gps_{kind}"] = written.get(f"gps_{kind}", 0) + 1
                gps.write(junk + data)  # garbage right before a sentence, in one chunk
                expected_speeds.extend(speeds)
                for j in range(2):
                    d = round(0.25 + (2 * k + j) * 0.000125, 6)
                    junk, kind = _laser_garbage(rng, 2 * k + j)
                    written[f"laser_{kind}"] = written.get(f"laser_{kind}", 0) + 1
                    laser.write(junk + f"D {d:.6f}\r\n".encode())
                    expected_distances.append(d)
                time.sleep(0.015)
        except BaseException as err:  # reported by the test thread
            errors.append(err)

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    try:
        status = cli.main(["run", "--config", str(cfg), "--duration", "2"])
    finally:
        t.join(10.0)
        gps.close()
        laser.close()
    assert not errors, errors
    assert status == 0
    rec = _only_recording(tmp_path / "rec")
    gps_msgs = _messages(rec, "/gps")
    laser_msgs = _messages(rec, "/laser")
    # every valid reading, with the value written, in order; nothing from the garbage
    assert len(gps_msgs) == len(expected_speeds) == 80
    for m, v in zip(gps_msgs, expected_speeds, strict=True):
        assert m["valid"] and m["speed_m_s"] == pytest.approx(v, abs=1e-9)
    assert len(laser_msgs) == len(expected_distances) == 80
    for m, d in zip(laser_msgs, expected_distances, strict=True):
        assert m["valid"] and m["distance_m"] == d
    # the parsers' counts are in the run summary the user sees
    out = capsys.readouterr().out
    g = re.search(r"^gps: (\d+) readings from (\d+) bytes \((.*)\)$", out, re.M)
    lz = re.search(r"^laser: (\d+) readings from (\d+) bytes \((.*)\)$", out, re.M)
    assert g is not None and lz is not None, out
    with capsys.disabled():
        print(f"\n{g.group(0)}\n{lz.group(0)}")
    assert int(g.group(1)) == 80 and int(g.group(2)) == gps.written
    assert int(lz.group(1)) == 80 and int(lz.group(2)) == laser.written
    gc = {k: int(v) for k, v in re.findall(r"(\w+) (\d+)", g.group(3))}
    lc = {k: int(v) for k, v in re.findall(r"(\w+) (\d+)", lz.group(3))}
    assert gc["bad_checksum"] >= written["gps_bad_checksum"]
    assert gc["too_long"] >= written["gps_too_long"]
    assert gc["broken_lines"] >= 2 * written["gps_broken"]
    assert gc["garbage_bytes"] > 0
    assert lc["too_long"] >= written["laser_too_long"]
    assert lc["bad_lines"] >= 3 * written["laser_broken"] + written["laser_control"]


# -- 3. kill -9 -------------------------------------------------------------------------

def test_kill_9_leaves_a_file_readable_up_to_about_a_second_and_recoverable(
    tmp_path: Path,
) -> None:
    with _rigd_run_child(tmp_path, duration_s=60) as (child, rec_dir, log_path):
        path = _wait_for_growing_recording(rec_dir, child, log_path)
        t_kill_ns = time.monotonic_ns()
        child.send_signal(signal.SIGKILL)  # the daemon's process only: a crash
        assert child.wait(10.0) == -signal.SIGKILL
    recording = open_recording(path)
    assert not recording.finished
    last: dict[str, int] = {}
    for msg in recording.iter_raw(["/camera/image", "/slip"]):
        last[msg.topic] = max(last.get(msg.topic, 0), msg.log_time_ns)
    assert set(last) == {"/camera/image", "/slip"}, last
    for topic, t_ns in last.items():
        lost_s = (t_kill_ns - t_ns) * 1e-9
        print(f"{topic}: last message {lost_s:.3f} s before the kill")
        # the daemon stamps log_time with time.monotonic_ns(), one clock for all processes
        assert -0.1 < lost_s < 1.5, (topic, lost_s)
    out = tmp_path / "recovered.mcap"
    assert cli.main(["recover", str(path), "-o", str(out)]) == 0
    recovered = open_recording(out)
    assert recovered.finished and recovered.indexed
    counts = recovered.message_counts()
    assert counts.get("/camera/image", 0) > 0 and counts.get("/slip", 0) > 0


def test_a_host_stall_loses_only_counted_frames_and_never_sends_a_late_value_as_valid(
    tmp_path: Path,
) -> None:
    """The whole rig stops for 0.4 s (SIGSTOP of the daemon's process group: the daemon,
    the measurement and the render child, as when the machine itself stalls) while the
    camera's trigger runs on. The camera keeps what its buffer holds; every frame beyond
    is counted as a sequence gap (and as a camera overrun); no sample whose frame waited
    more than can.max_sample_age_s goes out valid; and valid samples resume."""
    with _rigd_run_child(tmp_path, duration_s=7) as (child, rec_dir, log_path):
        _wait_for_growing_recording(rec_dir, child, log_path)
        t_stop_ns = time.monotonic_ns()
        os.killpg(child.pid, signal.SIGSTOP)
        time.sleep(0.4)
        os.killpg(child.pid, signal.SIGCONT)
        t_cont_ns = time.monotonic_ns()
        assert child.wait(60.0) == 0, log_path.read_text()[-3000:]
    out = log_path.read_text()
    m = re.search(r"^drops (\d+) \(queue (\d+), camera seq gaps (\d+)\)", out, re.M)
    assert m, out[-3000:]
    drops, queue_drops, gaps = (int(g) for g in m.groups())
    print(f"host stall 0.4 s: drops {drops} (queue {queue_drops}, camera seq gaps {gaps})")
    # 0.4 s at 25 Hz is 10 triggers; the camera holds 4: about 6 lost, each counted
    assert gaps >= 3 and drops == queue_drops + gaps
    cam = re.search(r"^camera: \d+ frames read \((.*)\)$", out, re.M)
    assert cam and f"overruns {gaps}" in cam.group(1), out[-3000:]
    recording = open_recording(_only_recording(rec_dir))
    assert recording.finished
    seqs = [int(dict(o)["seq"]) for _, _, _, o in recording.iter(["/camera/frame_info"])]
    assert sum(b - a - 1 for a, b in itertools.pairwise(seqs)) == gaps  # the same frames
    # each sample with the stage times logged beside it (same log time)
    latency_at = {t: dict(o) for _, t, _, o in recording.iter(["/diagnostics"])
                  if "fps" not in o}
    samples = [(t, dict(o)) for _, t, _, o in recording.iter(["/slip"])]
    assert len(samples) == len(latency_at)
    for t, sample in samples:
        d = latency_at[t]
        if sample["valid"]:  # valid only if fresh when sent (can: 0.1 s)
            assert d["frame_to_can_latency_ms"] <= 100.0 + d["stage_ms"]["can"] + 1.0, d
        elif d["frame_to_can_latency_ms"] > 101.0 + d["stage_ms"]["can"]:
            # late: measured and sent STALE, or not waited for (OVERLOAD: its sample
            # would have come too late), or the first after the gap
            assert sample["reason"] in (int(Reason.STALE), int(Reason.OVERLOAD),
                                        int(Reason.FRAME_GAP), int(Reason.STARTING)), sample
    after = [s for t, s in samples if t > t_cont_ns + 500_000_000]
    assert after and sum(s["valid"] for s in after) > 0.8 * len(after)
    assert any(t < t_stop_ns and s["valid"] for t, s in samples)


@contextlib.contextmanager
def _rigd_run_child(tmp_path: Path, duration_s: float
                    ) -> Iterator[tuple[subprocess.Popen[bytes], Path, Path]]:
    """`rigd run` on the simulated camera (sensors off) in a child process heading its
    own process group (its measurement and render children are in it too): yields the
    child, its recording directory and its log; whatever is left is killed on the way
    out (SIGKILL ends stopped processes as well)."""
    rec_dir = tmp_path / "rec"
    cfg = tmp_path / "child.toml"
    off = "".join(f"[sensors.{n}]\nsource = \"off\"\n" for n in ("gps", "laser", "wft"))
    cfg.write_text(_base_config(rec_dir, sensors=off))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    log_path = tmp_path / "child.log"
    with open(log_path, "wb") as child_log:
        child = subprocess.Popen(
            [sys.executable, "-m", "rigd.cli", "run", "--config", str(cfg),
             "--duration", str(duration_s)],
            cwd=REPO, env=env, stdout=child_log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            yield child, rec_dir, log_path
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, signal.SIGKILL)
            child.wait(10.0)

def _wait_for_growing_recording(rec_dir: Path, child: subprocess.Popen[bytes],
                                log_path: Path) -> Path:
    """The recording once camera data has flowed into it for about 2 s.

    The header and the configuration metadata are written before the camera streams, so
    "growing" means past 1 MiB (three 640x480 images), and still growing 2 s later.
    """
    deadline = time.monotonic() + 90.0
    flowing_since: float | None = None
    size_then = 0
    while time.monotonic() < deadline:
        if child.poll() is not None:
            raise AssertionError(f"rigd run exited early: {log_path.read_text()[-2000:]}")
        files = sorted(rec_dir.glob("*.mcap"))
        size = files[0].stat().st_size if files else 0
        if flowing_since is None and size > 1 << 20:
            flowing_since, size_then = time.monotonic(), size
        elif flowing_since is not None and time.monotonic() - flowing_since >= 2.0 \
                and size > size_then:
            return files[0]
        time.sleep(0.05)
    raise AssertionError(f"no growing recording in {rec_dir}: {log_path.read_text()[-2000:]}")


@pytest.mark.parametrize("shed_after_s", [0.03, 0.0])
def test_a_camera_faster_than_the_measurement_sheds_frames_on_time(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, shed_after_s: float) -> None:
    """The simulated camera at 300 Hz, about twice what the measurement keeps up with here
    (at 200 Hz, once the measurement took 5-6 ms a frame, 20 % were shed: too close):
    the frames that waited longer than `[pipeline] shed_after_s` go out at once, invalid
    with reason OVERLOAD (counted, recorded), and the measured ones stay fresh (hardly
    any STALE). With shedding off (0), the backlog makes most measured samples STALE: the
    queue holds 32 frames, 190-320 ms at the measurement's pace (6-10 ms a frame), well
    past the 100 ms limit (with 16 frames and the measurement at 6 ms, 96 ms: 47 % stale
    in one CI run; with 8, 34 %). The measurement shares both CPUs with the rest
    (`isolate_measure = false`): confined beside the daemon, the 300 Hz renderer delivered
    about 160 frames/s, which the measurement on a CPU of its own kept up with (6 % shed)."""
    text = _base_config(
        tmp_path / "rec", sensors="[sensors.gps]\nsource = \"off\"\n[sensors.laser]\n"
        "source = \"off\"\n[sensors.wft]\nsource = \"off\"\n",
        camera='scenario = "braking-ramp"\nfps = 300.0\n',
        extra=f"[pipeline]\nshed_after_s = {shed_after_s}\nqueue_depth = 32\n"
              "isolate_measure = false\n")
    cfg = parse_config(text, "overload.toml")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # systemd's end of sd_notify
    notify.bind(str(tmp_path / "notify.sock"))
    notify.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify.sock"))
    try:
        summary = Daemon(cfg).run(duration_s=3.0)
        statuses = []
        with contextlib.suppress(BlockingIOError):
            while True:
                statuses.append(notify.recv(4096))
    finally:
        notify.close()
    assert summary.error is None
    # the service's STATUS= says so too (once a second)
    assert any(b"STATUS=fps" in m and b" shed " in m for m in statuses) == bool(shed_after_s)
    rec = _only_recording(tmp_path / "rec")
    slips = _messages(rec, "/slip")
    assert len(slips) == summary.samples
    # the once-a-second diagnostics count them as they go
    health = [m for m in _messages(rec, "/diagnostics") if "fps" in m]
    counted = health[-1]["drops"]["overload"]
    assert 0 < counted <= summary.overload if shed_after_s else counted == 0
    shed = [m for m in slips if m["reason"] == Reason.OVERLOAD]
    assert summary.overload == len(shed)
    assert all(not m["valid"] and (m["slip"] is None or not math.isfinite(m["slip"]))
               for m in shed)
    measured = [m for m in slips if m["reason"] not in (Reason.OVERLOAD, Reason.BOOTSTRAPPING,
                                                        Reason.STARTING)]
    stale = sum(m["reason"] == Reason.STALE for m in measured)
    valid = sum(m["valid"] for m in slips)
    print(f"\nshed_after_s {shed_after_s}: {len(slips)} samples, {len(shed)} shed, "
          f"{stale} of {len(measured)} measured STALE, {valid} valid; "
          f"{collections.Counter(Reason(m['reason']).name for m in slips)}")
    if shed_after_s:
        assert len(shed) >= 0.1 * len(slips)  # 24-27 % measured (the renderer's pace)
        assert stale <= 0.1 * len(measured)
        # Measured after the first bootstrap, and valid. Not a share of all the samples:
        # the bootstrap beside the stream took 72-146 frames (0.24-0.49 s) of the 3 s run
        # in one hour on this VM (the renderer at 300 Hz shares the two cores), which left
        # 19 % of the samples valid in one CI run against 30 % in another.
        assert len(measured) >= 20
        assert valid >= 0.8 * len(measured)
    else:
        assert not shed
        assert stale >= 0.5 * len(measured)

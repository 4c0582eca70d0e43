"""The sim camera's render process: same images as rendering in-process, in order, a dead
child is a disconnect the camera recovers from, and nothing outlives the camera."""

from __future__ import annotations

import itertools
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.camera import CameraState, FrameStatus, open_camera
from drivers.camera.base import Frame
from drivers.camera.errors import CameraDisconnected, CameraError, CameraTimeout
from drivers.camera.sim import SimCamera
from drivers.sim.render_process import RenderServer
from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene

REPO = Path(__file__).resolve().parents[1]
_RENDER_SLOTS = 4  # drivers.camera.sim's look-ahead: frames possibly rendered before a kill


def _gone(pid: int) -> bool:
    """The process has exited (a zombie whose new parent does not reap it counts)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def _shm_exists(name: str) -> bool:
    return Path("/dev/shm", name.lstrip("/")).exists()


def _state(cam: SimCamera) -> CameraState:
    return cam.state


def _read_n(cam: SimCamera, n: int) -> list[Frame]:
    frames: list[Frame] = []
    while len(frames) < n:
        try:
            frames.append(cam.read_frame(0.5))
        except CameraTimeout:
            pass  # a stalled reader on the virtual clock (injected stall/outage)
        except CameraDisconnected:
            pass  # the injected outage
    return frames


def test_images_identical_to_in_process_rendering_with_faults() -> None:
    # Virtual clock: both cameras see the same trigger times, faults and overruns; the
    # only difference is where the pixels are computed (blur sub-frames, JPEG, jitter).
    opts: dict[str, Any] = dict(scenario="fast-blur", jitter_s=0.0005, seed=3, drop_seqs=[4],
                drop_probability=0.1, incomplete_seqs=[6], late_seqs=[8],
                disconnect_s=[0.15, 0.2], realtime=False)
    runs = []
    for render_process in (False, True):
        cam = SimCamera(render_process=render_process, **opts)
        with cam:
            assert (cam.render_pid is not None) is render_process
            frames = _read_n(cam, 10)
            cam._virtual_now_s += 0.08  # the reader was busy: overruns in the device buffer
            frames += _read_n(cam, 10)
            counters = cam.counters()
        runs.append((frames, counters))
    (ref, ref_counters), (got, got_counters) = runs
    assert [f.seq for f in got] == [f.seq for f in ref]
    assert got_counters.get("overruns", 0) > 0 and got_counters["incomplete"] == 1
    for a, b in zip(ref, got, strict=True):
        assert (a.t_device_ns - a.t_host_ns) == (b.t_device_ns - b.t_host_ns)  # type: ignore[operator]
        assert a.status == b.status
        assert np.array_equal(a.image, b.image), f"frame {a.seq} differs"
    assert [f.status for f in got].count(FrameStatus.INCOMPLETE) == 1
    for key in ("frames", "seq_gaps", "overruns", "dropped_injected", "late_injected",
                "lost_disconnected", "reconnects"):
        assert got_counters.get(key, 0) == ref_counters.get(key, 0), key


def test_realtime_frames_are_rendered_for_their_own_seq() -> None:
    cam = open_camera("sim", scenario="braking-ramp", jitter_s=0.0005)
    assert isinstance(cam, SimCamera) and cam.render_process
    with cam:
        pid = cam.render_pid
        assert pid is not None and pid != os.getpid()
        frames = [cam.read_frame(1.0) for _ in range(15)]
        for f in frames:  # against this process's own scene, seq by seq
            assert f.t_device_ns == cam._t0_ns + round(cam.trigger_time_s(f.seq) * 1e9)
            expected = cam.scene.render_at(cam.trigger_time_s(f.seq), noise_key=f.seq)
            assert np.array_equal(f.image, expected), f"frame {f.seq}"
    seqs = [f.seq for f in frames]
    assert all(b > a for a, b in itertools.pairwise(seqs))
    c = cam.counters()
    assert c["frames"] == 15 and c["seq_gaps"] == seqs[-1] + 1 - 15 == c.get("overruns", 0)


def test_killed_child_is_a_disconnect_then_the_camera_recovers() -> None:
    cam = SimCamera(scenario="constant", width=320, height=240)
    with cam:
        for _ in range(3):
            cam.read_frame(1.0)
        old_pid = cam.render_pid
        assert old_pid is not None
        os.kill(old_pid, signal.SIGKILL)
        # Frames already rendered may still come (they are right); then the loss shows.
        with pytest.raises(CameraDisconnected, match=r"render process .*killed by SIGKILL"):
            for _ in range(_RENDER_SLOTS + 2):
                cam.read_frame(1.0)
        assert _state(cam) is CameraState.DISCONNECTED
        assert _gone(old_pid)
        # The next reads restart the child (it builds its scene: a few short reads fail).
        after = None
        for _ in range(600):
            try:
                after = cam.read_frame(0.1)
                break
            except (CameraDisconnected, CameraTimeout):
                continue
        assert after is not None, "the render process never came back"
        assert _state(cam) is CameraState.STREAMING
        new_pid = cam.render_pid
        assert new_pid is not None and new_pid != old_pid
        expected = cam.scene.render_at(cam.trigger_time_s(after.seq), noise_key=after.seq)
        assert np.array_equal(after.image, expected)
        more = [cam.read_frame(1.0) for _ in range(3)]
        assert [f.seq for f in more] == sorted({f.seq for f in more})
        c = cam.counters()
        assert c["render_process_lost"] == 1 and c["reconnects"] == 1
    assert _gone(new_pid) and multiprocessing.active_children() == []


def test_paused_child_makes_frames_late_never_wrong() -> None:
    cam = SimCamera(scenario="constant", width=320, height=240)
    with cam:
        cam.read_frame(1.0)
        pid = cam.render_pid
        assert pid is not None
        os.kill(pid, signal.SIGSTOP)  # a child that cannot keep up, at the extreme
        try:
            timeouts = 0
            for _ in range(_RENDER_SLOTS + 3):
                try:
                    cam.read_frame(0.05)
                except CameraTimeout as err:
                    assert "render process behind" in str(err)
                    timeouts += 1
            assert timeouts >= 1
        finally:
            os.kill(pid, signal.SIGCONT)
        # Late, never wrong: how late is the host's business (a clean-clone CI run once
        # waited over 1 s for the resumed child's first frame, which takes 3 ms here)
        frames = [cam.read_frame(10.0) for _ in range(8)]
        assert cam.render_pid == pid  # slow is not dead: the same child
    seqs = [f.seq for f in frames]
    assert all(b > a for a, b in itertools.pairwise(seqs))
    for f in frames:
        expected = cam.scene.render_at(cam.trigger_time_s(f.seq), noise_key=f.seq)
        assert np.array_equal(f.image, expected), f"frame {f.seq}"


def test_close_leaves_no_process_and_no_shared_memory() -> None:
    cam = SimCamera(scenario="constant", width=320, height=240)
    pids = []
    for _ in range(2):  # and it can be opened again
        with cam:
            cam.read_frame(1.0)
            assert cam._renderer is not None
            name = cam._renderer.shm_name
            assert name is not None
            # unlinked as soon as the child attached: nothing to leak if we are killed
            assert not _shm_exists(name)
            pid = cam.render_pid
            assert pid is not None and not _gone(pid)
            pids.append(pid)
        assert cam.render_pid is None and cam._renderer is None
        assert _gone(pid) and multiprocessing.active_children() == []
    assert pids[0] != pids[1]


@pytest.mark.parametrize("close_after_read_s", [0.0, 0.004, 0.008])
def test_close_from_another_thread_while_reading(close_after_read_s: float) -> None:
    # The close lands at a different point of the reader's period each time: while it
    # waits for the child's answer, while it sleeps until the frame's delivery time...
    cam = SimCamera(scenario="constant", width=320, height=240)
    cam.open()
    pid = cam.render_pid
    assert pid is not None
    read = threading.Event()
    done = threading.Event()
    failures: list[BaseException] = []
    frames_read = 0

    def reader() -> None:
        nonlocal frames_read
        while not done.is_set():
            try:
                cam.read_frame(0.2)
                frames_read += 1
                read.set()
            except CameraError:
                time.sleep(0.01)  # closed under us: a camera error, nothing else
            except BaseException as err:
                failures.append(err)
                return

    t = threading.Thread(target=reader)
    t.start()
    try:
        assert read.wait(30.0)
        while frames_read < 5:  # into the steady period (frames rendered ahead)
            time.sleep(0.005)
        read.clear()
        assert read.wait(5.0)
        time.sleep(close_after_read_s)
        cam.close()
        time.sleep(0.2)  # the reader keeps trying: it must not start a new child
    finally:
        done.set()
        t.join()
    assert failures == []
    assert _gone(pid) and cam.render_pid is None
    assert multiprocessing.active_children() == []


def test_render_server_discards_skipped_frames_and_checks_the_slot() -> None:
    config = get_scenario("constant", width_px=320, height_px=240)
    server = RenderServer(config, slots=2)
    server.start()
    scene = Scene(config)
    try:
        assert server.wait_ready(60.0)
        assert server.request(0, 0.0) and server.request(1, 0.01)
        assert not server.request(2, 0.02)  # bounded: both slots are taken
        server.discard_below(1)  # the reader skipped frame 0
        assert not server.requested(0)
        img = server.take(5, 0.05, 30.0)  # waits for a slot, requests 5 and renders it
        assert img is not None and np.array_equal(img, scene.render_at(0.05, noise_key=5))
        img1 = server.take(1, 0.01, 30.0)
        assert img1 is not None and np.array_equal(img1, scene.render_at(0.01, noise_key=1))
        assert server.free_slots() == 2
    finally:
        server.stop()
    assert server.pid is not None and _gone(server.pid)


def test_a_child_stopped_between_header_and_answer_makes_the_frame_late() -> None:
    # The child writes a slot's header, then sends its answer; stopped in between (a
    # paused process, a busy machine), the reader must time out, not block for ever.
    config = get_scenario("constant", width_px=320, height_px=240)
    server = RenderServer(config, slots=2)
    server.start()
    try:
        assert server.wait_ready(60.0)
        assert server.pid is not None
        os.kill(server.pid, signal.SIGSTOP)
        try:
            assert server.request(3, 0.03)
            slot = server._slot_of[3]
            assert server._seqs is not None
            server._seqs[slot] = 3  # the header written, the answer not yet sent
            got: list[object] = []
            reader = threading.Thread(target=lambda: got.append(server.take(3, 0.03, 0.1)),
                                      daemon=True)
            reader.start()
            reader.join(10.0)
            assert not reader.is_alive(), "take() blocked on a child that cannot answer"
            assert got == [None]  # late: no frame within the timeout, and no wrong one
        finally:
            os.kill(server.pid, signal.SIGCONT)
        img = server.take(3, 0.03, 30.0)  # the answer comes once the child runs again
        assert img is not None and np.array_equal(img, Scene(config).render_at(0.03,
                                                                               noise_key=3))
    finally:
        server.stop()


def test_child_exits_when_the_parent_is_killed(tmp_path: Path) -> None:
    script = tmp_path / "holder.py"
    script.write_text(
        "import sys, time\n"
        f"sys.path.insert(0, {str(REPO)!r})\n"
        "from drivers.camera.sim import SimCamera\n"
        "if __name__ == '__main__':\n"
        "    cam = SimCamera(scenario='constant', width=320, height=240)\n"
        "    cam.open()\n"
        "    cam.read_frame(1.0)\n"
        "    print(cam.render_pid, cam._renderer.shm_name, flush=True)\n"
        "    time.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        child_pid, shm_name = int(line.split()[0]), line.split()[1]
        assert not _gone(child_pid)
    finally:
        proc.kill()
        proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
    for _ in range(300):  # the child sees EOF on its pipe (bounded wait, not a timing test)
        if _gone(child_pid):
            break
        time.sleep(0.05)
    assert _gone(child_pid), "the render process outlived its parent"
    assert not _shm_exists(shm_name)


def test_unknown_option_names_render_process() -> None:
    with pytest.raises(CameraError, match=r"unknown option.*render_process"):
        SimCamera(render_processes=True)
    assert not SimCamera(realtime=False).render_process
    assert SimCamera(realtime=False, render_process=True).render_process
    assert not SimCamera(render_process=False).render_process


def test_render_child_runs_at_the_lower_priority_asked_for() -> None:
    config = get_scenario("constant", width_px=160, height_px=120)
    server = RenderServer(config, slots=1, nice=4)
    server.start()
    try:
        assert server.wait_ready(60.0) and server.pid is not None
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, server.pid) == min(19, mine + 4)
        img = server.take(0, 0.0, 30.0)  # and it renders as before
        assert img is not None and np.array_equal(img, Scene(config).render_at(0.0, noise_key=0))
    finally:
        server.stop()

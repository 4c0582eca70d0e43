"""Every injected fault of the emulated camera, seen through the real driver."""

from __future__ import annotations

import errno
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import usb.core

from drivers.camera import (
    CameraDisconnected,
    CameraProtocolError,
    CameraState,
    CameraTimeout,
    FrameStatus,
)
from drivers.camera.u3v import U3VCamera
from drivers.camera.u3v.emulator import EmulatedCamera, EmulatorBackend
from drivers.camera.u3v.emulator import genicam_xml as gx

W, H = 64, 48
Rig = tuple[EmulatedCamera, EmulatorBackend, U3VCamera]


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    emu = EmulatedCamera()
    backend = EmulatorBackend(emu)
    cam = U3VCamera(emu.serial, backend=backend, width=W, height=H, exposure_us=2000.0,
                    gain_db=3.0, cache_dir=tmp_path, gencp_timeout_ms=200,
                    reconnect_poll_s=0.02)
    cam.open()
    yield emu, backend, cam
    emu.stop_trigger()
    cam.close()


def _next(emu: EmulatedCamera, cam: U3VCamera) -> tuple[int, FrameStatus]:
    assert emu.trigger()
    f = cam.read_frame(1.0)
    return f.seq, f.status


def test_skipped_block_ids_are_counted_and_show_as_a_seq_gap(rig: Rig) -> None:
    emu, _, cam = rig
    assert _next(emu, cam) == (1, FrameStatus.OK)
    emu.faults.skip_frames = 2
    emu.trigger()
    emu.trigger()  # both lost inside the device
    assert _next(emu, cam) == (4, FrameStatus.OK)
    c = cam.counters()
    assert (c["block_id_gaps"], c["seq_gaps"], c["frames"]) == (2, 2, 2)


def test_short_payload_is_incomplete_never_ok(rig: Rig) -> None:
    emu, _, cam = rig
    emu.faults.short_payload = 1
    emu.trigger()
    f = cam.read_frame(1.0)
    assert f.status is FrameStatus.INCOMPLETE and f.seq == 1  # seq from the block id
    # what did arrive is the real first half; the rest is blanked, not stale
    half = (W * H + 40) // 2
    src = emu.source(0, H, W).ravel()
    assert np.array_equal(f.image.ravel()[:half], src[:half])
    assert not f.image.ravel()[half:].any()
    assert _next(emu, cam) == (2, FrameStatus.OK)
    c = cam.counters()
    assert (c["incomplete"], c["payload_incomplete"], c["completed"]) == (1, 1, 1)


def test_trailer_overrun_status_is_corrupt(rig: Rig) -> None:
    emu, _, cam = rig
    emu.faults.bad_trailer, emu.faults.trailer_status = 1, 0xA101
    assert _next(emu, cam) == (1, FrameStatus.CORRUPT)
    assert _next(emu, cam) == (2, FrameStatus.OK)
    c = cam.counters()
    assert (c["trailer_errors"], c["incomplete"]) == (1, 1)


def test_lost_trailer_shows_as_incomplete_and_the_next_frame_is_kept(rig: Rig) -> None:
    emu, _, cam = rig
    emu.faults.drop_trailer = 1
    emu.trigger()
    emu.trigger()  # its leader arrives where frame 1's trailer was due
    f1 = cam.read_frame(1.0)
    assert (f1.seq, f1.status) == (1, FrameStatus.INCOMPLETE)
    f2 = cam.read_frame(1.0)
    assert (f2.seq, f2.status) == (2, FrameStatus.OK)
    assert np.array_equal(f2.image, emu.source(1, H, W))


def test_pending_ack_delays_are_tolerated(rig: Rig) -> None:
    emu, _, cam = rig
    emu.faults.pending_acks, emu.faults.pending_ms = 4, 300  # longer than the 200 ms timeout
    cam._next_latch = 0.0  # the next frame triggers a timestamp latch: 2 transactions
    assert _next(emu, cam) == (1, FrameStatus.OK)
    gencp = cam.session_gencp
    assert gencp is not None
    assert gencp.read_u32(gx.FEATURE_BASE + gx.WIDTH) == W
    assert gencp.counters.pending_acks == 3 and gencp.counters.retries == 0


def test_stalled_endpoint_is_reset_and_streaming_resumes(rig: Rig) -> None:
    emu, _, cam = rig
    assert _next(emu, cam)[1] is FrameStatus.OK
    emu.halt_stream()
    emu.trigger()  # lost: the endpoint is halted
    with pytest.raises(CameraTimeout):
        cam.read_frame(0.1)  # EPIPE -> halt cleared -> waiting for the next frame
    assert cam.counters()["stream_resets"] == 1
    assert not emu.stream_halted
    assert _next(emu, cam) == (3, FrameStatus.OK)


def test_endpoint_that_keeps_stalling_is_an_error_not_a_hang(rig: Rig) -> None:
    emu, _, cam = rig
    emu.faults.stuck_halt = True
    emu.halt_stream()
    with pytest.raises(CameraProtocolError, match="keeps failing after 3 resets"):
        cam.read_frame(1.0)


def test_unplug_then_replug_reconnects_and_reapplies_the_configuration(rig: Rig) -> None:
    emu, backend, cam = rig
    assert _next(emu, cam) == (1, FrameStatus.OK)
    emu.unplug()
    with pytest.raises(CameraDisconnected):
        cam.read_frame(0.5)
    assert cam.state is CameraState.DISCONNECTED
    assert backend.claimed_interfaces(emu) == []
    assert usb.core.find(backend=backend) is None  # gone from enumeration
    with pytest.raises(CameraDisconnected, match="still disconnected"):
        cam.read_frame(0.1)
    emu.replug()
    assert emu.feature(gx.WIDTH) == 1280  # powered on with defaults
    emu.start_trigger(100.0)
    f = cam.read_frame(3.0)
    assert f.status is FrameStatus.OK and cam.state is CameraState.STREAMING
    assert np.array_equal(f.image, emu.source(f.seq - 1, H, W))
    assert (emu.feature(gx.WIDTH), emu.feature(gx.HEIGHT)) == (W, H)
    assert emu.feature_f64(gx.EXPOSURE_TIME) == pytest.approx(2000.0)
    assert emu.feature(gx.TRIGGER_BLOCK + gx.TRIGGER_MODE) == 1
    c = cam.counters()
    assert (c["reconnects"], c["disconnects"]) == (1, 1)
    assert backend.claimed_interfaces(emu) == [0, 1]


def test_missing_trigger_is_a_timeout_not_a_restart_loop(rig: Rig) -> None:
    emu, _, cam = rig
    assert _next(emu, cam) == (1, FrameStatus.OK)
    commands = emu.stats.commands
    for _ in range(3):
        with pytest.raises(CameraTimeout, match="hardware trigger on Line0"):
            cam.read_frame(0.05)
    assert cam.state is CameraState.STALLED
    assert emu.stats.commands == commands  # nothing was sent: no stop/start
    assert emu.acquiring
    assert _next(emu, cam) == (2, FrameStatus.OK)
    assert cam.counters()["timeouts"] == 3 and cam.counters()["reconnects"] == 0


def test_usb_error_classification() -> None:
    from drivers.camera.u3v.gencp import is_disconnect

    assert is_disconnect(usb.core.USBError("gone", None, errno.ENODEV))
    assert is_disconnect(usb.core.USBError("io", None, errno.EIO))
    assert is_disconnect(usb.core.NoBackendError("No backend available"))
    assert not is_disconnect(usb.core.USBTimeoutError("slow", None, errno.ETIMEDOUT))
    assert not is_disconnect(usb.core.USBError("stall", None, errno.EPIPE))

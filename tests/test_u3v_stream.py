"""Streaming from the emulated camera: sequence numbers, images, buffers, time mapping."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from drivers.camera import FrameStatus
from drivers.camera.u3v import U3VCamera
from drivers.camera.u3v.emulator import EmulatedCamera, EmulatorBackend
from drivers.camera.u3v.stream import parse_chunks, plan_layout
from drivers.camera.u3v.timemap import TimeMap

W, H = 64, 48


def _open(emu: EmulatedCamera, tmp_path: Path, **kw: object) -> U3VCamera:
    opts: dict[str, object] = {"width": W, "height": H, "exposure_us": 2000.0}
    opts.update(kw)
    cam = U3VCamera(emu.serial, backend=EmulatorBackend(emu), cache_dir=tmp_path, **opts)
    cam.open()
    return cam


def test_frames_carry_sequence_numbers_and_the_source_images(tmp_path: Path) -> None:
    emu = EmulatedCamera()
    cam = _open(emu, tmp_path)
    try:
        frames = []
        for _ in range(3):
            for _ in range(3):
                assert emu.trigger()
            frames += [cam.read_frame(1.0) for _ in range(3)]
        assert [f.seq for f in frames] == list(range(1, 10))
        for f in frames:
            assert f.status is FrameStatus.OK
            assert np.array_equal(f.image, emu.source(f.seq - 1, H, W))
        assert not frames[0].image.flags.writeable
        c = cam.counters()
        assert (c["frames"], c["completed"], c["seq_gaps"], c["incomplete"]) == (9, 9, 0, 0)
    finally:
        cam.close()


def test_seq_and_timestamp_come_from_the_chunk_data(tmp_path: Path) -> None:
    emu = EmulatedCamera(frame_counter_start=1000)  # FrameCounter != block id
    cam = _open(emu, tmp_path)
    try:
        emu.trigger()
        f1 = cam.read_frame(1.0)
        assert f1.seq == 1001 and cam.last_device_ticks == emu.stats.sent[-1][2]
        emu.faults.short_payload = 1  # no chunk data in this one: seq from block id + offset
        emu.trigger()
        emu.trigger()
        seqs = [(f.seq, f.status) for f in (cam.read_frame(1.0), cam.read_frame(1.0))]
        assert seqs == [(1002, FrameStatus.INCOMPLETE), (1003, FrameStatus.OK)]
        assert cam.counters()["seq_gaps"] == 0
    finally:
        cam.close()
    plain = EmulatedCamera(frame_counter_start=1000)
    cam = _open(plain, tmp_path, chunks=False)  # without chunks: the block id
    try:
        assert cam.applied["ChunkModeActive"] is False
        plain.trigger()
        assert cam.read_frame(1.0).seq == 1
    finally:
        cam.close()


def test_held_frames_are_never_overwritten_and_exhausted_pool_counts_underruns(
        tmp_path: Path) -> None:
    emu = EmulatedCamera()
    cam = _open(emu, tmp_path, buffers=2)
    try:
        emu.trigger()
        emu.trigger()
        f1, f2 = cam.read_frame(1.0), cam.read_frame(1.0)
        emu.trigger()
        emu.trigger()
        with pytest.raises(TimeoutError):
            cam.read_frame(0.2)  # both buffers held: frames 3 and 4 dropped, counted
        assert cam.counters()["underruns"] == 2
        assert np.array_equal(f1.image, emu.source(0, H, W))
        assert np.array_equal(f2.image, emu.source(1, H, W))
        del f1
        emu.trigger()
        f5 = cam.read_frame(1.0)
        assert f5.seq == 5 and np.array_equal(f5.image, emu.source(4, H, W))
        assert cam.counters()["seq_gaps"] == 2  # the drops are visible as a gap
    finally:
        cam.close()


def test_pool_grows_only_as_far_as_frames_are_held(tmp_path: Path) -> None:
    emu = EmulatedCamera()
    cam = _open(emu, tmp_path, buffers=8)
    try:
        for _ in range(4):  # read and released one at a time: the preallocated few suffice
            emu.trigger()
            cam.read_frame(1.0)
        reader = cam._session.reader if cam._session else None
        assert reader is not None and reader._pool.allocated == 4
        held = []
        for _ in range(2):
            for _ in range(4):
                emu.trigger()
            held += [cam.read_frame(1.0) for _ in range(4)]
        assert reader._pool.allocated == 8 and "underruns" not in cam.counters()
        assert [f.seq for f in held] == list(range(5, 13))
        assert all(np.array_equal(f.image, emu.source(f.seq - 1, H, W)) for f in held)
    finally:
        cam.close()


def test_multi_transfer_payload_with_final_transfers(tmp_path: Path) -> None:
    emu = EmulatedCamera()
    cam = _open(emu, tmp_path, max_transfer_bytes=1000)
    try:
        layout = cam._session.layout if cam._session else None
        assert layout is not None and layout.transfer_count == 3 and layout.final1_size > 0
        for _ in range(2):
            emu.trigger()
        f = [cam.read_frame(1.0) for _ in range(2)]
        assert [x.seq for x in f] == [1, 2] and all(x.status is FrameStatus.OK for x in f)
        assert np.array_equal(f[1].image, emu.source(1, H, W))
    finally:
        cam.close()


def test_layout_rounds_to_alignment_and_uses_maximums_for_zero_sizes() -> None:
    lay = plan_layout(307_240, 0, 0, 8)
    assert (lay.leader_size, lay.trailer_size) == (1024, 1024)
    assert (lay.transfer_size, lay.transfer_count, lay.final1_size) == (307_240, 1, 0)
    lay = plan_layout(10_001, 52, 36, 8, max_transfer=4096)
    assert (lay.leader_size, lay.trailer_size) == (56, 40)
    assert lay.transfer_size * lay.transfer_count + lay.final1_size + lay.final2_size >= 10_001
    assert all(p % 8 == 0 for p in lay.pieces)


def test_chunk_parser_rejects_garbage() -> None:
    good = bytes(16) + (1).to_bytes(4, "little") + (16).to_bytes(4, "little") \
        + (7).to_bytes(8, "little") + (3).to_bytes(4, "little") + (8).to_bytes(4, "little")
    assert parse_chunks(memoryview(good), len(good)) == {1: bytes(16), 3: (7).to_bytes(8,
                                                                                      "little")}
    bad = good[:-4] + (999).to_bytes(4, "little")
    assert parse_chunks(memoryview(bad), len(bad)) is None
    assert parse_chunks(memoryview(b"abc"), 3) is None


def test_device_time_is_mapped_to_host_time_with_its_drift(tmp_path: Path) -> None:
    emu = EmulatedCamera(clock_drift_ppm=50.0, clock_offset_ns=123_456_789_000)
    cam = _open(emu, tmp_path, latch_interval_s=0.02)
    emu.start_trigger(100.0)
    try:
        # keep the timing only: holding 150 frames would exhaust the 64 buffers
        frames = [(f.seq, f.t_device_ns, f.t_host_ns)
                  for f in (cam.read_frame(2.0) for _ in range(150))]
    finally:
        emu.stop_trigger()
        cam.close()
    fit = cam.timemap.fit
    assert fit is not None and fit.samples >= 20
    assert fit.drift_ppm(1.0) == pytest.approx(-50.0, abs=15.0)  # host ns per device tick
    truth = {counter: host_ns for _, counter, _, host_ns in emu.stats.sent}
    errors_ns = [t_dev - truth[seq] for seq, t_dev, _ in frames[-50:] if t_dev is not None]
    assert len(errors_ns) == 50
    assert abs(float(np.median(errors_ns))) < 2_000_000  # within 2 ms of the trigger time
    # exposure precedes reception (1 ms allowed for the latch round-trip asymmetry)
    assert all(t_dev is not None and t_dev <= t_host + 1_000_000
               for _, t_dev, t_host in frames[-50:])


def test_time_map_fit_ignores_outliers_and_slow_round_trips() -> None:
    rng = np.random.default_rng(3)
    tm = TimeMap()
    host0 = 1_000_000_000
    for i in range(60):
        host = host0 + i * 50_000_000
        ticks = int((host - host0) * (1 + 80e-6)) + 7_000_000_000
        jitter = int(rng.normal(0, 5_000))
        if i % 10 == 5:
            jitter += 3_000_000  # a sample delayed by a busy host
        tm.add(ticks, host + jitter - 20_000, host + jitter + 20_000)
    tm.add(ticks + 1000, host + 60_000_000, host + 90_000_000)  # 30 ms round trip: rejected
    assert tm.rejected == 1
    assert tm.fit is not None
    assert tm.fit.drift_ppm(1.0) == pytest.approx(-80.0, abs=2.0)
    t = tm.to_host_ns(ticks)
    assert t is not None and abs(t - host) < 20_000


def test_frames_arrival_keeps_the_map_causal_when_every_latch_is_late() -> None:
    """On a loaded host every latch's host time can be late (the CI run that saw exposures
    mapped 6.5 ms after their frames arrived): the frames' arrival bounds the map, which
    moves earlier just enough that no frame arrives before its exposure; a frame with a
    corrupt timestamp does not drag it; a good fit is left alone."""
    true_offset = 1_000_000_000  # host ns at ticks 0 (1 tick = 1 ns)
    transfer_ns = 1_500_000  # exposure to arrival
    for latch_late_ns, want_shift in ((6_500_000, True), (0, False)):
        tm = TimeMap()
        for i in range(8):  # latches: quick round trips, but their host times late
            ticks = i * 100_000_000
            mid = true_offset + ticks + latch_late_ns
            tm.add(ticks, mid - 50_000, mid + 50_000)
        leads = []
        for k in range(100):
            ticks = 800_000_000 + k * 10_000_000
            received = true_offset + ticks + transfer_ns
            tm.bound(ticks, received)
            t = tm.to_host_ns(ticks)
            assert t is not None
            leads.append(received - t)
        assert min(leads) >= 0  # never received before it was exposed
        if want_shift:
            # as early as the earliest arrival says, no earlier
            assert tm.causal_shift_ns == -(latch_late_ns - transfer_ns)
            assert leads[-1] == 0
        else:
            assert tm.causal_shift_ns == 0 and leads[-1] == transfer_ns
        shift = tm.causal_shift_ns
        tm.bound(900_000_000 + 10**12, true_offset + 900_000_000)  # a corrupt timestamp
        assert tm.causal_shift_ns == shift and tm.implausible == 1
        # a refit keeps the frames' bound (the latches are no better)
        tm.add(2_000_000_000, true_offset + 2_000_000_000 + latch_late_ns - 50_000,
               true_offset + 2_000_000_000 + latch_late_ns + 50_000)
        assert tm.causal_shift_ns == shift


def test_no_device_time_before_the_first_latch() -> None:
    assert TimeMap().to_host_ns(5) is None
    tm = TimeMap(nominal_ns_per_tick=8.0)
    now = time.monotonic_ns()
    tm.add(1000, now, now + 10)
    assert tm.to_host_ns(1001) == now + 5 + 8


def test_emulator_can_stream_the_simulated_scene(tmp_path: Path) -> None:
    from drivers.camera.u3v.emulator import scene_source

    source = scene_source("constant", 160, 120)
    emu = EmulatedCamera(source=source)
    cam = _open(emu, tmp_path, width=160, height=120)
    try:
        emu.trigger()
        emu.trigger()
        frames = [cam.read_frame(2.0) for _ in range(2)]
    finally:
        cam.close()
    for f in frames:
        assert f.status is FrameStatus.OK
        assert np.array_equal(f.image, source(f.seq - 1, 120, 160))
    assert not np.array_equal(frames[0].image, frames[1].image)  # consecutive frames differ

"""The `file` camera backend: a video or a folder of images, paced at its frame rate or as
fast as it reads; unreadable images counted and skipped; bad paths named."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import open_camera
from drivers.camera.errors import CameraError, CameraNotFound, EndOfStream
from drivers.camera.file import FileCamera


def _image(i: int) -> np.ndarray:
    """A 48x64 frame whose mean grey level says which frame it is."""
    return np.full((48, 64), 10 + 20 * i, np.uint8)


def _folder(tmp_path: Path, n: int) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:04d}.png"), _image(i))
    return folder


def _read_all(cam: FileCamera) -> list:
    frames = []
    with cam:
        while True:
            try:
                frames.append(cam.read_frame(1.0))
            except EndOfStream:
                return frames


def test_folder_frames_in_name_order_stamped_at_the_frame_rate(tmp_path: Path) -> None:
    folder = _folder(tmp_path, 5)
    (folder / "0002.png").write_bytes(b"\x89PNG not really")  # unreadable: skipped
    (folder / "notes.txt").write_text("not an image")  # not an image name: ignored
    cam = open_camera("file", path=str(folder), fps=50.0)
    assert isinstance(cam, FileCamera)
    frames = _read_all(cam)
    levels = [int(f.image.mean()) for f in frames]
    assert levels == [10, 30, 70, 90]  # frame 2 gone
    # a folder has no trigger clock: frames are numbered by position, stamped at
    # position / fps, so the unreadable one is a gap in the sequence, counted as such
    assert [f.seq for f in frames] == [0, 1, 3, 4]
    assert [f.t_device_ns for f in frames] == [0, 20_000_000, 60_000_000, 80_000_000]
    counters = cam.counters()
    assert counters["unreadable"] == 1 and counters["seq_gaps"] == 1


def test_video_is_paced_at_its_own_frame_rate_when_realtime(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    fps, n = 20.0, 8
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48), False)
    assert writer.isOpened()
    for i in range(n):
        writer.write(_image(i))
    writer.release()

    paced = FileCamera(path, realtime=True)
    t0 = time.monotonic()
    t0_ns = time.monotonic_ns()
    frames = _read_all(paced)
    elapsed_s = time.monotonic() - t0
    assert paced.fps == pytest.approx(fps)  # from the container
    assert len(frames) == n
    # never ahead of the file's clock: frame i is delivered no earlier than i / fps after
    # the stream started (not after frame 0 arrived: a late first frame, on a busy
    # machine, does not delay the clock of the rest)
    for i, f in enumerate(frames):
        assert f.t_device_ns == round(i * 1e9 / fps)
        assert f.t_host_ns - t0_ns >= f.t_device_ns - 2_000_000
    assert elapsed_s >= (n - 1) / fps - 0.002

    fast = FileCamera(path, fps=1.0)  # not realtime: as fast as it decodes
    t0 = time.monotonic()
    frames = _read_all(fast)
    assert len(frames) == n and frames[-1].t_device_ns == (n - 1) * 1_000_000_000
    assert time.monotonic() - t0 < (n - 1) / 2  # far quicker than its 1 fps clock


def test_looping_folder_restarts_with_rising_numbers(tmp_path: Path) -> None:
    cam = FileCamera(_folder(tmp_path, 3), fps=100.0, loop=True)
    with cam:
        frames = [cam.read_frame(1.0) for _ in range(7)]
    assert [int(f.image.mean()) for f in frames] == [10, 30, 50, 10, 30, 50, 10]
    assert [f.seq for f in frames] == list(range(7))


def test_bad_sources_name_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "none.avi"
    with pytest.raises(CameraNotFound, match=str(missing)):
        FileCamera(missing).open()
    empty = tmp_path / "empty.avi"
    empty.write_bytes(b"")
    with pytest.raises(CameraError, match=str(empty)):
        FileCamera(empty).open()
    garbage = tmp_path / "garbage.avi"
    garbage.write_bytes(b"\x00not a video\xff" * 100)
    with pytest.raises(CameraError, match=str(garbage)):
        cam = FileCamera(garbage)
        cam.open()
        cam.read_frame(1.0)  # (OpenCV may open it and find nothing to decode)
    no_images = tmp_path / "docs"
    no_images.mkdir()
    (no_images / "readme.txt").write_text("x")
    with pytest.raises(CameraError, match="no image files"):
        FileCamera(no_images).open()

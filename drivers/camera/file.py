"""`file` backend: a video file (anything OpenCV reads) or a folder of images.

Frames are numbered from 0 and stamped at `index / fps` (a video has no trigger clock);
in a folder whose image names all end in a number (frame_000123.png), that number is the
frame's index, so a missing file leaves a gap instead of shifting the times of every
frame after it. `realtime=True` paces them at that rate, otherwise they come as fast as
they are read. Unreadable images in a folder are counted (`unreadable`) and skipped; a
video that ends early ends the stream (`frame_count` says how many it declared).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from drivers.camera.base import Camera, Frame, check_fps, host_now_ns
from drivers.camera.errors import CameraError, CameraNotFound, EndOfStream

IMAGE_SUFFIXES = (".png", ".pgm", ".ppm", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg")


class FileCamera(Camera):
    backend = "file"

    def __init__(self, path: str | Path, fps: float | None = None, realtime: bool = False,
                 loop: bool = False) -> None:
        super().__init__()
        if fps is not None:
            check_fps(fps, "file")
        self.path = Path(path)
        self._fps_override = fps
        self.realtime = realtime
        self.loop = loop
        self._capture: cv2.VideoCapture | None = None
        self._images: list[Path] = []
        self._numbers: list[int] | None = None  # the images' indices from their names
        self._index = 0
        self._t0_ns = 0
        self.fps = fps or 100.0

    def _open(self) -> None:
        if not self.path.exists():
            raise CameraNotFound(f"{self.path}: no such file or folder")
        if self.path.is_dir():
            self._images = sorted(p for p in self.path.iterdir()
                                  if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._images:
                raise CameraError(f"{self.path}: folder holds no image files "
                                  f"({', '.join(IMAGE_SUFFIXES)})")
            self._numbers = _numbered(self._images)
            if self._numbers is not None:
                order = sorted(range(len(self._images)), key=self._numbers.__getitem__)
                self._images = [self._images[i] for i in order]
                self._numbers = [self._numbers[i] for i in order]
        else:
            if self.path.stat().st_size == 0:
                raise CameraError(f"{self.path}: file is empty")
            cap = cv2.VideoCapture(str(self.path))
            if not cap.isOpened():
                raise CameraError(f"{self.path}: OpenCV cannot read this video")
            self._capture = cap
            video_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if self._fps_override is None and 0 < video_fps < 10000:
                self.fps = video_fps
        self._index = 0
        self._t0_ns = host_now_ns()

    def _close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def frame_count(self) -> int | None:
        """Number of frames if the container says (may be approximate for videos)."""
        if self._images:
            return len(self._images)
        if self._capture is not None:
            n = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT))
            return n if n > 0 else None
        return None

    def _next_image(self) -> npt.NDArray[np.uint8]:
        if self._capture is not None:
            ok, image = self._capture.read()
            if not ok or image is None:
                if self.loop and self._index > 0:
                    self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    ok, image = self._capture.read()
                if not ok or image is None:
                    if self._index == 0:
                        raise CameraError(f"{self.path}: no decodable frame in the video")
                    raise EndOfStream(str(self.path))
            return _gray(image)
        while True:
            position = self._index if not self.loop else self._index % len(self._images)
            if position >= len(self._images):
                raise EndOfStream(str(self.path))
            image = cv2.imread(str(self._images[position]), cv2.IMREAD_UNCHANGED)
            if image is not None and image.ndim in (2, 3):
                return _gray(image)
            self.count("unreadable")
            self._index += 1

    def _read_internal(self, timeout_s: float) -> Frame:
        image = self._next_image()
        index = self._index
        first = 0
        if self._numbers is not None and not self.loop:
            index, first = self._numbers[index], self._numbers[0]
        self._index += 1
        t_ns = round((index - first) * 1e9 / self.fps)  # the first frame at 0, as a video's
        if self.realtime:
            delay = (self._t0_ns + t_ns - host_now_ns()) * 1e-9
            if delay > 0:
                time.sleep(delay)
        return Frame(seq=index, t_device_ns=t_ns, t_host_ns=host_now_ns(), image=image)


def _numbered(images: list[Path]) -> list[int] | None:
    """The number each image's name ends in, if every name ends in a distinct one."""
    found = [re.search(r"(\d+)$", p.stem) for p in images]
    numbers = [int(m.group(1)) for m in found if m is not None]
    if len(numbers) != len(images) or len(set(numbers)) != len(numbers):
        return None
    return numbers


def _gray(image: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.convertScaleAbs(image, alpha=255.0 / max(float(image.max()), 1.0))
    return np.ascontiguousarray(image)

"""Offline measurement: a video, an image folder or a recording through the estimator."""

from __future__ import annotations

import csv
import math
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from drivers.camera import CameraError, EndOfStream
from drivers.camera.file import FileCamera
from rigd.errors import InputError
from rigd.measure.estimator import PairDebug, SlipEstimator
from rigd.measure.types import Reason, SlipSample

CSV_COLUMNS = ("frame", "t_s", "slip", "v_tyre_px_s", "v_road_px_s", "contact_y_px", "n_tyre",
               "n_road", "n_outlier", "valid", "reason", "dt_s", "road_fit_rms_px_s",
               "tyre_fit_rms_px_s", "tyre_gradient_px_s_per_px")

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class SourceFrame:
    index: int
    t_ns: int
    image: Image


def iter_source(path: Path, fps: float | None) -> tuple[Iterator[SourceFrame], int | None]:
    """Frames of a video, an image folder or an MCAP recording; InputError if unusable."""
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.suffix.lower() == ".mcap":
        return _iter_recording(path)
    camera = FileCamera(path, fps=fps)
    try:
        camera.open()
    except CameraError as err:
        raise InputError(str(err)) from err

    def frames() -> Iterator[SourceFrame]:
        try:
            while True:
                try:
                    f = camera.read_frame()
                except EndOfStream:
                    return
                except CameraError as err:
                    raise InputError(str(err)) from err
                yield SourceFrame(f.seq, f.t_ns, f.image)
        finally:
            camera.close()

    return frames(), camera.frame_count()


def _iter_recording(path: Path) -> tuple[Iterator[SourceFrame], int | None]:
    try:
        from rigd.record.reader import open_recording
    except ImportError as err:  # pragma: no cover - the recorder ships with rigd
        raise InputError(f"{path}: reading recordings needs rigd.record ({err})") from err
    recording = open_recording(path)
    note = recording.unfinished_note()
    if note is not None:  # analysed as far as it reads, and the user told so
        print(f"rigd analyze: {note}", file=sys.stderr)

    def frames() -> Iterator[SourceFrame]:
        messages = recording.iter(topics=["/camera/image"])
        for index, (_topic, log_time_ns, publish_time_ns, image) in enumerate(messages):
            t_ns = publish_time_ns if publish_time_ns else log_time_ns
            yield SourceFrame(index, int(t_ns), np.asarray(image, np.uint8))

    return frames(), None


@dataclass(slots=True)
class AnalysisResult:
    samples: list[SlipSample] = field(default_factory=list)
    figure3: PairDebug | None = None  # one representative pair for the paper's Figure 3
    figure3_image: Image | None = None
    frames: int = 0
    bad_frames: int = 0  # frames that could not be measured at all (BAD_FRAME): counted
    declared_frames: int | None = None  # how many the container said it holds

    @property
    def valid_fraction(self) -> float:
        return sum(s.valid for s in self.samples) / max(len(self.samples), 1)


def analyze(path: Path, estimator: SlipEstimator, fps: float | None = None,
            progress: bool | None = None,
            on_sample: Callable[[SlipSample], None] | None = None) -> AnalysisResult:
    from tqdm import tqdm

    frames, total = iter_source(path, fps)
    result = AnalysisResult(declared_frames=total)
    show = sys.stderr.isatty() if progress is None else progress
    bar = tqdm(total=total, unit="frame", desc=path.name, disable=not show, leave=False)
    try:
        for f in frames:
            if result.frames == 0:
                _check_calibration_size(path, f.image, estimator)
            try:
                features = estimator.extract(f.image)
            except (ValueError, cv2.error):
                # an empty or unusable image (a corrupt recording): one invalid sample
                sample = estimator.invalid(f.t_ns, f.index, Reason.BAD_FRAME)
            else:
                sample = estimator.update(features, f.t_ns, f.index)
            result.frames += 1
            result.bad_frames += sample.reason is Reason.BAD_FRAME
            if sample.reason.name != "STARTING":
                result.samples.append(sample)
                if on_sample is not None:
                    on_sample(sample)
            # Keep a pair from the middle of the run for Figure 3.
            if sample.valid and (result.figure3 is None or f.index <= (total or 0) // 2):
                result.figure3 = estimator.last_debug
                result.figure3_image = f.image
            bar.update(1)
    finally:
        bar.close()
    if result.frames == 0:
        raise InputError(f"{path}: no frames")
    return result


def _check_calibration_size(path: Path, image: Any, estimator: Any) -> None:
    """InputError if the estimator's calibration was made for another image size (its
    lens would be wrong: the estimator refuses every frame)."""
    size = getattr(getattr(estimator, "calibration", None), "image_size", None)
    h, w = image.shape[:2]
    if size is not None and (int(size[0]), int(size[1])) != (w, h):
        raise InputError(f"{path}: frames are {w}x{h} px, the calibration is for "
                         f"{int(size[0])}x{int(size[1])} (calibrate at this size)")


def write_csv(samples: list[SlipSample], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for s in samples:
            w.writerow([s.frame, f"{s.t_s:.6f}", _num(s.slip, 6), _num(s.v_tyre_px_s, 3),
                        _num(s.v_road_px_s, 3), _num(s.contact_y_px, 3), s.n_tyre, s.n_road,
                        s.n_outlier, int(s.valid), s.reason.name, f"{s.dt_s:.6f}",
                        _num(s.road_fit_rms_px_s, 3), _num(s.tyre_fit_rms_px_s, 3),
                        _num(s.tyre_gradient_px_s_per_px, 4)])


def _num(x: float, digits: int) -> str:
    return "" if not math.isfinite(x) else f"{x:.{digits}f}"

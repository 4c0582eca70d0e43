"""The slip estimator on a simulated scene, against the scene's ground truth.

Shared by the accuracy tests and `scripts/accuracy_random.py`: every frame rendered and
measured in order, as the daemon and `rigd analyze` do, with the scene's own lens as the
calibration (what a good checkerboard calibration of that camera gives).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.sim.scene import Scene
from rigd.measure.config import MeasureConfig
from rigd.measure.estimator import SlipEstimator
from rigd.measure.types import Reason
from rigd.measure.undistort import Calibration


@dataclass(frozen=True, slots=True)
class SceneErrors:
    n: int  # samples after the first frame
    errors: npt.NDArray[np.float64]  # slip - truth of the valid ones

    @property
    def valid_fraction(self) -> float:
        return self.errors.size / max(self.n, 1)

    @property
    def rms_points(self) -> float:
        e = self.errors
        return 100.0 * float(np.sqrt(np.mean(e**2))) if e.size else float("nan")

    @property
    def max_points(self) -> float:
        return 100.0 * float(np.max(np.abs(self.errors))) if self.errors.size else 0.0


def scene_lens(scene: Scene) -> Calibration:
    """The scene's own camera matrix and distortion, as a calibration."""
    return Calibration(scene.intrinsics.camera_matrix,
                       np.asarray(scene.config.camera.dist_coeffs, np.float64),
                       (scene.intrinsics.width_px, scene.intrinsics.height_px), 0.0)


def measure_scene(scene: Scene, config: MeasureConfig | None = None) -> SceneErrors:
    """Every frame of `scene` through a `SlipEstimator` calibrated with its own lens."""
    est = SlipEstimator(config or MeasureConfig(), calibration=scene_lens(scene))
    errors: list[float] = []
    n = 0
    for i in range(scene.n_frames):
        truth = scene.truth(i)
        s = est.update(est.extract(scene.render(i)), round(truth.t_s * 1e9), i)
        if s.reason is Reason.STARTING:
            continue
        n += 1
        if s.valid:
            errors.append(s.slip - truth.slip)
    return SceneErrors(n, np.asarray(errors, np.float64))

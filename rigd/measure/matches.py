"""Correspondences between two frames, in undistorted pixel coordinates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Points = npt.NDArray[np.float64]  # (N, 2) x, y in px


@dataclass(frozen=True, slots=True)
class Matches:
    p0: Points  # positions in the earlier frame
    p1: Points  # positions in the later frame

    def __len__(self) -> int:
        return int(self.p0.shape[0])

    @property
    def d(self) -> Points:
        """Displacement p1 - p0 (px)."""
        return self.p1 - self.p0

    def select(self, mask: npt.NDArray[np.bool_]) -> Matches:
        return Matches(self.p0[mask], self.p1[mask])

    @staticmethod
    def empty() -> Matches:
        z = np.zeros((0, 2))
        return Matches(z, z.copy())

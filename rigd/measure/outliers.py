"""Step 3: initial outlier rejection of matches that move too much vertically.

The surfaces of interest move mostly horizontally. A rigidly turning sidewall also moves
vertically away from the wheel's vertical centre line, in proportion to its horizontal
motion, so the allowed vertical motion has a fixed part (bounce, noise) and a part
proportional to the horizontal motion.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from rigd.measure.matches import Matches


def vertical_inliers(matches: Matches, *, max_dy_px: float, max_dy_ratio: float,
                     frames: int = 1, expected_dy_px: npt.NDArray[np.float64] | None = None
                     ) -> npt.NDArray[np.bool_]:
    """Mask of matches whose vertical motion is plausible over `frames` frame intervals;
    with `expected_dy_px` (per match: the vertical motion its surface's predicted motion
    gives it), the part beyond that."""
    d = matches.d
    limit = max_dy_px * frames + max_dy_ratio * np.abs(d[:, 0])
    dy = d[:, 1] if expected_dy_px is None else d[:, 1] - expected_dy_px
    return np.asarray(np.abs(dy) <= limit)

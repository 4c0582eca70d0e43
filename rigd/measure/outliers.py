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
                     frames: int = 1) -> npt.NDArray[np.bool_]:
    """Mask of matches whose vertical motion is plausible over `frames` frame intervals."""
    d = matches.d
    limit = max_dy_px * frames + max_dy_ratio * np.abs(d[:, 0])
    return np.asarray(np.abs(d[:, 1]) <= limit)

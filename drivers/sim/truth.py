"""Ground truth per frame, and truth.csv reading/writing.

Image quantities are in the UNDISTORTED image of the scene's camera matrix (what
``cv2.initUndistortRectifyMap(K, dist, None, K, ...)`` produces from the rendered,
distorted frame). Image x grows to the right; a forward-driving vehicle moves the road
towards +x (inboard camera, the default), so `v_road_contact_px_s` > 0, and
`v_tyre_contact_px_s` > 0 while the wheel turns forwards (< 0 when it turns backwards,
slip < -1). An outboard camera (`side = -1`) flips both signs.

The contact point is where the tyre meets the road at the centre of the contact patch
(straight below the hub) on the visible sidewall face.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True, slots=True)
class TruthRow:
    frame: int
    t_s: float
    vehicle_speed_m_s: float
    tread_speed_m_s: float  # omega * R_e
    slip: float  # (tread - vehicle) / vehicle, SAE sign
    wheel_centre_height_m: float  # = loaded / effective rolling radius R_e
    contact_x_px: float
    contact_y_px: float
    v_road_contact_px_s: float
    v_tyre_contact_px_s: float
    theta_rad: float
    omega_rad_s: float
    road_distance_m: float
    fx_N: float
    fz_N: float


FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(TruthRow))


def write_truth(path: Path, rows: list[TruthRow]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FIELDS)
        for r in rows:
            w.writerow(_fmt(getattr(r, name)) for name in FIELDS)


def _fmt(v: float | int) -> str:
    return str(v) if isinstance(v, int) else repr(float(v))


def read_truth(path: Path | str) -> list[TruthRow]:
    """Read a truth.csv; a missing column or bad number raises ValueError naming the file,
    line and column."""
    p = Path(path)
    rows: list[TruthRow] = []
    with p.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [k for k in FIELDS if k not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{p}: missing column(s) {', '.join(missing)}")
        for line_no, rec in enumerate(reader, start=2):
            vals: dict[str, float | int] = {}
            for name in FIELDS:
                try:
                    vals[name] = int(rec[name]) if name == "frame" else float(rec[name])
                except (TypeError, ValueError):
                    raise ValueError(f"{p}:{line_no}: column {name}: bad value "
                                     f"{rec[name]!r}") from None
                if name != "frame" and not math.isfinite(float(vals[name])):
                    raise ValueError(f"{p}:{line_no}: column {name}: not finite")
            rows.append(TruthRow(**vals))  # type: ignore[arg-type]
    return rows

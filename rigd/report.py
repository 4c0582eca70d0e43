"""`rigd report`: the paper's figures from a recording, as PNG files and one HTML page.

    result = make_report(Path("run.mcap"), Path("report/"))

Figures (file names are `FIGURES`):
  slip.png        camera slip vs the traditional eq. 1 slip over the run, and an enlarged
                  quiet region: the window (3 s, or a third of a shorter run) where the
                  camera - traditional difference varies least (the paper's Figure 10)
  radius_speed.png  rolling radius: the camera contact row, scaled to metres by a linear
                  fit (scale + offset, over the run) against the laser R_e, vs the laser;
                  speed: camera road speed scaled by a fit through the origin against GPS,
                  vs GPS (Figure 7)
  tyre_speed.png  tyre contact-patch speed: camera tyre speed (the same px -> m/s scale as
                  the road) vs omega * R_e (Figures 8/9)
  force_slip.png  longitudinal force Fx against slip, camera and traditional (Figure 11)
  frame.png       one annotated frame like Figure 3: from /features if recorded, else the
                  estimator re-run on consecutive recorded images around the middle
  health.png      frame rate, drops and latency over time (/diagnostics, /camera/frame_info)

Time: camera samples are placed at their ``t_ns``, the later frame of their pair: the
estimator carries the pair's interval-mean slip to that frame (by the slip's recent rate
of change), so no half-frame lag is left to undo. Sensor messages use their ``t_ns``.

Phase lag: `phase_lag` cross-correlates the two slip signals (mean removed, on a common
1 ms grid, only where both have a valid sample nearby, normalised per lag by the overlap)
and refines the peak by parabolic interpolation. A positive lag means the traditional
slip comes later than the camera's (omega low-pass, GPS latency). A slip that only ramps
has no well-defined lag (a shift looks like an offset): `PhaseLag.reliable` is False
when the correlation peak is weak or at the end of the search range.

A missing topic makes its figures say what is missing instead of failing; a file that
is not a readable MCAP recording, or holds no message at all (a run cut off before its
first chunk was written), is an `InputError` naming it. A recorded value that is
infinite or beyond +-1e12 (corrupt: no rig quantity comes near) is treated as missing,
and the page's notes count them per topic; so is a malformed /diagnostics message.
"""

from __future__ import annotations

import html
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, never a window

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from rigd.errors import InputError
from rigd.measure.clustering import Label
from rigd.measure.estimator import PairDebug
from rigd.measure.matches import Matches
from rigd.plots import draw_figure3

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

FIGURES: tuple[str, ...] = ("slip.png", "radius_speed.png", "tyre_speed.png",
                            "force_slip.png", "frame.png", "health.png")
QUIET_WINDOW_S = 3.0
MAX_LAG_S = 0.3
LAG_GRID_S = 0.001
_MAX_GAP_S = 0.1  # a signal is not interpolated across a longer gap
# No recorded quantity (px/s, N, m, frame numbers, counts) comes near this; a larger one
# is corrupt, and scaling it for a figure (100 * 1e308) overflows to inf.
_MAX_ABS = 1e12
_MAX_BINS = 10_000  # frame-rate bins: 0.5 s wide, wider over a longer (or wild) span
_DPI = 90
_IMAGE_TOPIC = "/camera/image"
_SERIES_TOPICS = ("/slip", "/slip/reference", "/wft", "/laser", "/gps", "/diagnostics",
                  "/camera/frame_info", "/events", "/features")


# -- data ---------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Series:
    """Named columns of one topic, times in seconds from the report's t0."""

    t_s: F64
    cols: dict[str, F64]

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def col(self, name: str) -> F64:
        return self.cols.get(name, np.full(len(self), np.nan))


@dataclass(slots=True)
class ReportData:
    path: Path
    topics: dict[str, int]  # topic -> messages
    t0_ns: int
    slip: Series | None = None  # camera (DIC)
    reference: Series | None = None  # traditional eq. 1
    wft: Series | None = None
    laser: Series | None = None
    gps: Series | None = None
    frame_info: Series | None = None
    diag_frame: Series | None = None  # per-frame latency / stage times
    diag_health: Series | None = None  # once-a-second fps / drops / p99
    drops: dict[str, F64] = field(default_factory=dict)  # cumulative, on diag_health.t_s
    measure_config: dict[str, Any] = field(default_factory=dict)
    features: dict[str, Any] | None = None  # the /features message nearest the middle
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class PhaseLag:
    lag_s: float  # > 0: the traditional slip lags the camera's
    peak_r: float  # normalised correlation at the peak
    n: int  # grid points where both signals are valid
    reliable: bool
    note: str = ""


@dataclass(frozen=True, slots=True)
class LinearFit:
    """y = scale * x + offset, least squares; r2 of the fit."""

    scale: float
    offset: float
    r2: float
    n: int

    def __call__(self, x: F64) -> F64:
        return np.asarray(self.scale * x + self.offset, np.float64)


@dataclass(frozen=True, slots=True)
class FigureResult:
    file: str
    title: str
    missing: tuple[str, ...]  # what could not be drawn, and why
    caption: str = ""


@dataclass(frozen=True, slots=True)
class ReportResult:
    out_dir: Path
    index: Path
    figures: tuple[FigureResult, ...]
    lag: PhaseLag | None
    summary: dict[str, str]


def _num(v: Any) -> float:
    if v is None or isinstance(v, (dict, list, str)):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _column(values: Iterable[Any], topic: str, wild: dict[str, int]) -> F64:
    """`values` as floats, NaN where not a number; an infinite or absurd one (beyond
    `_MAX_ABS`) is NaN too (missing, as an unmeasured value is) and counted in `wild`."""
    col = np.array([_num(v) for v in values], np.float64)
    bad = np.abs(col) > _MAX_ABS  # inf included; NaN is not
    if bad.any():
        wild[topic] = wild.get(topic, 0) + int(bad.sum())
        col[bad] = np.nan
    return col


def _series(topic: str, rows: Sequence[tuple[int, dict[str, Any]]], names: Iterable[str],
            t0_ns: int, wild: dict[str, int]) -> Series:
    t = np.array([(tn - t0_ns) * 1e-9 for tn, _ in rows], np.float64)
    order = np.argsort(t, kind="stable")
    cols = {n: _column((obj.get(n) for _, obj in rows), topic, wild)[order] for n in names}
    return Series(t[order], cols)


def _time_of(obj: Any, log_ns: int, key: str = "t_ns") -> int:
    """The message's own time `key` [ns], else its log time: a string, NaN or a number
    beyond uint64 (MCAP's time) is no time."""
    t = obj.get(key) if isinstance(obj, dict) else None
    if isinstance(t, (int, float)) and not isinstance(t, bool) and 0 < t < 2**64:
        return int(t)
    return log_ns


def _drops_of(health: dict[str, Any]) -> dict[str, Any] | None:
    """A health message's drop counters by name ({} if it has none); None if `drops` is
    something else (a list, a number): the message is malformed."""
    drops = health.get("drops")
    if drops is None:
        return {}
    if isinstance(drops, dict) and all(isinstance(k, str) for k in drops):
        return drops
    return None


def load(path: Path) -> ReportData:
    """Read the series the figures need (images are read later, only the few needed)."""
    from rigd.record.reader import ReadCounters, open_recording

    rec = open_recording(path)  # a directory, a FIFO, a missing file: InputError naming it
    counted = ReadCounters()  # what its reading skipped, if it was read to count
    try:
        counts = rec.message_counts(counters=counted)
    except Exception as err:  # corrupt beyond what the reader salvages
        raise InputError(f"{path}: not a readable recording: {err}") from err
    if not any(counts.values()):  # six figures of nothing would look like a report
        how = "" if rec.finished or rec.salvage is None else (
            f" (unfinished: {rec.salvage.complete_bytes} of {rec.salvage.file_bytes} bytes "
            f"readable, then {rec.salvage.stop_reason})")
        if counted.corrupt_records or counted.orphan_messages:
            how += (f"; {counted.corrupt_records} corrupt records skipped, "
                    f"{counted.orphan_messages} messages whose channel was defined only in "
                    "a corrupt record")
        raise InputError(f"{path}: the recording holds no readable messages{how}")
    rows: dict[str, list[tuple[int, dict[str, Any]]]] = {t: [] for t in _SERIES_TOPICS}
    wanted = [t for t in _SERIES_TOPICS if t in counts]
    try:
        for topic, log_ns, _pub_ns, obj in rec.iter(topics=wanted):
            if not isinstance(obj, dict):
                continue
            rows[topic].append((_time_of(obj, log_ns), obj))
    except InputError:
        raise
    except Exception as err:
        raise InputError(f"{path}: cannot read recording: {err}") from err
    times = [tn for topic in ("/slip", "/slip/reference", "/wft", "/laser", "/gps",
                              "/camera/frame_info") for tn, _ in rows[topic]]
    t0 = min(times) if times else 0
    data = ReportData(path, counts, t0)
    note = rec.unfinished_note()
    if note is not None:
        data.notes.append(note.removeprefix(f"{path}: "))
    read = rec.last_read
    if read.decode_errors or read.corrupt_records or read.orphan_messages:
        data.notes.append(f"{read.decode_errors} messages did not decode, "
                          f"{read.corrupt_records} corrupt records skipped"
                          + (f", {read.orphan_messages} messages whose channel was defined "
                             "only in a corrupt record" if read.orphan_messages else ""))
    wild: dict[str, int] = {}  # topic -> values treated as missing
    slip_rows = [(tn, o) for tn, o in rows["/slip"] if o.get("reason_name") != "STARTING"]
    if slip_rows:
        data.slip = _series("/slip", slip_rows, ("slip", "valid", "v_tyre_px_s", "v_road_px_s",
                                                 "contact_y_px", "frame", "n_tyre", "n_road"),
                            t0, wild)
    if rows["/slip/reference"]:
        data.reference = _series("/slip/reference", rows["/slip/reference"],
                                 ("slip", "valid", "omega_rad_s", "r_e_m", "speed_m_s"), t0,
                                 wild)
    if rows["/wft"]:
        data.wft = _series("/wft", rows["/wft"], ("fx_n", "fy_n", "fz_n"), t0, wild)
    if rows["/laser"]:
        data.laser = _series("/laser", rows["/laser"], ("distance_m", "valid"), t0, wild)
    if rows["/gps"]:
        data.gps = _series("/gps", rows["/gps"], ("speed_m_s", "valid"), t0, wild)
    if rows["/camera/frame_info"]:
        fi = [(_time_of(o, tn, "t_host_ns"), o) for tn, o in rows["/camera/frame_info"]]
        data.frame_info = _series("/camera/frame_info", fi, ("seq",), t0, wild)
    per_frame = [(tn, o) for tn, o in rows["/diagnostics"] if "fps" not in o]
    health = [(tn, o) for tn, o in rows["/diagnostics"] if "fps" in o]
    well_formed = [(tn, o) for tn, o in health if _drops_of(o) is not None]
    if len(well_formed) < len(health):
        data.notes.append(f"{len(health) - len(well_formed)} malformed /diagnostics messages "
                          "skipped (drops not a table of counters)")
        health = well_formed
    if per_frame:
        data.diag_frame = _series("/diagnostics", per_frame, ("frame_to_can_latency_ms",), t0,
                                  wild)
    if health:
        data.diag_health = _series("/diagnostics", health, ("fps", "frame_to_can_latency_ms"),
                                   t0, wild)
        drops = [_drops_of(o) or {} for _, o in health]
        for k in sorted({k for d in drops for k in d}):
            vals = _column((d.get(k) for d in drops), "/diagnostics", wild)
            data.drops[k] = vals[np.argsort([tn for tn, _ in health], kind="stable")]
    for topic, n in wild.items():
        data.notes.append(f"{topic}: {n} values infinite or beyond +-{_MAX_ABS:.0e} treated "
                          "as missing")
    for _, o in rows["/events"]:
        if o.get("kind") == "config" and isinstance(o.get("data"), dict):
            measure = o["data"].get("measure")
            if isinstance(measure, dict):
                data.measure_config = dict(measure)
    if rows["/features"]:
        feats = sorted(rows["/features"], key=lambda r: r[0])
        data.features = dict(feats[len(feats) // 2][1])
    return data


# -- analysis -----------------------------------------------------------------------------
def interp_at(t_src: F64, y_src: F64, t_query: F64, max_gap_s: float = _MAX_GAP_S) -> F64:
    """`y_src` linearly interpolated at `t_query`; NaN where the two finite samples around
    a query are more than `max_gap_s` apart (a gap), or more than half of it outside."""
    ok = np.isfinite(y_src) & np.isfinite(t_src)
    ts, ys = t_src[ok], y_src[ok]
    out = np.full(t_query.shape, np.nan)
    if ts.size == 0:
        return out
    order = np.argsort(ts, kind="stable")
    ts, ys = ts[order], ys[order]
    out = np.interp(t_query, ts, ys)
    if ts.size > 1:
        i = np.clip(np.searchsorted(ts, t_query), 1, ts.size - 1)
        span = ts[i] - ts[i - 1]  # the two samples a query lies between
        inside = (t_query >= ts[0]) & (t_query <= ts[-1])
        out[inside & (span > max_gap_s)] = np.nan
    out[(t_query < ts[0] - max_gap_s / 2) | (t_query > ts[-1] + max_gap_s / 2)] = np.nan
    return np.asarray(out, np.float64)


def phase_lag(t_a_s: F64, a: F64, t_b_s: F64, b: F64, *, max_lag_s: float = MAX_LAG_S,
              grid_s: float = LAG_GRID_S, min_r: float = 0.3) -> PhaseLag | None:
    """How much `b` lags `a` (s): the peak of their normalised cross-correlation.

    Both are resampled on a common grid (NaN where a signal has no valid sample within
    `_MAX_GAP_S`); the correlation at each lag is taken over the points where both are
    valid and normalised by their count, then the peak is refined by a parabola through
    it and its neighbours. None if the signals do not overlap enough.
    """
    fa, fb = np.isfinite(a) & np.isfinite(t_a_s), np.isfinite(b) & np.isfinite(t_b_s)
    if fa.sum() < 10 or fb.sum() < 10:
        return None
    lo = max(float(t_a_s[fa].min()), float(t_b_s[fb].min()))
    hi = min(float(t_a_s[fa].max()), float(t_b_s[fb].max()))
    if hi - lo < 4 * max_lag_s:
        max_lag_s = (hi - lo) / 4
    if max_lag_s < 5 * grid_s:
        return None
    g = np.arange(lo, hi, grid_s)
    ga = interp_at(t_a_s[fa], a[fa], g)
    gb = interp_at(t_b_s[fb], b[fb], g)
    ma, mb = np.isfinite(ga), np.isfinite(gb)
    both = ma & mb
    if both.sum() < 20:
        return None
    za = np.where(ma, ga - np.nanmean(ga[both]), 0.0)
    zb = np.where(mb, gb - np.nanmean(gb[both]), 0.0)
    n = g.size
    size = 1 << math.ceil(math.log2(2 * n))

    def xcorr(x: F64, y: F64) -> F64:
        # c[L] = sum_t x[t] y[t + L], for L = -(n-1) .. n-1 (zero padded, not circular)
        c = np.fft.irfft(np.conj(np.fft.rfft(x, size)) * np.fft.rfft(y, size), size)
        return np.asarray(np.concatenate([c[size - (n - 1):], c[:n]]), np.float64)

    # Pearson's r at every lag over exactly the pairs valid at that lag: the sums of a, b,
    # a^2, b^2 and a*b over those pairs, each one correlation of masked signals.
    fma, fmb = ma.astype(np.float64), mb.astype(np.float64)
    cnt = np.rint(xcorr(fma, fmb))
    sa, sb = xcorr(za, fmb), xcorr(fma, zb)
    saa, sbb = xcorr(za * za, fmb), xcorr(fma, zb * zb)
    sab = xcorr(za, zb)
    lags = np.arange(-(n - 1), n) * grid_s
    sel = (np.abs(lags) <= max_lag_s + 1e-12) & (cnt >= max(20, both.sum() // 4))
    with np.errstate(invalid="ignore", divide="ignore"):
        den = np.sqrt(np.maximum((cnt * saa - sa * sa) * (cnt * sbb - sb * sb), 1e-300))
        r = np.where(sel, (cnt * sab - sa * sb) / den, -np.inf)
    k = int(np.argmax(r))
    if not math.isfinite(r[k]):
        return None
    lag = float(lags[k])
    edge = not (sel[k - 1] and sel[k + 1]) if 0 < k < r.size - 1 else True
    if not edge:
        y0, y1, y2 = r[k - 1], r[k], r[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            lag += float(0.5 * (y0 - y2) / den) * grid_s
    peak = float(r[k])
    in_range = r[np.isfinite(r)]
    note = ""
    if peak - float(in_range.min()) < 0.02:
        # e.g. a pure ramp: every shift correlates equally well (it looks like an offset)
        note = "flat correlation: the signals have no feature to align"
    elif edge:
        note = f"peak at the end of the +-{1e3 * max_lag_s:.0f} ms search range"
    elif peak < min_r:
        note = f"weak correlation (r = {peak:.2f})"
    return PhaseLag(lag, peak, int(both.sum()), not note, note)


def quiet_window(t_s: F64, diff: F64, width_s: float) -> tuple[float, float] | None:
    """The [t, t + width_s) window whose finite `diff` values have the lowest variance."""
    ok = np.isfinite(diff) & np.isfinite(t_s)
    t, d = t_s[ok], diff[ok]
    if t.size < 5:
        return None
    order = np.argsort(t, kind="stable")
    t, d = t[order], d[order]
    c1 = np.concatenate([[0.0], np.cumsum(d)])
    c2 = np.concatenate([[0.0], np.cumsum(d * d)])
    end = np.searchsorted(t, t + width_s)
    cnt = end - np.arange(t.size)
    enough = (cnt >= 5) & (t + width_s <= t[-1] + 1e-9)
    if not enough.any():
        enough = cnt >= 5
    if not enough.any():
        return None
    i = np.arange(t.size)
    mean = (c1[end] - c1[i]) / np.maximum(cnt, 1)
    var = (c2[end] - c2[i]) / np.maximum(cnt, 1) - mean * mean
    var = np.where(enough, var, np.inf)
    k = int(np.argmin(var))
    return float(t[k]), float(t[k] + width_s)


def fit_linear(x: F64, y: F64) -> LinearFit | None:
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or float(np.ptp(x[ok])) == 0.0:
        return None
    scale, offset = np.polyfit(x[ok], y[ok], 1)
    return LinearFit(float(scale), float(offset), _r2(y[ok], scale * x[ok] + offset),
                     int(ok.sum()))


def fit_scale(x: F64, y: F64) -> LinearFit | None:
    """y = scale * x (through the origin: 0 px/s is standing still)."""
    ok = np.isfinite(x) & np.isfinite(y)
    den = float(np.sum(x[ok] ** 2))
    if ok.sum() < 3 or den == 0.0:
        return None
    scale = float(np.sum(x[ok] * y[ok]) / den)
    return LinearFit(scale, 0.0, _r2(y[ok], scale * x[ok]), int(ok.sum()))


def _r2(y: F64, pred: F64) -> float:
    ss = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - float(np.sum((y - pred) ** 2)) / ss if ss > 0 else math.nan


# -- figures ------------------------------------------------------------------------------
def _missing(ax: Axes, what: str) -> None:
    ax.text(0.5, 0.5, what, ha="center", va="center", wrap=True, fontsize=10,
            transform=ax.transAxes, color="0.3")
    ax.set_xticks([])
    ax.set_yticks([])


def _save(fig: Figure, out: Path) -> None:
    fig.tight_layout()
    fig.savefig(out, dpi=_DPI)
    plt.close(fig)


def _valid(s: Series, name: str = "slip") -> npt.NDArray[np.bool_]:
    return np.asarray((s.col("valid") > 0.5) & np.isfinite(s.col(name)), np.bool_)


def _camera_slip(d: ReportData) -> tuple[F64, F64] | None:
    if d.slip is None:
        return None
    v = _valid(d.slip)
    return (d.slip.t_s[v], d.slip.col("slip")[v]) if v.any() else None


def _reference_slip(d: ReportData) -> tuple[F64, F64] | None:
    if d.reference is None:
        return None
    v = _valid(d.reference)
    return (d.reference.t_s[v], d.reference.col("slip")[v]) if v.any() else None


def fig_slip(d: ReportData, out: Path, lag: PhaseLag | None) -> FigureResult:
    title = "Slip ratio: camera (DIC) vs traditional (eq. 1)"
    cam, ref = _camera_slip(d), _reference_slip(d)
    missing: list[str] = []
    if cam is None:
        missing.append("no valid camera slip (/slip)")
    if ref is None:
        missing.append("no valid traditional slip (/slip/reference)")
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.5))
    caption = ""
    if cam is None and ref is None:
        _missing(ax1, "; ".join(missing))
        _missing(ax2, "no quiet region without slip")
        _save(fig, out)
        return FigureResult(out.name, title, tuple(missing))
    def draw(ax: Axes) -> None:
        if ref is not None:
            ax.plot(ref[0], 100 * ref[1], "-", color="0.35", lw=1.2, label="traditional (eq. 1)")
        if cam is not None:
            ax.plot(cam[0], 100 * cam[1], ".", ms=3, color="tab:red", label="camera (DIC)")
        ax.set_ylabel("slip ratio [%]")
        ax.grid(alpha=0.3)

    draw(ax1)
    if cam is not None and ref is not None:
        diff = cam[1] - interp_at(ref[0], ref[1], cam[0])
        t_diff = cam[0]
        basis = "lowest variance of camera - traditional"
    else:
        t_diff, diff = cam if cam is not None else ref  # type: ignore[misc]
        basis = "lowest variance of the only slip signal"
    span = float(np.nanmax(t_diff) - np.nanmin(t_diff)) if t_diff.size else 0.0
    width = min(QUIET_WINDOW_S, span / 3) if span > 0 else 0.0
    win = quiet_window(t_diff, diff, width) if width > 0 else None
    lag_text = ""
    if lag is not None:
        lag_text = f"\ntraditional lags camera by {1e3 * lag.lag_s:+.1f} ms"
        if not lag.reliable:
            lag_text += f" (unreliable: {lag.note})"
    ax1.set_title(title + lag_text, fontsize=10)
    if win is not None:
        ax1.axvspan(win[0], win[1], color="tab:blue", alpha=0.12, label="quiet region")
        draw(ax2)
        ax2.set_xlim(win)
        ys = []
        for sig in (cam, ref):
            if sig is not None:
                sel = (sig[0] >= win[0]) & (sig[0] <= win[1])
                ys.extend((100 * sig[1][sel]).tolist())
        if ys:
            lo, hi = float(np.min(ys)), float(np.max(ys))
            pad = max(0.5, 0.1 * (hi - lo))
            ax2.set_ylim(lo - pad, hi + pad)
        ax2.set_title(f"Enlarged quiet region {win[0]:.2f}-{win[1]:.2f} s ({basis})",
                      fontsize=10)
        caption = f"quiet region {win[0]:.2f}-{win[1]:.2f} s"
    else:
        _missing(ax2, "too few samples for a quiet region")
    ax1.legend(loc="best", fontsize=8)
    ax2.set_xlabel("time [s]")
    _save(fig, out)
    return FigureResult(out.name, title, tuple(missing), caption)


def _laser_radius(d: ReportData) -> tuple[F64, F64, str] | None:
    """R_e over time: the reference's r_e_m (laser + mount offset), else the raw laser."""
    if d.reference is not None and np.isfinite(d.reference.col("r_e_m")).any():
        return d.reference.t_s, d.reference.col("r_e_m"), "R_e (laser, /slip/reference)"
    if d.laser is not None:
        v = d.laser.col("valid") > 0.5
        if v.any():
            return d.laser.t_s[v], d.laser.col("distance_m")[v], "laser distance (/laser)"
    return None


def _gps_speed(d: ReportData) -> tuple[F64, F64] | None:
    if d.gps is not None:
        v = (d.gps.col("valid") != 0.0) & np.isfinite(d.gps.col("speed_m_s"))
        if v.any():
            return d.gps.t_s[v], d.gps.col("speed_m_s")[v]
    if d.reference is not None and np.isfinite(d.reference.col("speed_m_s")).any():
        return d.reference.t_s, d.reference.col("speed_m_s")
    return None


def speed_scale(d: ReportData) -> LinearFit | None:
    """m/s per px/s: camera road speed against GPS, through the origin, over the run."""
    gps = _gps_speed(d)
    if d.slip is None or gps is None:
        return None
    v = _valid(d.slip, "v_road_px_s")
    x = d.slip.col("v_road_px_s")[v]
    return fit_scale(x, interp_at(gps[0], gps[1], d.slip.t_s[v], max_gap_s=0.5))


def fig_radius_speed(d: ReportData, out: Path) -> FigureResult:
    title = "Rolling radius and speed: camera (scaled) vs laser and GPS"
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.5))
    missing: list[str] = []
    radius = _laser_radius(d)
    notes = []
    if d.slip is None or radius is None:
        what = [w for w, m in (("camera contact row (/slip)", d.slip is None),
                               ("laser R_e (/slip/reference or /laser)", radius is None)) if m]
        missing.append("rolling radius: missing " + ", ".join(what))
        _missing(ax1, missing[-1])
    else:
        y = d.slip.col("contact_y_px")
        ref_at = interp_at(radius[0], radius[1], d.slip.t_s)
        fit = fit_linear(y, ref_at)
        ax1.plot(radius[0], 1e3 * radius[1], "-", color="0.35", lw=1.2, label=radius[2])
        if fit is not None:
            ax1.plot(d.slip.t_s, 1e3 * fit(y), "-", color="tab:purple", lw=1,
                     label=f"camera contact row, scaled: {1e3 * fit.scale:+.3f} mm/px, "
                     f"offset {1e3 * fit.offset:.1f} mm (fit, R^2 {fit.r2:.2f})")
            notes.append(f"radius fit {1e3 * fit.scale:+.4f} mm/px, R^2 {fit.r2:.2f}")
        else:
            missing.append("rolling radius: camera and laser do not overlap; no fit")
            ax1.text(0.02, 0.05, missing[-1], transform=ax1.transAxes, fontsize=8)
        ax1.set_ylabel("R_e [mm]")
        ax1.legend(loc="best", fontsize=7)
        ax1.grid(alpha=0.3)
    ax1.set_title("Rolling radius: camera contact height (linear fit px -> m over the run) "
                  "vs laser", fontsize=10)
    gps = _gps_speed(d)
    k = speed_scale(d)
    if d.slip is None or gps is None:
        what = [w for w, m in (("camera road speed (/slip)", d.slip is None),
                               ("GPS speed (/gps)", gps is None)) if m]
        missing.append("speed: missing " + ", ".join(what))
        _missing(ax2, missing[-1])
    else:
        ax2.plot(gps[0], gps[1], "-", color="0.35", lw=1.2, label="GPS")
        if k is not None:
            v = _valid(d.slip, "v_road_px_s")
            ax2.plot(d.slip.t_s[v], k(d.slip.col("v_road_px_s")[v]), ".", ms=3,
                     color="tab:blue", label=f"camera road speed, scaled: "
                     f"{1e3 * k.scale:.4f} mm/px (fit through 0, R^2 {k.r2:.2f})")
            notes.append(f"speed scale {1e3 * k.scale:.4f} mm/px")
        else:
            missing.append("speed: no valid camera road speed overlapping GPS; no fit")
            ax2.text(0.02, 0.05, missing[-1], transform=ax2.transAxes, fontsize=8)
        ax2.set_ylabel("speed [m/s]")
        ax2.legend(loc="best", fontsize=7)
        ax2.grid(alpha=0.3)
    ax2.set_title("Speed: camera road speed (scaled against GPS over the run) vs GPS",
                  fontsize=10)
    ax2.set_xlabel("time [s]")
    _save(fig, out)
    return FigureResult(out.name, title, tuple(missing), "; ".join(notes))


def fig_tyre_speed(d: ReportData, out: Path) -> FigureResult:
    title = "Tyre contact-patch speed: camera vs omega * R_e"
    fig, ax = plt.subplots(figsize=(9, 4))
    k = speed_scale(d)
    have_ref = d.reference is not None and np.isfinite(
        d.reference.col("omega_rad_s") * d.reference.col("r_e_m")).any()
    missing = []
    if not have_ref:
        missing.append("no omega * R_e (/slip/reference with omega_rad_s and r_e_m)")
    if d.slip is None:
        missing.append("no camera tyre speed (/slip)")
    elif k is None:
        missing.append("no px -> m/s scale (needs valid camera road speed and GPS)")
    if have_ref and d.reference is not None:
        ax.plot(d.reference.t_s, d.reference.col("omega_rad_s") * d.reference.col("r_e_m"),
                "-", color="0.35", lw=1.2, label="omega * R_e (WFT, laser)")
    if d.slip is not None and k is not None:
        v = _valid(d.slip, "v_tyre_px_s")
        ax.plot(d.slip.t_s[v], k(d.slip.col("v_tyre_px_s")[v]), ".", ms=3, color="tab:red",
                label=f"camera tyre speed (road scale {1e3 * k.scale:.4f} mm/px)")
    if missing and not (have_ref or (d.slip is not None and k is not None)):
        _missing(ax, "; ".join(missing))
    else:
        if missing:
            ax.text(0.02, 0.05, "; ".join(missing), transform=ax.transAxes, fontsize=8)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("speed [m/s]")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=10)
    _save(fig, out)
    return FigureResult(out.name, title, tuple(missing))


def fig_force_slip(d: ReportData, out: Path) -> FigureResult:
    title = "Longitudinal force Fx vs slip ratio"
    fig, ax = plt.subplots(figsize=(7, 5))
    missing = []
    cam, ref = _camera_slip(d), _reference_slip(d)
    if d.wft is None or not np.isfinite(d.wft.col("fx_n")).any():
        missing.append("no force Fx (/wft)")
        _missing(ax, "; ".join(missing))
    else:
        drawn = False
        for sig, colour, name in ((ref, "0.35", "traditional (eq. 1)"),
                                  (cam, "tab:red", "camera (DIC)")):
            if sig is None:
                missing.append(f"no valid {name} slip")
                continue
            fx = interp_at(d.wft.t_s, d.wft.col("fx_n"), sig[0])
            ok = np.isfinite(fx)
            if ok.any():
                ax.plot(100 * sig[1][ok], fx[ok], ".", ms=2.5, color=colour, label=name,
                        alpha=0.8)
                drawn = True
        if drawn:
            ax.set_xlabel("slip ratio [%]")
            ax.set_ylabel("Fx [N]")
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=8)
            if missing:
                ax.text(0.02, 0.05, "; ".join(missing), transform=ax.transAxes, fontsize=8)
        else:
            missing.append("no slip overlapping the WFT readings")
            _missing(ax, "; ".join(missing))
    ax.set_title(title, fontsize=10)
    _save(fig, out)
    return FigureResult(out.name, title, tuple(missing))


def _pair_from_features(d: ReportData, measure: Any) -> tuple[PairDebug, int] | None:
    f = d.features
    if f is None:
        return None
    try:
        x, y = np.asarray(f["x_px"], float), np.asarray(f["y_px"], float)
        dx, dy = np.asarray(f["dx_px"], float), np.asarray(f["dy_px"], float)
        cls = np.asarray(f["cls"], np.int8)
    except (KeyError, TypeError, ValueError):
        return None
    if not (x.shape == y.shape == dx.shape == dy.shape == cls.shape) or x.size == 0:
        return None
    frame = int(f.get("frame", -1))
    contact = math.nan
    if d.slip is not None:
        hit = np.flatnonzero(d.slip.col("frame") == frame)
        if hit.size:
            contact = float(d.slip.col("contact_y_px")[hit[0]])
    if not math.isfinite(contact):
        tyre, road = y[cls == Label.TYRE], y[cls == Label.ROAD]
        contact = float(0.5 * (tyre.max() + road.min())) if tyre.size and road.size else float(
            np.median(y))
    hh, gap, rh = (measure.window_half_height_px, measure.road_gap_px, measure.road_height_px)
    p1 = np.stack([x, y], axis=1)
    pair = PairDebug(frame - 1, frame, Matches(p1 - np.stack([dx, dy], axis=1), p1), cls,
                     (contact - hh, contact + hh), (contact + gap, contact + gap + rh),
                     contact, None, None)
    return pair, frame


def _images(d: ReportData, wanted: set[int] | None, around: int | None,
            n: int) -> list[tuple[int, int, Image]]:
    """Recorded images (camera seq, t_ns, pixels): those with seq in `wanted`, or `n`
    consecutive ones ending at index `around`. Only those are decoded (a long recording
    has tens of thousands); one that does not decode is skipped."""
    from rigd.record.reader import decode_message, open_recording

    out: list[tuple[int, int, Image]] = []
    rec = open_recording(d.path)
    for i, msg in enumerate(rec.iter_raw(topics=[_IMAGE_TOPIC])):
        if (wanted is not None and msg.sequence in wanted) or (
                around is not None and around - n < i <= around):
            try:
                obj = decode_message(msg)
            except Exception as err:  # a damaged image: say so, draw from another
                d.notes.append(f"image {msg.sequence} not decoded: {err}")
                continue
            img = getattr(obj, "image", None)
            if img is not None:
                t_ns = int(getattr(obj, "t_ns", 0) or msg.publish_time_ns or msg.log_time_ns)
                out.append((int(msg.sequence), t_ns, img))
        if around is not None and i >= around:
            break
    return out


def _measure_config(d: ReportData) -> Any:
    from rigd.measure.config import MeasureConfig

    try:
        return MeasureConfig.from_mapping(dict(d.measure_config), str(d.path), "measure")
    except Exception as err:  # a recording from another version; defaults still draw
        d.notes.append(f"recorded [measure] not usable here ({err}); defaults used")
        return MeasureConfig()


def fig_frame(d: ReportData, out: Path) -> FigureResult:
    title = "Annotated frame (Figure 3): tyre red, road blue, outliers green"
    fig, ax = plt.subplots(figsize=(7, 5.6))
    measure = _measure_config(d)
    missing: list[str] = []
    caption = ""
    from_features = _pair_from_features(d, measure)
    pair: PairDebug | None = None
    image: Image | None = None
    if from_features is not None:
        pair, frame = from_features
        imgs = _images(d, {frame}, None, 0)
        if imgs:
            image = imgs[0][2]
            caption = f"keypoints of frame {frame} from /features"
        else:
            missing.append(f"no recorded image for frame {frame} of /features")
    n_images = d.topics.get(_IMAGE_TOPIC, 0)
    if pair is None or image is None:
        if n_images < 2:
            missing.append("fewer than two recorded images (/camera/image)")
        else:
            from rigd.measure.estimator import SlipEstimator

            est = SlipEstimator(measure)  # no calibration: points in raw image pixels
            imgs = _images(d, None, n_images // 2, min(8, n_images))
            best: tuple[PairDebug, Image] | None = None
            for seq, t_ns, img in imgs:
                sample = est.update(est.extract(img), t_ns, seq)
                dbg = est.last_debug
                if dbg is not None and dbg.frame1 == seq and (sample.valid or best is None):
                    best = (dbg, img)
            if best is None:
                missing.append(f"the estimator measured no pair in {len(imgs)} images around "
                               "the middle of the run")
            else:
                pair, image = best
                caption = (f"estimator re-run on {len(imgs)} recorded images around the "
                           f"middle (frames {pair.frame0} -> {pair.frame1}, no calibration)")
                missing = [m for m in missing if "/features" not in m]
    if pair is not None and image is not None:
        draw_figure3(ax, image, pair)
        ax.set_title(f"{title}\n{caption}", fontsize=9)
    else:
        _missing(ax, "; ".join(missing))
        ax.set_title(title, fontsize=10)
    _save(fig, out)
    return FigureResult(out.name, title, tuple(missing), caption)


def fig_health(d: ReportData, out: Path) -> FigureResult:
    title = "Frame rate, drops and latency"
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    missing = []
    # frame rate: from the frame arrivals if recorded (every frame), else the health fps
    fi = d.frame_info
    if fi is not None and len(fi) >= 2:
        t = fi.t_s
        # one arrival stamped years off must not ask for billions of bins
        width = max(0.5, float(t.max() - t.min()) / _MAX_BINS)
        bins = np.arange(float(t.min()), float(t.max()), width)  # full bins only
        if bins.size >= 2:
            counts, edges = np.histogram(t, bins)
            ax1.step(edges[:-1], counts / width, where="post", color="tab:blue",
                     label=f"frames received ({width:.3g} s bins)")
    if d.diag_health is not None:
        ax1.plot(d.diag_health.t_s, d.diag_health.col("fps"), "o-", ms=3, color="tab:orange",
                 label="daemon fps")
    if (fi is None or len(fi) < 2) and d.diag_health is None:
        missing.append("frame rate: no /camera/frame_info or /diagnostics")
        _missing(ax1, missing[-1])
    else:
        ax1.set_ylabel("frames/s")
        ax1.legend(loc="best", fontsize=7)
        ax1.grid(alpha=0.3)
    drew = False
    for name, vals in d.drops.items():
        if d.diag_health is not None and np.nanmax(np.nan_to_num(vals)) > 0:
            ax2.step(d.diag_health.t_s, vals, where="post", label=name)
            drew = True
    if fi is not None and len(fi) >= 2:
        seq = fi.col("seq")
        gaps = np.concatenate([[0.0], np.cumsum(np.clip(np.diff(seq) - 1, 0, None))])
        ax2.step(fi.t_s, gaps, where="post", color="k", lw=0.8, label="sequence gaps (frames)")
        drew = True
    if drew:
        ax2.set_ylabel("drops (cumulative)")
        ax2.legend(loc="best", fontsize=7)
        ax2.grid(alpha=0.3)
    else:
        if d.diag_health is None and fi is None:
            missing.append("drops: no /diagnostics or /camera/frame_info")
        _missing(ax2, missing[-1] if missing and "drops" in missing[-1] else "no drops")
    lat = d.diag_frame
    if lat is not None or d.diag_health is not None:
        if lat is not None:
            ax3.plot(lat.t_s, lat.col("frame_to_can_latency_ms"), ".", ms=2, color="tab:red",
                     label="frame -> CAN, per frame")
        if d.diag_health is not None:
            ax3.plot(d.diag_health.t_s, d.diag_health.col("frame_to_can_latency_ms"), "-",
                     color="k", lw=1, label="p99 over the window")
        ax3.set_ylabel("latency [ms]")
        ax3.legend(loc="best", fontsize=7)
        ax3.grid(alpha=0.3)
    else:
        missing.append("latency: no /diagnostics")
        _missing(ax3, missing[-1])
    ax3.set_xlabel("time [s]")
    ax1.set_title(title, fontsize=10)
    _save(fig, out)
    return FigureResult(out.name, title, tuple(missing))


# -- page ---------------------------------------------------------------------------------
def _summary(d: ReportData, lag: PhaseLag | None) -> dict[str, str]:
    out: dict[str, str] = {"recording": str(d.path)}
    if d.slip is not None and len(d.slip):
        v = _valid(d.slip)
        out["camera samples"] = f"{len(d.slip)} ({100 * v.mean():.1f} % valid)"
        out["duration"] = f"{float(d.slip.t_s.max() - d.slip.t_s.min()):.2f} s"
    if d.reference is not None:
        out["traditional samples"] = (f"{len(d.reference)} "
                                      f"({100 * _valid(d.reference).mean():.1f} % valid)")
    if lag is None:
        out["phase lag"] = "not estimated (needs both slip signals, overlapping)"
    else:
        out["phase lag"] = (f"{1e3 * lag.lag_s:+.1f} ms (traditional after camera; "
                            f"r = {lag.peak_r:.2f}, {lag.n} points)"
                            + ("" if lag.reliable else f" UNRELIABLE: {lag.note}"))
    out["topics"] = ", ".join(f"{t} ({n})" for t, n in sorted(d.topics.items()))
    for note in d.notes:
        out.setdefault("notes", "")
        out["notes"] = (out["notes"] + "; " if out["notes"] else "") + note
    return out


def _write_index(out_dir: Path, figures: Sequence[FigureResult],
                 summary: dict[str, str]) -> Path:
    e = html.escape
    rows = "\n".join(f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in summary.items())
    parts = []
    for f in figures:
        miss = "".join(f"<li>missing: {e(m)}</li>" for m in f.missing)
        cap = f"<p>{e(f.caption)}</p>" if f.caption else ""
        parts.append(f'<section><h2>{e(f.title)}</h2>{cap}<ul class="missing">{miss}</ul>'
                     f'<img src="{e(f.file)}" alt="{e(f.title)}"></section>')
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>rigd report: {e(summary["recording"])}</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:1em auto}}
img{{max-width:100%}} th{{text-align:left;padding-right:1em}} .missing{{color:#a33}}</style>
</head><body>
<h1>rigd report</h1>
<table>
{rows}
</table>
{"".join(parts)}
</body></html>
"""
    index = out_dir / "index.html"
    index.write_text(page, encoding="utf-8")
    return index


def estimate_lag(d: ReportData) -> PhaseLag | None:
    cam, ref = _camera_slip(d), _reference_slip(d)
    if cam is None or ref is None:
        return None
    return phase_lag(cam[0], cam[1], ref[0], ref[1])


def make_report(path: Path, out_dir: Path) -> ReportResult:
    """Every figure in `FIGURES` and index.html into `out_dir` (created)."""
    data = load(path)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{out_dir}: cannot create the report directory: {err}") from err
    lag = estimate_lag(data)
    figures = (
        fig_slip(data, out_dir / "slip.png", lag),
        fig_radius_speed(data, out_dir / "radius_speed.png"),
        fig_tyre_speed(data, out_dir / "tyre_speed.png"),
        fig_force_slip(data, out_dir / "force_slip.png"),
        fig_frame(data, out_dir / "frame.png"),
        fig_health(data, out_dir / "health.png"),
    )
    summary = _summary(data, lag)
    index = _write_index(out_dir, figures, summary)
    return ReportResult(out_dir, index, figures, lag, summary)

"""Figures for `rigd analyze --plot`: slip and contact height over time, and Figure 3."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only, never a window

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt

from rigd.measure.clustering import Label
from rigd.measure.estimator import PairDebug
from rigd.measure.types import SlipSample

CLASS_COLOURS = {Label.TYRE: "tab:red", Label.ROAD: "tab:blue", Label.OUTLIER: "tab:green"}


def plot_analysis(samples: Sequence[SlipSample], out: Path, *, pair: PairDebug | None = None,
                  image: npt.NDArray[np.uint8] | None = None,
                  truth_t_s: Sequence[float] | None = None,
                  truth_slip: Sequence[float] | None = None) -> Path:
    """Slip and contact row over time (valid samples solid, invalid marked), plus Figure 3."""
    t = np.array([s.t_s for s in samples])
    slip = np.array([s.slip for s in samples])
    valid = np.array([s.valid for s in samples], bool)
    contact = np.array([s.contact_y_px for s in samples])
    ncols = 2 if pair is not None and image is not None else 1
    fig = plt.figure(figsize=(7 * ncols, 6.5), dpi=110)
    ax1 = fig.add_subplot(2, ncols, 1)
    if truth_t_s is not None and truth_slip is not None:
        ax1.plot(truth_t_s, 100 * np.asarray(truth_slip), color="0.6", lw=2, label="truth")
    ax1.plot(t[valid], 100 * slip[valid], ".", ms=3, color="tab:red", label="camera (valid)")
    if (~valid).any():
        y_inv = np.where(np.isfinite(slip[~valid]), 100 * slip[~valid], 0.0)
        ax1.plot(t[~valid], y_inv, "x", ms=3, color="0.3", label="not valid")
    ax1.set_ylabel("slip ratio [%]")
    ax1.set_title("Slip ratio (SAE: braking negative)")
    ax1.grid(alpha=0.3)
    ax1.legend(loc="best", fontsize=8)
    ax2 = fig.add_subplot(2, ncols, 1 + ncols, sharex=ax1)
    ax2.plot(t, contact, color="tab:purple")
    ax2.invert_yaxis()  # image rows grow downwards; up on the plot is up in the image
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("contact row R_y [px]")
    ax2.set_title("Contact point height (rolling-radius signal)")
    ax2.grid(alpha=0.3)
    if ncols == 2 and pair is not None and image is not None:
        ax3 = fig.add_subplot(1, 2, 2)
        draw_figure3(ax3, image, pair)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def draw_figure3(ax: plt.Axes, image: npt.NDArray[np.uint8], pair: PairDebug) -> None:
    """Keypoints coloured by class with their motion, the contact line and the windows."""
    ax.imshow(image, cmap="gray", vmin=0, vmax=255)
    m = pair.matches
    for label, colour in CLASS_COLOURS.items():
        sel = pair.labels == label
        if not sel.any():
            continue
        ax.plot(m.p1[sel, 0], m.p1[sel, 1], ".", ms=4, color=colour,
                label=f"{label.name.lower()} ({int(sel.sum())})")
        for (x0, y0), (x1, y1) in zip(m.p0[sel], m.p1[sel], strict=True):
            ax.plot([x0, x1], [y0, y1], "-", lw=0.6, color=colour, alpha=0.7)
    w = image.shape[1]
    ax.axhline(pair.contact_y_px, color="red", lw=1.2, label="contact R_y")
    for (y0, y1), style, name in ((pair.window_rows_px, "--", "window"),
                                  (pair.road_rows_px, ":", "road region")):
        ax.plot([0, w, w, 0, 0], [y0, y0, y1, y1, y0], style, color="yellow", lw=1, label=name)
    ax.set_title(f"Frames {pair.frame0} -> {pair.frame1}: tyre red, road blue, outliers green")
    ax.legend(loc="lower right", fontsize=7)
    ax.set_axis_off()

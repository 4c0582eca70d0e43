"""The `--view [FILE.rrd]` option shared by `rigd run` and `rigd replay` (and analyze)."""

from __future__ import annotations

import argparse
import dataclasses
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rigd.config import Config


def add_view_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--view", nargs="?", const="", default=None, metavar="FILE.rrd",
                   help="live view with rerun: save to FILE.rrd, or with no FILE serve for "
                   "a viewer (rerun gRPC, port 9876); overrides [view]")


def apply_view_option(cfg: Config, option: str | None) -> Config:
    """`--view` -> serve, `--view FILE.rrd` -> save to FILE; None leaves [view] as it is."""
    if option is None:
        return cfg
    mode = "save" if option else "serve"
    view = dataclasses.replace(cfg.view, mode=mode, file=option or cfg.view.file)
    return dataclasses.replace(cfg, view=view)

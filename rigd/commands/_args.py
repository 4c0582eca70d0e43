"""argparse types for numbers with a range: a bad value is a usage error (exit 2) naming
the option and the range, not a traceback or a run that measures nothing."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def number(lo: float, hi: float, *, integer: bool = False, lo_open: bool = False
           ) -> Callable[[str], float]:
    """A type for `add_argument`: a finite number in [lo, hi] (`lo_open`: (lo, hi])."""
    left = "(" if lo_open else "["
    kind = "an integer" if integer else "a number"

    def parse(text: str) -> float:
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
        if not (math.isfinite(value) and (value > lo if lo_open else value >= lo)
                and value <= hi):
            raise argparse.ArgumentTypeError(f"{text} is not {kind} in {left}{lo:.10g}, {hi:.10g}]")
        return value

    parse.__name__ = "integer" if integer else "number"  # argparse names it in errors
    return parse


#: seconds a run lasts: more than 0, up to a year
DURATION_S = number(0.0, 365 * 86400.0, lo_open=True)
#: frames per second of a camera or a file: more than 0, up to 10 kHz
FPS = number(0.0, 10_000.0, lo_open=True)


def count(lo: int = 1, hi: int = 1_000_000) -> Callable[[str], float]:
    """A type for `add_argument`: an integer in [lo, hi]."""
    return number(lo, hi, integer=True)

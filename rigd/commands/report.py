"""`rigd report REC.mcap -o DIR`: the paper's figures and one HTML page from a recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

NAME = "report"
HELP = "figures (slip camera vs eq. 1, radius, speeds, Fx-slip, Figure 3, health) + HTML"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, metavar="REC.mcap", help="a rigd recording")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DIR",
                   help="directory for the PNG figures and index.html")


def run(args: argparse.Namespace) -> int:
    from rigd.errors import RigdError
    from rigd.report import make_report

    try:
        result = make_report(args.recording, args.output)
    except RigdError as err:
        print(f"rigd report: {err}", file=sys.stderr)
        return 2
    for key in ("camera samples", "traditional samples", "phase lag", "notes"):
        if key in result.summary:
            print(f"{key}: {result.summary[key]}")
    for fig in result.figures:
        for what in fig.missing:
            print(f"{fig.file}: missing {what}")
    print(f"wrote {len(result.figures)} figures and {result.index}")
    return 0

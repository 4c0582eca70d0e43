"""`rigd recover IN.mcap [-o OUT.mcap]`: make a crashed recording a finished one."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rigd.errors import InputError

NAME = "recover"
HELP = "rewrite a crashed (unfinished) MCAP recording into a finished, indexed file"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, metavar="IN.mcap", help="the recording to salvage")
    parser.add_argument("-o", "--output", type=Path, metavar="OUT.mcap", default=None,
                        help="where to write (default: IN.recovered.mcap beside the input)")
    parser.add_argument("-f", "--force", action="store_true",
                        help="overwrite OUT.mcap if it exists")
    parser.add_argument("--compression", choices=["none", "lz4"], default="none",
                        help="chunk compression of the output (default: none)")


def run(args: argparse.Namespace) -> int:
    from rigd.record.recover import default_output, recover

    src: Path = args.input
    dst: Path = args.output if args.output is not None else default_output(src)
    if dst.exists() and not args.force:
        print(f"rigd recover: {dst}: exists; use --force to overwrite", file=sys.stderr)
        return 2
    try:
        report = recover(src, dst, compression=args.compression)
    except InputError as err:
        print(f"rigd recover: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"rigd recover: {dst}: cannot write: {err}", file=sys.stderr)
        return 2
    for line in report.lines():
        print(line)
    return 0

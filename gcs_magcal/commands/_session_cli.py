"""What ``calibrate``, ``demo`` and ``replay`` share: options, views, and how results are printed.

With ``--json`` the report is the only thing on stdout (the screen and every message go to
stderr); without it everything a pilot reads goes to stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping
from typing import IO, Any


def compass_choice(text: str) -> frozenset[int] | None:
    """``all`` → None (every compass), ``0``/``1``/``2`` or a list ``0,2`` → those stream indices."""
    if text.strip().lower() == "all":
        return None
    try:
        chosen = frozenset(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'all' or a compass number (0, 1, 2)") from None
    if not chosen or min(chosen) < 0 or max(chosen) > 3:
        raise argparse.ArgumentTypeError(f"{text!r}: compass numbers are 0 to 3")
    return chosen


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be greater than 0")
    return value


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the JSON report on stdout (nothing else)")
    parser.add_argument("--rerun", action="store_true", help="show the samples and the fit in a rerun 3D viewer")
    parser.add_argument("--rerun-save", metavar="FILE.rrd", help="save the rerun recording to FILE instead")


def add_gate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--compass", type=compass_choice, default=None, metavar="all|0|1|2",
                        help="which compasses to calibrate (default: all)")
    parser.add_argument("--force", action="store_true",
                        help="accept fits the safety gate refuses (warnings are still shown)")


def human_stream(args: argparse.Namespace) -> IO[str]:
    return sys.stderr if args.json else sys.stdout


def terminal_views(args: argparse.Namespace) -> list[Any]:
    from rich.console import Console

    from gcs_magcal.ui.terminal import TerminalView

    return [TerminalView(Console(file=human_stream(args)))]


def emit(args: argparse.Namespace, report: Mapping[str, Any], human: str | None = None) -> None:
    """The report on stdout: JSON with ``--json``, else the human text (a closed pipe is not an error)."""
    try:
        if args.json:
            json.dump(report, sys.stdout, indent=2)
            sys.stdout.write("\n")
            sys.stdout.flush()
        elif human:
            print(human, flush=True)
    except BrokenPipeError:  # `… | head`: the reader has gone; nothing left to say
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - replaces the closed stdout for the exit flush

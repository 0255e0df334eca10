"""What ``calibrate``, ``demo`` and ``replay`` share: options, views, and how results are printed.

With ``--json`` the report is the only thing on stdout (the screen and every message go to
stderr); without it everything a pilot reads goes to stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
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


def add_heavy_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--heavy", action="store_true",
                        help="a vehicle that cannot be turned over: yaw and tilt only; the fit decides what "
                             "the samples determine and keeps the rest from the current calibration")
    parser.add_argument("--max-tilt", type=positive_float, default=30.0, metavar="DEG",
                        help="with --heavy: the most the vehicle can be tilted from level (default 30°)")


def session_config(args: argparse.Namespace) -> Any:
    """The session settings the command line chose (compasses, --force, --heavy/--max-tilt)."""
    from gcs_magcal.session.machine import SessionConfig

    return SessionConfig(compasses=getattr(args, "compass", None), force=getattr(args, "force", False),
                         heavy=args.heavy, max_tilt_deg=args.max_tilt)


def add_signing_argument(parser: argparse.ArgumentParser, when: str = "") -> None:
    parser.add_argument("--signing-key", type=Path, metavar="FILE",
                        help=f"{when}sign MAVLink 2 with this key (32 raw bytes or 64 hex digits, the vehicle's "
                             f"key); unsigned frames from the vehicle are then ignored")


def signing_key(args: argparse.Namespace) -> bytes | None:
    """The ``--signing-key`` file's key, read and checked before anything else is done."""
    if getattr(args, "signing_key", None) is None:
        return None
    from gcs_magcal.errors import InputError
    from gcs_magcal.link.mavlink import load_signing_key

    if getattr(args, "backend", "pymavlink") == "mavsdk":
        raise InputError("--signing-key works only with the pymavlink backend",
                         hint="drop --backend mavsdk to sign the link")
    return load_signing_key(args.signing_key)


def add_export_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--export-param", type=Path, metavar="FILE.param",
                        help="also write the accepted calibration as a Mission Planner / MAVProxy .param file")
    parser.add_argument("--export-qgc", type=Path, metavar="FILE.params",
                        help="also write the accepted calibration as a QGroundControl .params file")


def export_paths(args: argparse.Namespace) -> tuple[Path | None, Path | None]:
    """``(--export-param, --export-qgc)``, each checked to be writable before the session starts."""
    from gcs_magcal.session.store import check_export_path

    param = None if args.export_param is None else check_export_path(args.export_param)
    qgc = None if args.export_qgc is None else check_export_path(args.export_qgc)
    return param, qgc


def human_stream(args: argparse.Namespace) -> IO[str]:
    return sys.stderr if args.json else sys.stdout


def collection_views(args: argparse.Namespace) -> list[Any]:
    """The views that watch a live session's collection: the terminal, and rerun's 3-D view with
    ``--rerun`` or ``--rerun-save FILE`` (the session only publishes its status; it knows none of
    them). The views that follow the whole session are :func:`session_views`'s."""
    from rich.console import Console

    from gcs_magcal.ui.terminal import TerminalView

    views: list[Any] = [TerminalView(Console(file=human_stream(args)))]
    if args.rerun or args.rerun_save is not None:
        from gcs_magcal.ui.rerun_view import RerunView

        rerun = RerunView(Path(args.rerun_save) if args.rerun_save else None)
        print(rerun.message, file=human_stream(args), flush=True)
        views.append(rerun)
    return views


def _web_bind(text: str) -> Any:
    from gcs_magcal.web.bind import parse_bind

    return parse_bind(text)


def add_web_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--web", nargs="?", const="127.0.0.1:8765", type=_web_bind, metavar="HOST:PORT",
                        help="serve the coach as a live page for a phone (default 127.0.0.1:8765; a LAN address "
                             "such as 0.0.0.0:8765 prints a link with a token and a QR code; docs/coach.md)")
    parser.add_argument("--speak", action="store_true",
                        help="say the instructions aloud on this computer (espeak-ng, where installed)")


@contextlib.contextmanager
def session_views(args: argparse.Namespace) -> Iterator[tuple[list[Any], threading.Event | None]]:
    """The views that follow the whole session (``--web``'s page, ``--speak``), running for the
    ``with`` block, and the event a page sets to stop collecting early."""
    views: list[Any] = []
    stop_request = threading.Event() if getattr(args, "web", None) is not None else None
    with contextlib.ExitStack() as stack:
        if getattr(args, "web", None) is not None:
            from gcs_magcal.web.view import WebView

            views.append(stack.enter_context(WebView(args.web, out=human_stream(args), stop_request=stop_request)))
        if getattr(args, "speak", False):
            from gcs_magcal.web.speaker import SpeakerView

            views.append(stack.enter_context(SpeakerView(out=human_stream(args))))
        yield views, stop_request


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

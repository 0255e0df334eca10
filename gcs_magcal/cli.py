"""The ``gcs-magcal`` command line: argument wiring only.

Each command lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
this file only maps names to modules (which keep heavy imports inside ``run``) and turns
:class:`~gcs_magcal.errors.GcsMagcalError` into one sentence and an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

from gcs_magcal import __version__
from gcs_magcal.errors import ExitCode, GcsMagcalError

#: command name -> (module implementing it, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("gcs_magcal.commands.demo", "calibrate a simulated vehicle end to end, unattended"),
    "calibrate": ("gcs_magcal.commands.calibrate", "calibrate a connected vehicle's compasses"),
    "replay": ("gcs_magcal.commands.replay", "calibrate offline from a tlog or DataFlash log"),
    "sim": ("gcs_magcal.sim.command", "run the simulated vehicle (ArduPilot or PX4)"),
    "restore": ("gcs_magcal.commands.restore", "write a parameter backup back to a vehicle"),
    "fit": ("gcs_magcal.commands.fit", "fit a CSV of raw magnetometer samples (µT)"),
}


def _available_commands() -> dict[str, tuple[str, str]]:
    """Commands whose module is importable (lets the tool grow one command at a time)."""
    found = {}
    for name, (module, help_text) in COMMANDS.items():
        try:
            present = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            present = False
        if present:
            found[name] = (module, help_text)
    return found


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gcs-magcal",
        description="Calibrate a drone's magnetometers over MAVLink (ArduPilot and PX4).",
    )
    parser.add_argument("--version", action="version", version=f"gcs-magcal {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in _available_commands().items():
        cmd = sub.add_parser(name, help=help_text, description=help_text)
        cmd.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                         help="show tracebacks on errors")
        cmd.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(cmd)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return ExitCode.USAGE
    try:
        return int(importlib.import_module(args._module).run(args))
    except GcsMagcalError as err:
        if args.debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        if err.hint:
            print(f"  try: {err.hint}", file=sys.stderr)
        return int(err.exit_code)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return int(ExitCode.INTERRUPTED)


if __name__ == "__main__":
    sys.exit(main())

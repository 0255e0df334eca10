"""The ``gcs-magcal`` command line: argument wiring only.

Each command lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
this file only maps names to modules (imported only for the command being run; they keep heavy
imports inside ``run``) and turns :class:`~gcs_magcal.errors.GcsMagcalError` into one sentence
and an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable, Sequence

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


def command_in(argv: Sequence[str]) -> str | None:
    """The command named on the command line (the first word that is not an option), if any.

    Top-level options take no value, so the first non-option word is the command.
    """
    for word in argv:
        if word == "--":
            return None
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def build_parser(commands: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser; only the modules of ``commands`` (None: every one) are imported.

    ``gcs-magcal --help`` and ``--version`` need no command module at all, and ``gcs-magcal
    demo …`` imports only the demo's: a command module's import can pull in numpy, pymavlink
    or the simulator, which would make every invocation slow to start.
    """
    parser = argparse.ArgumentParser(
        prog="gcs-magcal",
        description="Calibrate a drone's magnetometers over MAVLink (ArduPilot and PX4).",
    )
    parser.add_argument("--version", action="version", version=f"gcs-magcal {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = set(COMMANDS) if commands is None else set(commands)
    for name, (module, help_text) in COMMANDS.items():
        cmd = sub.add_parser(name, help=help_text, description=help_text)
        cmd.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                         help="show tracebacks on errors")
        cmd.set_defaults(_module=module)
        if name in wanted:
            importlib.import_module(module).add_arguments(cmd)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = command_in(argv)
    parser = build_parser([command] if command else [])
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return ExitCode.USAGE
    try:
        return int(importlib.import_module(args._module).run(args))
    except GcsMagcalError as err:
        if args.debug:
            raise
        from gcs_magcal.report import fit_width

        print(fit_width(f"error: {err}" + (f"\n  try: {err.hint}" if err.hint else "")), file=sys.stderr)
        return int(err.exit_code)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return int(ExitCode.INTERRUPTED)


if __name__ == "__main__":
    sys.exit(main())

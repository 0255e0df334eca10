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
from dataclasses import dataclass

from gcs_magcal import __version__
from gcs_magcal.errors import ExitCode, GcsMagcalError


@dataclass(frozen=True)
class Command:
    """A command: the module implementing it, what it does (one line), and typical invocations
    (the first is the example of ``gcs-magcal --help``; all end the command's own ``--help``)."""

    module: str
    summary: str
    examples: tuple[tuple[str, str], ...]  # (command line, what it is for)


COMMANDS: dict[str, Command] = {
    "demo": Command("gcs_magcal.commands.demo", "a whole simulated session", (
        ("gcs-magcal demo", "ArduPilot, three compasses, unattended"),
        ("gcs-magcal demo --autopilot px4 --seed 3", "PX4, another vehicle"),
        ("gcs-magcal demo --web --speak", "the coach on a page (127.0.0.1:8765), spoken"))),
    "calibrate": Command("gcs_magcal.commands.calibrate", "calibrate a vehicle", (
        ("gcs-magcal calibrate /dev/ttyACM0", "USB cable"),
        ("gcs-magcal calibrate /dev/ttyUSB0 --baud 57600", "telemetry radio"),
        ("gcs-magcal calibrate udpin:0.0.0.0:14550 --web 0.0.0.0:8765", "UDP; the coach on a phone (QR code)"))),
    "replay": Command("gcs_magcal.commands.replay", "calibrate from a log file", (
        ("gcs-magcal replay flight.tlog", "judge a recorded session"),
        ("gcs-magcal replay 00000042.BIN --export-param cal.param", "a DataFlash log, to a file"),
        ("gcs-magcal replay flight.tlog --upload /dev/ttyACM0", "apply the result"))),
    "restore": Command("gcs_magcal.commands.restore", "write a backup back", (
        ("gcs-magcal restore URL BACKUP.param", "shows the change, asks"),
        ("gcs-magcal restore /dev/ttyACM0 cal.params --yes", "any .param / .params file"))),
    "sim": Command("gcs_magcal.sim.command", "run the simulated vehicle", (
        ("gcs-magcal sim --autopilot px4", "listens on tcp:127.0.0.1:5760"),
        ("gcs-magcal sim --out udp:127.0.0.1:14550 --motion tumble", "sends to a GCS, like SITL"),
        ("gcs-magcal sim --serial", "a /dev/pts serial port"))),
    "fit": Command("gcs_magcal.commands.fit", "fit a CSV of raw samples", (
        ("gcs-magcal fit samples.csv", "unit from the header (x_gauss …)"),
        ("gcs-magcal fit raw.csv --lsb-per-gauss 1090", "raw sensor counts"),
        ("gcs-magcal fit log.csv --columns mx,my,mz --unit mG", "name the columns and unit"))),
    "fleet": Command("gcs_magcal.commands.fleet", "compass health of a fleet", (
        ("gcs-magcal fleet ingest logs/", "every new log, one worker a core"),
        ("gcs-magcal fleet report --html fleet.html", "verdicts, and a page of trends"),
        ("gcs-magcal fleet ingest /mnt/logs --scheduler tcp://head:8786", "on a Dask cluster"))),
}


def command_list() -> str:
    """The commands of ``gcs-magcal --help``, one line each with an example (≤ 80 columns)."""
    return "\n".join(f"    {name:<10} {c.summary:<26} {c.examples[0][0]}" for name, c in COMMANDS.items())


def examples_epilog(command: Command) -> str:
    """The typical invocations that end a command's ``--help``, each under what it is for."""
    return "examples:\n" + "\n".join(f"  # {why}\n  {line}" for line, why in command.examples)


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
        usage="gcs-magcal [--version] [--debug] COMMAND [options]",
        description="Calibrate a drone's magnetometers over MAVLink (ArduPilot and PX4).\n\n"
                    "commands (each takes --help, and --json for a machine-readable report):\n"
                    + command_list(),
        epilog="The user guide: README.md, and one page per topic in docs/.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"gcs-magcal {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", help=argparse.SUPPRESS, prog="gcs-magcal")
    wanted = set(COMMANDS) if commands is None else set(commands)
    for name, command in COMMANDS.items():
        cmd = sub.add_parser(name, description=command.summary, epilog=examples_epilog(command),
                             formatter_class=argparse.RawDescriptionHelpFormatter)
        cmd.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                         help="show tracebacks on errors")
        cmd.set_defaults(_module=command.module)
        if name in wanted:
            importlib.import_module(command.module).add_arguments(cmd)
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

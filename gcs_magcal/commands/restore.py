"""``gcs-magcal restore URL BACKUP.param``: put a parameter backup back on a vehicle.

Uses the upload's verified protocol (:mod:`gcs_magcal.upload.writer`): the vehicle's present
values are backed up first, every write is confirmed by its echo and read back, and a failed
restore is rolled back with an exact per-parameter state. A successful restore clears the
"interrupted upload" journal of that backup. An armed vehicle is refused before the question
is asked (:mod:`gcs_magcal.upload.armed`; the writer checks again right before its backup).
Exit codes: 0 restored (or nothing to do), 1 declined, 2 no confirmation possible, 3 link,
4 unreadable file or a parameter the vehicle does not have, 5 write failed or vehicle armed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from gcs_magcal.commands._session_cli import add_signing_argument, signing_key
from gcs_magcal.errors import ExitCode, GcsMagcalError, InputError


class ConfirmationError(GcsMagcalError):
    """No one can answer the yes/no question."""

    exit_code = ExitCode.USAGE


class UnknownParameterError(InputError):
    """The backup names parameters the vehicle does not report."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", help="vehicle connection, e.g. tcp:127.0.0.1:5760, udpin:0.0.0.0:14550, /dev/ttyACM0")
    parser.add_argument("backup", type=Path, help="a .param backup written by gcs-magcal (or any .param/.params)")
    parser.add_argument("--baud", type=int, default=None, help="serial baud rate")
    add_signing_argument(parser)
    parser.add_argument("--yes", action="store_true", help="write without asking")
    parser.add_argument("--backup-dir", type=Path, default=None,
                        help="where to save the values the restore replaces (default: the backup directory)")
    parser.add_argument("--json", action="store_true", help="print a machine-readable report on stdout")


def run(args: argparse.Namespace) -> int:
    from gcs_magcal.link import open_link
    from gcs_magcal.logs.param_file import read_param_file
    from gcs_magcal.report import fit_width
    from gcs_magcal.upload.armed import refuse_if_armed
    from gcs_magcal.upload.journal import clear_for_backup
    from gcs_magcal.upload.plan import plan_from_values
    from gcs_magcal.upload.writer import WriteTiming, read_all, restore_values

    key = signing_key(args)
    values = read_param_file(args.backup)
    stream = sys.stderr if args.json else sys.stdout

    def say(text: str) -> None:
        print(fit_width(text), file=stream)

    link = open_link(args.url, args.baud, signing_key=key)
    try:
        current = read_all(link, values, time.monotonic() + 5.0, WriteTiming())
        plan = plan_from_values(link.autopilot, values, current,
                                {n: link.params.param_type(n) or 9 for n in values})  # 9: REAL32
        missing = [n for n, v in current.items() if v is None]
        if missing:
            raise UnknownParameterError(
                f"the vehicle did not report {', '.join(missing)}, so {args.backup} cannot be restored as a "
                f"whole; nothing was written",
                hint="check that the backup is for this vehicle and firmware, or remove those lines")
        say(f"restore {args.backup} to the {link.autopilot} vehicle (system {link.target_system}):")
        say(plan.format_table())
        if not any(c.changed for c in plan.changes):
            say("the vehicle already holds every value of the backup; nothing to write")
            clear_for_backup(args.backup)
            _print_json(args, {"restored": True, "written": 0})
            return int(ExitCode.OK)
        refuse_if_armed(link)
        if not args.yes and not _confirm(f"write {sum(c.changed for c in plan.changes)} values to the vehicle?"):
            say("nothing was written")
            _print_json(args, {"restored": False, "declined": True})
            return int(ExitCode.REFUSED)
        report = restore_values(link, values, backup_dir=args.backup_dir, url=args.url, progress=say)
    finally:
        link.close()
    say(report.summary())
    if report.ok:
        clear_for_backup(args.backup)
    else:
        say(report.state_table())
    _print_json(args, {"restored": report.ok, **report.to_dict()})
    return int(ExitCode.OK if report.ok else ExitCode.UPLOAD)


def _confirm(question: str) -> bool:
    if not sys.stdin.isatty():
        raise ConfirmationError("cannot ask for confirmation: standard input is not a terminal",
                                hint="add --yes to write without asking")
    return input(f"{question} [y/N] ").strip().lower() in ("y", "yes")


def _print_json(args: argparse.Namespace, data: dict) -> None:
    if args.json:
        print(json.dumps(data, indent=1))

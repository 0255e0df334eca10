"""``gcs-magcal fleet ingest PATH...`` and ``gcs-magcal fleet report``: compass health of a fleet.

``ingest`` walks folders of tlogs and DataFlash logs, analyses every log it has not seen (by
content hash) on Dask workers (a local cluster, one worker process per core, or
``--scheduler tcp://HOST:8786``) and keeps one row per log and compass in a DuckDB file.
``report`` reads that file: per vehicle and compass a verdict (ok, recalibrate, inspect) with
the reasons in words, the changes found in the offset history, as a table, ``--json`` or one
self-contained ``--html`` page. See docs/fleet.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from gcs_magcal.fleet.store import DEFAULT_DB

    sub = parser.add_subparsers(dest="fleet_command", metavar="ingest|report", required=True)
    ingest = sub.add_parser("ingest", help="analyse every new log under the paths into the database",
                            description="analyse every new log under the paths into the database")
    ingest.add_argument("paths", nargs="+", metavar="PATH", type=Path, help="folders (walked recursively) or logs")
    ingest.add_argument("--db", type=Path, default=DEFAULT_DB, metavar="FILE.duckdb",
                        help=f"the fleet database (default: ./{DEFAULT_DB})")
    where = ingest.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: one per core)")
    where.add_argument("--scheduler", metavar="tcp://HOST:8786",
                       help="an existing Dask cluster; its workers must see the logs at the same paths")
    ingest.add_argument("--time-limit", type=float, default=None, metavar="S",
                        help="seconds one log may take before it is stopped and recorded (default: 300)")
    ingest.add_argument("--json", action="store_true", help="print the run's summary as JSON on stdout")
    report = sub.add_parser("report", help="verdicts per vehicle and compass",
                            description="verdicts per vehicle and compass, with the changes found")
    report.add_argument("--db", type=Path, default=DEFAULT_DB, metavar="FILE.duckdb",
                        help=f"the fleet database (default: ./{DEFAULT_DB})")
    report.add_argument("--html", type=Path, metavar="FILE.html", help="also write one self-contained page")
    report.add_argument("--json", action="store_true", help="print the report as JSON on stdout (nothing else)")


def run(args: argparse.Namespace) -> int:
    from gcs_magcal.errors import ExitCode

    if args.fleet_command == "ingest" and args.workers is not None and args.workers < 1:
        from gcs_magcal.errors import InputError

        raise InputError(f"--workers must be at least 1, not {args.workers}", hint="leave it out: one per core")
    code = _ingest(args) if args.fleet_command == "ingest" else _report(args)
    return int(ExitCode.OK) if code == 0 else code


def _ingest(args: argparse.Namespace) -> int:
    from gcs_magcal.commands._session_cli import emit
    from gcs_magcal.fleet.ingest import DEFAULT_TIME_LIMIT_S, ingest, terminal_progress
    from gcs_magcal.report import fit_width

    summary = ingest(args.paths, args.db, workers=args.workers, scheduler=args.scheduler,
                     time_limit_s=args.time_limit or DEFAULT_TIME_LIMIT_S, progress=terminal_progress())
    lines = [f"{summary.found} logs found, {summary.ingested} analysed, {summary.skipped} already in "
             f"{args.db}, {summary.failed} failed ({summary.seconds:.1f} s, {summary.workers} workers)"]
    lines += [f"  {f['status']}: {f['path']}: {f['error']}" for f in summary.failures[:20]]
    out = sys.stderr if args.json else sys.stdout
    if args.json:
        print(fit_width(lines[0]), file=out)
    emit(args, summary.to_json(), "\n".join(fit_width(line) for line in lines))
    return 0


def _report(args: argparse.Namespace) -> int:
    from gcs_magcal.commands._session_cli import emit
    from gcs_magcal.fleet.report import build, html_page, table_lines
    from gcs_magcal.fleet.store import Store

    with Store(args.db, read_only=True) as store:
        report = build(store)
    if args.html is not None:
        args.html.write_text(html_page(report), encoding="utf-8")
    emit(args, report, "\n".join(table_lines(report)) + (f"\npage written to {args.html}" if args.html else ""))
    return 0

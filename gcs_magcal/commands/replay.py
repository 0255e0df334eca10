"""``gcs-magcal replay FILE``: calibrate offline from a recording, with the same report.

FILE is a tlog (this tool's sessions, Mission Planner, QGroundControl, MAVProxy) or an
ArduPilot DataFlash ``.bin`` log. The calibration in force at each sample (PARAM_VALUE / PARM
rows in the recording) is un-applied, the samples go through the session's own acceptance,
coverage, fit and gate, and the report is the one ``calibrate`` prints. ``--upload URL`` then
sends the result to a vehicle: its parameters are read, the gate and the plan are redone for
it (a compass with another device id is refused), and the same verified write and check follow.
``--export-param`` / ``--export-qgc`` write the accepted plan as Mission Planner / QGroundControl
parameter files: the recording's plan, or with ``--upload`` the plan made for that vehicle.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gcs_magcal.commands._session_cli import (
    add_export_arguments,
    add_gate_arguments,
    add_heavy_arguments,
    add_signing_argument,
    emit,
    export_paths,
    human_stream,
    session_config,
    signing_key,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", type=Path, help="a .tlog or an ArduPilot DataFlash .bin log")
    parser.add_argument("--json", action="store_true", help="print the JSON report on stdout (nothing else)")
    add_gate_arguments(parser)
    parser.add_argument("--upload", metavar="URL", help="write the accepted calibration to the vehicle at URL")
    parser.add_argument("--baud", type=int, help="serial baud rate for --upload")
    add_signing_argument(parser, "with --upload: ")
    parser.add_argument("--yes", action="store_true", help="with --upload: write without asking")
    add_heavy_arguments(parser)
    add_export_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from gcs_magcal.errors import ExitCode
    from gcs_magcal.replay import replay
    from gcs_magcal.report import build_report, fit_width, format_report
    from gcs_magcal.session.machine import State
    from gcs_magcal.session.runner import LiveOptions, SessionRunner, say_exported
    from gcs_magcal.session.store import export_plan

    out = human_stream(args)
    key = signing_key(args) if args.upload is not None else None
    export_param, export_qgc = export_paths(args)
    config = session_config(args)

    def progress(n: int) -> None:
        if n and out.isatty():
            print(f"\rreading {args.file.name}: {n} events …", end="", file=out, flush=True)

    session, recording = replay(args.file, config=config, progress=progress)
    if out.isatty():
        print("\r", end="", file=out)
    extra = {"source": str(recording.path), "format": recording.kind}
    if session.state is not State.REVIEW:
        failure = session.failure
        why = failure.reason if failure else "the recording could not be calibrated"
        print(fit_width(f"error: {why}"), file=sys.stderr)
        if failure is not None and failure.hint:
            print(fit_width(f"  try: {failure.hint}"), file=sys.stderr)
        return int(failure.exit_code) if failure and failure.exit_code else int(ExitCode.INPUT)
    if args.upload is None:
        if export_param is not None or export_qgc is not None:
            if session.plan is None:
                print("nothing exported: no compass passed the gate", file=out)
            else:
                extra["exported"] = export_plan(session.plan, param_path=export_param, qgc_path=export_qgc)
                say_exported(lambda text: print(fit_width(text), file=out), extra["exported"])
        report = build_report(recording.autopilot, session.outcomes, field_ned_ut=session.field_ned_ut, extra=extra,
                              firmware=session.firmware_info())
        emit(args, report, format_report(report))
        return int(ExitCode.OK) if any(o.accepted for o in session.outcomes) else int(ExitCode.REFUSED)
    print(format_report(build_report(recording.autopilot, session.outcomes, field_ned_ut=session.field_ned_ut)),
          file=out)
    print(fit_width(f"uploading the result of {recording.path} to {args.upload}"), file=out)
    runner = SessionRunner(LiveOptions(url=args.upload, baud=args.baud, config=config, yes=args.yes, signing_key=key,
                                       export_param=export_param, export_qgc=export_qgc), out=out)
    result = runner.upload_reviewed(session)
    result.report.update(extra)
    emit(args, result.report)
    if result.session.failure is not None:
        failure = result.session.failure
        print(fit_width(f"error: {failure.reason}" + (f"\n  try: {failure.hint}" if failure.hint else "")), file=out)
    return result.exit_code

"""``gcs-magcal replay FILE``: calibrate offline from a recording, with the same report.

FILE is a tlog (this tool's sessions, Mission Planner, QGroundControl, MAVProxy) or an
ArduPilot DataFlash ``.bin`` log. The calibration in force at each sample (PARAM_VALUE / PARM
rows in the recording) is un-applied, the samples go through the session's own acceptance,
coverage, fit and gate, and the report is the one ``calibrate`` prints. ``--upload URL`` then
sends the result to a vehicle: its parameters are read, the gate and the plan are redone for
it (a compass with another device id is refused), and the same verified write and check follow.
With ``--flight`` the flight fit replaces the session's own (:mod:`gcs_magcal.session.flight`)
and the write waits for that vehicle to be disarmed, as ``calibrate --flight`` does.
``--export-param`` / ``--export-qgc`` write the accepted plan as Mission Planner / QGroundControl
parameter files: the recording's plan, or with ``--upload`` the plan made for that vehicle.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable, Iterator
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
    parser.add_argument("--params", metavar="FILE", type=Path,
                        help="the vehicle's parameters (.param or QGC .params) in force from the start of "
                             "the recording, for logs without a parameter download")
    add_gate_arguments(parser)
    parser.add_argument("--upload", metavar="URL", help="write the accepted calibration to the vehicle at URL "
                                                        "(with --flight: once it is disarmed)")
    parser.add_argument("--baud", type=int, help="serial baud rate for --upload")
    add_signing_argument(parser, "with --upload: ")
    parser.add_argument("--yes", action="store_true", help="with --upload: write without asking")
    add_heavy_arguments(parser)
    parser.add_argument("--flight", action="store_true",
                        help="calibrate from a flight log: roll, pitch, the gyros, GPS position (IGRF field) "
                             "and battery current give the offsets, matrix and motor compensation")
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

    flight_entry: dict = {}

    def judge_flight(session: object, recording: object) -> None:  # instead of the tumble fit
        from gcs_magcal.session.flight import calibrate_flight

        flight_entry.update(calibrate_flight(session, recording))

    with reading_progress(args.file) as progress:
        session, recording = replay(args.file, config=config, progress=progress, params_file=args.params,
                                    final_judge=judge_flight if args.flight else None)
    extra = {"source": str(recording.path), "format": recording.kind, "recording": recording.describe()}
    if recording.damaged:
        print(f"{args.file.name}: {recording.damaged} damaged stretch{'es' if recording.damaged != 1 else ''} "
              "skipped", file=sys.stderr)
    if session.state is not State.REVIEW:
        failure = session.failure
        why = failure.reason if failure else "the recording could not be calibrated"
        print(fit_width(f"error: {why}"), file=sys.stderr)
        if failure is not None and failure.hint:
            print(fit_width(f"  try: {failure.hint}"), file=sys.stderr)
        return int(failure.exit_code) if failure and failure.exit_code else int(ExitCode.INPUT)
    if args.flight:
        extra["flight"] = flight_entry
    elif _is_flight_log(session, recording):
        extra["flight_log"] = True
        print(fit_width("note: this is a flight log; --flight calibrates from it"), file=out)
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
    # the report comes once, re-judged against the vehicle's own parameters (the runner's review)
    print(fit_width(f"uploading the result of {recording.path} to {args.upload}, judged again "
                    "against that vehicle's parameters"), file=out)
    # --flight: as calibrate --flight, the write waits for the vehicle to be disarmed
    runner = SessionRunner(LiveOptions(url=args.upload, baud=args.baud, config=config, yes=args.yes, signing_key=key,
                                       export_param=export_param, export_qgc=export_qgc, flight=args.flight), out=out)
    result = runner.upload_reviewed(session)
    result.report.update(extra)
    emit(args, result.report)
    if result.session.failure is not None:
        failure = result.session.failure
        print(fit_width(f"error: {failure.reason}" + (f"\n  try: {failure.hint}" if failure.hint else "")), file=out)
    return result.exit_code


def _is_flight_log(session: object, recording: object) -> bool:
    """The vehicle climbed while armed or drawing current (``VehicleState.is_flight``). The
    positions the session saw must have climbed first: that costs nothing, and spares every
    bench log the extra pass over the file (a still vehicle's GPS altitude alone wanders by
    metres, so it cannot decide)."""
    from gcs_magcal.session.flight import FLIGHT_CLIMB_M, read_vehicle_state

    span = getattr(session, "altitude_range_m", None)
    return span is not None and span[1] - span[0] >= FLIGHT_CLIMB_M and read_vehicle_state(recording).is_flight


@contextlib.contextmanager
def reading_progress(path: Path) -> Iterator[Callable[[float], None] | None]:
    """A progress bar with the time left while the recording is read, on stderr when it is a
    terminal (never on stdout, which may carry the JSON report); None otherwise."""
    if not sys.stderr.isatty():
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn(f"reading {path.name}"), BarColumn(), TextColumn("{task.percentage:>3.0f} %"),
                  TimeRemainingColumn(), console=Console(file=sys.stderr), transient=True) as bar:
        task = bar.add_task("read", total=1.0)
        yield lambda fraction: bar.update(task, completed=fraction)

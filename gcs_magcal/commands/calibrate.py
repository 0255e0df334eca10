"""``gcs-magcal calibrate URL``: the live flow with the coach on screen.

Connect, read the parameters, stream every compass while the coach says how to turn the
vehicle, fit, show the report (per compass: heading error before → after, residual, offset
uncertainty, the parameter plan old → new), ask yes/no on the terminal (``--yes`` for unattended
use), write with echo checks and rollback, verify. ``--onboard`` also runs the autopilot's own
calibrator on the same motion (``session.onboard_driver``) and lets the pilot keep either result.
``--flight`` collects during a flight instead (``session.flight_live``: the flight coach, the
flight fit with its motor term) and writes only after the vehicle has disarmed.
Every session is a tlog under the sessions folder (``$GCS_MAGCAL_SESSIONS_DIR``, default
``~/.local/share/gcs-magcal/sessions``).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from gcs_magcal.commands._session_cli import (
    add_export_arguments,
    add_gate_arguments,
    add_heavy_arguments,
    add_output_arguments,
    add_signing_argument,
    add_web_arguments,
    collection_views,
    emit,
    export_paths,
    human_stream,
    session_config,
    session_views,
    signing_key,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", metavar="URL",
                        help="vehicle connection: udpin:0.0.0.0:14550, tcp:127.0.0.1:5760, /dev/ttyACM0, "
                             "serial:///dev/ttyUSB0:57600 …")
    parser.add_argument("--baud", type=int, help="serial baud rate (default 115200 for USB, radios need 57600)")
    parser.add_argument("--sysid", type=int, help="the vehicle's MAVLink system id when several are heard")
    add_signing_argument(parser)
    add_gate_arguments(parser)
    parser.add_argument("--yes", action="store_true", help="upload without asking (unattended use)")
    add_output_arguments(parser)
    add_web_arguments(parser)
    add_export_arguments(parser)
    parser.add_argument("--resume", metavar="TLOG", type=Path,
                        help="continue a session: re-read the samples of its tlog (and of every session it "
                             "continued), then keep collecting")
    add_heavy_arguments(parser)
    parser.add_argument("--onboard", action="store_true",
                        help="also run the autopilot's own calibrator on the same motion and show both results; "
                             "then keep the onboard one, upload ours, or neither (docs/onboard.md)")
    parser.add_argument("--flight", action="store_true",
                        help="collect during a flight (attitude, GPS, battery current) and fit the offsets, "
                             "matrix and motor compensation; writes only once the vehicle is disarmed "
                             "(docs/flight.md)")
    parser.add_argument("--sessions-dir", type=Path, metavar="DIR",
                        help="where session folders (tlog, report) go (default ~/.local/share/gcs-magcal/sessions)")
    parser.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink",
                        help="MAVLink library for the link (default pymavlink)")


def run(args: argparse.Namespace) -> int:
    from gcs_magcal.errors import InputError
    from gcs_magcal.report import fit_width
    from gcs_magcal.session.runner import LiveOptions, SessionRunner

    if args.flight and (args.onboard or args.heavy or args.resume is not None):
        raise InputError("--flight cannot be combined with --onboard, --heavy or --resume",
                         hint="calibrate from one flight with --flight alone (or replay its tlog with --flight)")
    key = signing_key(args)
    export_param, export_qgc = export_paths(args)
    config = session_config(args)
    if args.onboard:
        config = dataclasses.replace(config, onboard=True)
    if args.flight:  # the sphere fit's live refits mean nothing on a flight: the flight fit runs at the end
        config = dataclasses.replace(config, live_fit=False)
    options = LiveOptions(url=args.url, baud=args.baud, sysid=args.sysid, config=config, yes=args.yes,
                          resume=args.resume, sessions_dir=args.sessions_dir, backend=args.backend,
                          signing_key=key, export_param=export_param, export_qgc=export_qgc, onboard=args.onboard,
                          flight=args.flight)
    with session_views(args) as (followers, stop_request):
        runner = SessionRunner(options, out=human_stream(args), views=collection_views(args),
                               session_views=followers, stop_request=stop_request)
        result = runner.run()
    closing = f"session saved in {result.folder}"
    if result.session.failure is not None:
        failure = result.session.failure
        closing = f"error: {failure.reason}" + (f"\n  try: {failure.hint}" if failure.hint else "") + "\n" + closing
    emit(args, result.report)
    print(fit_width(closing), file=human_stream(args), flush=True)
    return result.exit_code

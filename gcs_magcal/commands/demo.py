"""``gcs-magcal demo``: the whole calibrate flow against the built-in simulated vehicle, unattended.

A :class:`~gcs_magcal.sim.SimVehicle` (ArduPilot with three distorted compasses by default, or
PX4) starts in this process on a free loopback TCP port in "follow" motion; the tool connects to
it with the same ``open_link`` code as to a real drone, over a real socket. The coach's advice is
published to the screen and to one more observer, the simulated pilot, who turns the vehicle
toward each target attitude (``SimVehicle.set_target_attitude``) exactly as a person reads the
screen. Then fit, gate, upload (``--yes``), verify, and the result beside the simulator's truth.
The simulator runs ``--speed`` times faster than real time (default 4) so the demo takes well
under two minutes; every timestamp is the vehicle's, so nothing else changes.

``--flight``: the simulated vehicle flies its scripted flight instead (``motion="flight"``:
take-off, box, banked figure eight, climb, descent, landing; compass interference proportional to
the battery current) and the tool runs ``calibrate --flight`` on it: the flight coach on screen,
the flight fit with its motor term, the write once the vehicle has landed and disarmed. The
closing table then also puts the COMPASS_MOT found beside the simulator's.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from gcs_magcal.commands._session_cli import (
    add_export_arguments,
    add_output_arguments,
    add_web_arguments,
    collection_views,
    emit,
    export_paths,
    human_stream,
    positive_float,
    session_views,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                        help="firmware the simulated vehicle runs (default ardupilot, three compasses)")
    add_output_arguments(parser)
    add_web_arguments(parser)
    add_export_arguments(parser)
    parser.add_argument("--speed", type=positive_float, default=4.0,
                        help="simulated time runs this many times faster than real time (default 4)")
    parser.add_argument("--heavy", action="store_true",
                        help="a heavy vehicle: the simulated pilot cannot tilt it past 30°; the coach's "
                             "yaw-and-tilt mode and the heavy fit are used")
    parser.add_argument("--flight", action="store_true",
                        help="the simulated vehicle flies (take-off, turns, banks, climb, landing) with motor "
                             "interference; calibrate --flight fits it and writes after the landing")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated vehicle's compass errors")
    parser.add_argument("--sessions-dir", type=Path, metavar="DIR",
                        help="where the session folder (tlog, report) goes")


def truth_by_instance(truth: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """The simulator's truth per stream index: the calibration that maps raw to the true field."""
    out = {}
    for c in truth["compasses"]:
        cal = c["calibration"]
        out[int(c["instance"])] = {"offset_ut": cal["offset_ut"], "matrix": cal["matrix"],
                                   "field_strength_ut": cal.get("field_strength_ut"),
                                   "params": c.get("ideal_params", {})}
    return out


def beside_truth(report: dict[str, Any]) -> str:
    """The closing table: the tool's result next to the simulator's truth."""
    import numpy as np

    from gcs_magcal.report import wrap

    lines = ["", "Result beside the simulator's truth:",
             f"{'#':<3}{'offset found (µT)':<26}{'true offset (µT)':<26}{'error':>8}  matrix err"]
    for c in report["compasses"]:
        truth = c.get("truth")
        if truth is None or c["offset_ut"] is None:
            lines += wrap(f"{c['instance']:<3}no fit: {'; '.join(c['reasons'])}", "", "   ")
            continue
        found = ", ".join(f"{v:+.2f}" for v in c["offset_ut"])
        true = ", ".join(f"{v:+.2f}" for v in truth["offset_ut"])
        matrix_error = float(np.max(np.abs(np.asarray(c["matrix"]) - np.asarray(truth["matrix"]))))
        lines.append(f"{c['instance']:<3}{found:<26}{true:<26}{c['offset_error_ut']:>6.2f}µT  {matrix_error:.4f}")
    lines += _motor_beside_truth(report)
    lines.append(f"uploaded: {'yes' if report.get('uploaded') else 'no'}, "
                 f"verified: {'yes' if report.get('verified') else 'no'}")
    return "\n".join(lines)


def _motor_beside_truth(report: dict[str, Any]) -> list[str]:
    """A flight's motor compensation (COMPASS_MOTn_X/Y/Z, CAL_MAGn_X/Y/ZCOMP) found beside the
    simulator's ideal parameters, and how far off it is (% of the true vector)."""
    import re

    import numpy as np

    lines = []
    for c in report["compasses"]:
        found = (c.get("motor") or {}).get("params") or {}
        true = (c.get("truth") or {}).get("params") or {}
        names = sorted(k for k in found if k in true and re.search(r"_[XYZ](COMP)?$", k))
        if len(names) != 3:
            continue
        f, t = np.array([found[k] for k in names]), np.array([true[k] for k in names])
        error = float(np.linalg.norm(f - t) / max(float(np.linalg.norm(t)), 1e-9))
        label = re.sub(r"_X(COMP)?$", lambda m: "_xCOMP" if m.group(1) else "", names[0])
        lines.append(f"{c['instance']:<3}{label:<15}{', '.join(f'{v:+.2f}' for v in f)} vs "
                     f"{', '.join(f'{v:+.2f}' for v in t)} ({error * 100:.1f} % off)")
    return ["motor compensation found vs the simulator's:", *lines] if lines else []


def run(args: argparse.Namespace) -> int:
    from gcs_magcal.report import fit_width
    from gcs_magcal.session.machine import SessionConfig
    from gcs_magcal.session.runner import LiveOptions, SessionRunner
    from gcs_magcal.sim import SimVehicle
    from gcs_magcal.sim.motion import HEAVY_MAX_TILT_DEG

    if args.flight and args.heavy:
        from gcs_magcal.errors import InputError

        raise InputError("--flight and --heavy are two different demos", hint="pick one of them")
    out = human_stream(args)
    export_param, export_qgc = export_paths(args)
    motion = "flight" if args.flight else "heavy" if args.heavy else "follow"
    sim = SimVehicle(args.autopilot, seed=args.seed, motion=motion, speed=args.speed)
    port = sim.listen_tcp("127.0.0.1", 0)
    with sim:
        print(f"simulated {args.autopilot} vehicle on tcp:127.0.0.1:{port} (×{args.speed:g} speed, "
              f"{len(sim.truth['compasses'])} compasses);\n  "
              + ("it flies its scripted flight; the tool writes after it lands" if args.flight else
                 "the simulated pilot follows the coach"), file=out)

        def pilot(advice: Any) -> None:
            # the pilot's hands: turn toward what the screen shows (nothing when there is no target)
            if advice.target_q is not None:
                sim.set_target_attitude(advice.target_q)

        config = SessionConfig(heavy=args.heavy, max_tilt_deg=HEAVY_MAX_TILT_DEG, live_fit=not args.flight)
        # a flight at 10 Hz: the rate ArduPilot reads its compasses at, and a fifth of the work
        options = LiveOptions(url=f"tcp:127.0.0.1:{port}", config=config, yes=True, flight=args.flight,
                              rate_hz=10.0 if args.flight else 50.0,
                              sessions_dir=args.sessions_dir,
                              export_param=export_param, export_qgc=export_qgc)
        with session_views(args) as (followers, stop_request):
            runner = SessionRunner(options, out=out, views=collection_views(args), advice_observers=[pilot],
                                   truth=lambda _session: truth_by_instance(sim.truth),
                                   session_views=followers, stop_request=stop_request)
            result = runner.run()
    emit(args, result.report, beside_truth(result.report))
    if args.json:
        print(beside_truth(result.report), file=out)
    failure = result.session.failure
    if failure is not None:
        print(fit_width(f"error: {failure.reason}" + (f"\n  try: {failure.hint}" if failure.hint else "")), file=out)
    print(fit_width(f"session saved in {result.folder}"), file=out)
    return result.exit_code

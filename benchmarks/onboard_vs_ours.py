"""The autopilot's own calibrator against our fit, on the same coached motion (issue 13's benchmark).

The simulated vehicle's onboard calibrator is the firmware's, written from the reference
(``gcs_magcal/sim/onboard_ardupilot.py``, ``onboard_px4.py``), never from our fit. The pilot
is the simulated hand-held pilot ("follow" motion) doing what ``calibrate --onboard`` tells it
(``OnboardDriver.lead_advice``): on ArduPilot our coach aimed at the sections the autopilot's
MAG_CAL_PROGRESS mask still lacks, on PX4 PX4's own ``[cal]`` side prompts. Collection ends
when the onboard calibrator ends (its result or failure); our fit is made of what our session
collected meanwhile.

Two ways to run the same thing:

* in-process (the table; ``--runs``): the simulated vehicle's own loop (``SimVehicle._tick``)
  stepped on a virtual clock, 20 ms a step, its MAVLink frames parsed by pymavlink into our
  session (``MessageEvents`` → ``CalibrationSession``), our commands framed back to it; the
  ``OnboardDriver`` starts the calibrator as in a live session. No socket and no wall clock, so
  a run costs only its CPU and the machine's load changes nothing (over the link, on this
  loaded 2-core machine, ArduPilot's streams reached the tool at 5 Hz instead of 50);
* over the link (``--link-runs``, a small sample): ``calibrate --onboard`` in this process
  (``SessionRunner``, real TCP on loopback) against a ``SimVehicle`` at ``--speed``; the pilot
  reads the screen when it is redrawn, every 0.1 s of wall time (at 10× that would be a glance
  every second of vehicle time, and on ArduPilot the autopilot then needs about twice as long).

Sensor noise is set on every compass (``SimVehicle(mag_noise_mg=…)``, Gaussian σ per axis;
the issue's "±3 mG and ±10 mG"). Nothing is written to the vehicle. Per compass and result: the
offset error against the simulator's truth (µT) and the worst level-heading error against the
truth (``report.level_heading_error_deg`` with the true calibration as the reference); median
and p95 over runs and compasses. A result that does not exist (the onboard run failed) counts
as a failure, not as an error figure.

Run: python benchmarks/onboard_vs_ours.py [--runs 50] [--link-runs 2] [--jobs 2]
(writes benchmarks/results/onboard_vs_ours.md)
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

RESULTS = Path(__file__).resolve().parent / "results" / "onboard_vs_ours.md"
NOISES_MG = (3.0, 10.0)
STEP_S = 0.02  # vehicle time per pass of the simulated vehicle's loop (in-process)
ADVICE_EVERY_S = 0.1  # the pilot reads the screen as often as the live screen is refreshed
MAV_CMD_SET_MESSAGE_INTERVAL = 511


class _Memory:
    """The vehicle's end of an in-process wire: the frames it writes wait for the tool to read."""

    def __init__(self) -> None:
        self.out = bytearray()

    def write(self, data: bytes) -> None:
        self.out += data

    def flush(self) -> None:
        """Nothing is ever held back."""

    def close(self) -> None:
        """Nothing to release."""

    def take(self) -> bytes:
        data = bytes(self.out)
        self.out.clear()
        return data


def stepped_vehicle(autopilot: str, seed: int, noise_mg: float) -> Any:
    """A ``SimVehicle`` ("follow" motion) whose clock the caller advances: ``step(dt)`` is one pass
    of its loop (``_tick``) at the new time and returns the bytes it sent; ``receive(frame)``
    hands it a frame as its link would. Its firmware emulation is untouched."""
    from gcs_magcal.sim import SimVehicle
    from gcs_magcal.sim.vehicle import _Channel

    class SteppedVehicle(SimVehicle):
        def __init__(self) -> None:
            super().__init__(autopilot, seed=seed, motion="follow", mag_noise_mg=noise_mg)
            self.clock_s = 0.0
            self.memory = _Memory()
            self.channel = _Channel(self.memory, self.faults, self._rng, mavlink1=self.personality.mavlink1)
            self._channels.append(self.channel)

        def _now_s(self) -> float:
            return self.clock_s

        def step(self, dt_s: float) -> bytes:
            self.clock_s += dt_s
            self._tick(self.clock_s)
            return self.memory.take()

        def receive(self, frame: bytes) -> None:
            for msg in self.channel.mav.parse_buffer(frame) or []:
                self._handle(msg, self.channel)

    return SteppedVehicle()


class SteppedLink:
    """The tool's end of the in-process wire: what ``OnboardDriver`` uses of a ``Link``
    (``command_long``, ``firmware``) with real MAVLink framing both ways. Every message the
    vehicle sends goes to ``deliver`` in order, as a live link's subscription would."""

    target_system = target_component = 1

    def __init__(self, vehicle: Any, firmware: Any) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        self.vehicle, self.firmware = vehicle, firmware
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self.deliver = lambda msg: None

    def send(self, msg: Any) -> None:
        self.vehicle.receive(msg.pack(self.mav))

    def step(self) -> list[Any]:
        msgs = [m for m in self._rx.parse_buffer(self.vehicle.step(STEP_S)) or [] if m.get_type() != "BAD_DATA"]
        for msg in msgs:
            self.deliver(msg)
        return msgs

    def command_long(self, command: int, params: tuple[float, ...] = (0.0,) * 7, timeout_s: float = 3.0) -> int | None:
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        self.send(self.mav.command_long_encode(self.target_system, self.target_component, command, 0, *p))
        deadline = self.vehicle.clock_s + timeout_s
        while self.vehicle.clock_s < deadline:
            for msg in self.step():
                if msg.get_type() == "COMMAND_ACK" and msg.command == command and msg.result != 5:  # not IN_PROGRESS
                    return int(msg.result)
        return None

    def fetch_params(self, timeout_s: float = 30.0) -> dict[str, float]:
        """PARAM_REQUEST_LIST, then every PARAM_VALUE until each index has come."""
        values: dict[str, float] = {}
        seen: set[int] = set()
        count = None
        self.send(self.mav.param_request_list_encode(self.target_system, self.target_component))
        deadline = self.vehicle.clock_s + timeout_s
        while self.vehicle.clock_s < deadline and (count is None or len(seen) < count):
            for msg in self.step():
                if msg.get_type() == "PARAM_VALUE":
                    count = int(msg.param_count)
                    seen.add(int(msg.param_index))
                    name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode()
                    values[name] = self.firmware.param_from_wire(float(msg.param_value), int(msg.param_type))
        if count is None or len(seen) < count:
            raise RuntimeError(f"parameters incomplete: {len(seen)} of {count}")
        return values


def one_run(autopilot: str, seed: int, noise_mg: float, max_collect_s: float) -> dict:
    """One in-process run (see the module docstring)."""
    from gcs_magcal import events as ev
    from gcs_magcal.firmware import MagDecoder, get_firmware
    from gcs_magcal.firmware.messages import AUX_MESSAGE_IDS, MessageEvents
    from gcs_magcal.session.machine import CalibrationSession, SessionConfig, State
    from gcs_magcal.session.onboard_driver import OnboardDriver, default_choice
    from gcs_magcal.session.runner import LiveOptions, coach_factory_for

    wall0, cpu0 = time.monotonic(), time.process_time()
    vehicle = stepped_vehicle(autopilot, seed, noise_mg)
    try:
        link = SteppedLink(vehicle, get_firmware(autopilot))
        config = SessionConfig(onboard=True, max_collect_s=max_collect_s)
        session = CalibrationSession(link.firmware, config=config, coach_factory=coach_factory_for(config))
        session.handle(ev.Connected(autopilot, 1))
        session.handle(ev.ParamsRead(link.fetch_params(), complete=True))
        source = MessageEvents(session.firmware, MagDecoder(session.firmware, session.params), target_system=1)

        def deliver(msg: Any) -> None:
            for event in source.events(msg):
                if session.state is State.COLLECT:
                    session.handle(event)

        link.deliver = deliver
        # the streams SessionRunner._request_streams asks for in an --onboard session
        rates = {msg_id: LiveOptions(url="").rate_hz for msg_id in session.firmware.mag_message_ids.values()}
        rates.update({AUX_MESSAGE_IDS["ATTITUDE_QUATERNION"]: 10.0, AUX_MESSAGE_IDS["GLOBAL_POSITION_INT"]: 1.0})
        if autopilot == "px4":
            rates[AUX_MESSAGE_IDS["MAG_CAL_REPORT"]] = 1.0
        else:
            rates.update({AUX_MESSAGE_IDS["MAG_CAL_PROGRESS"]: 10.0, AUX_MESSAGE_IDS["MAG_CAL_REPORT"]: 2.0})
        for msg_id, rate in rates.items():
            link.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / rate))
        driver = OnboardDriver(link, session, say=lambda text: None)
        driver.start()
        next_advice_s = 0.0
        while session.state is State.COLLECT:
            link.step()
            driver.update()
            if driver.overdue() and session.state is State.COLLECT:
                session.handle(ev.StopCollect("the onboard calibrator did not finish in time"))
            if vehicle.clock_s >= next_advice_s:
                next_advice_s = vehicle.clock_s + ADVICE_EVERY_S
                advice = driver.lead_advice() or session.lead_advice()
                if advice is not None and advice.target_q is not None:
                    vehicle.set_target_attitude(advice.target_q)
        vehicle_s = vehicle.clock_s
        driver.cancel("the benchmark keeps neither result", restore=False)  # the vehicle is dropped
        truth, field = vehicle.truth, np.asarray(vehicle.field_ned_ut, dtype=float)
    finally:
        vehicle.stop()
    for outcome in session.outcomes:
        outcome.onboard = session.onboard.summary(session.firmware, session.params, outcome.instance)
    from gcs_magcal.report import build_report

    report = build_report(autopilot, session.outcomes, field_ned_ut=session.field_ned_ut)
    end = next((t.reason for t in session.transitions if t.new == "fit"), "")
    return {"rows": rows_of(report, truth, field), "wall_s": time.monotonic() - wall0,
            "cpu_s": time.process_time() - cpu0, "vehicle_s": vehicle_s, "end": end,
            "onboard_finished": driver.history[-2:-1] == ["finished"] or "finished" in driver.history,
            "samples": [t.n_samples for t in session.tracks.values() if not t.silent],
            "sections": [t.coverage.n_lit for t in session.tracks.values() if not t.silent],
            "gate_ok": [c["accepted"] for c in report["compasses"]], "default": default_choice(report["compasses"])}


def link_run(autopilot: str, seed: int, noise_mg: float, speed: float, max_collect_s: float) -> dict:
    """One run of ``calibrate --onboard`` over TCP on loopback (``SessionRunner``), same pilot."""
    from gcs_magcal.session.machine import SessionConfig
    from gcs_magcal.session.onboard_driver import default_choice
    from gcs_magcal.session.runner import LiveOptions, SessionRunner
    from gcs_magcal.sim import SimVehicle

    wall0, cpu0 = time.monotonic(), time.process_time()
    with SimVehicle(autopilot, seed=seed, motion="follow", speed=speed, mag_noise_mg=noise_mg) as sim, \
            open(os.devnull, "w") as quiet:
        options = LiveOptions(url=f"tcp:127.0.0.1:{sim.listen_tcp()}",
                              config=SessionConfig(onboard=True, max_collect_s=max_collect_s), onboard=True)

        def pilot(advice: Any) -> None:
            if advice.target_q is not None:
                sim.set_target_attitude(advice.target_q)

        runner = SessionRunner(options, out=quiet, prompt=lambda q: False, advice_observers=[pilot],
                               choose=lambda question, choices, default: "cancel")
        result = runner.run()
        truth, field = sim.truth, np.asarray(sim.field_ned_ut, dtype=float)
        vehicle_s = sim.sim_time_s
    session = result.session
    end = next((t.reason for t in session.transitions if t.new == "fit"), "")
    return {"rows": rows_of(result.report, truth, field), "wall_s": time.monotonic() - wall0,
            "cpu_s": time.process_time() - cpu0, "vehicle_s": vehicle_s, "end": end,
            "onboard_finished": "finished" in (result.report.get("onboard_run") or {}).get("history", []),
            "samples": [t.n_samples for t in session.tracks.values() if not t.silent],
            "sections": [t.coverage.n_lit for t in session.tracks.values() if not t.silent],
            "gate_ok": [c["accepted"] for c in result.report["compasses"]],
            "default": default_choice(result.report["compasses"])}


def rows_of(report: dict, truth: dict, field: np.ndarray) -> list[dict]:
    """Per compass of a report: each result's offset and level-heading error against the truth."""
    from gcs_magcal.calibration import Calibration
    from gcs_magcal.report import level_heading_error_deg

    true_by_instance = {c["instance"]: c for c in truth["compasses"]}
    rows = []
    for entry in report["compasses"]:
        true = true_by_instance[entry["instance"]]["calibration"]
        ref = Calibration(np.asarray(true["offset_ut"]), np.asarray(true["matrix"]), float(np.linalg.norm(field)))
        onboard = entry.get("onboard") or {}
        row = {"ours_ut": None, "ours_deg": None, "onboard_ut": None, "onboard_deg": None,
               "onboard_status": onboard.get("status"), "ours_predicted_deg": entry.get("heading_error_deg")}
        for key, offset, matrix in (("ours", entry.get("offset_ut"), entry.get("matrix")),
                                    ("onboard", onboard.get("offset_ut"), onboard.get("matrix"))):
            if offset is None or matrix is None:
                continue
            cal = Calibration(np.asarray(offset), np.asarray(matrix), ref.field_strength)
            row[f"{key}_ut"] = float(np.linalg.norm(cal.offset - ref.offset))
            row[f"{key}_deg"] = level_heading_error_deg(ref, cal, field)
        rows.append(row)
    return rows


def _stats(values: list[float | None]) -> str:
    """'median | p95' of the values that exist (two table cells)."""
    got = np.array([v for v in values if v is not None], dtype=float)
    if not len(got):
        return "n/a | n/a"
    return f"{np.median(got):.3f} | {np.percentile(got, 95):.3f}"


def _table_rows(lines: list[str], label: str, noise: float, runs: list[dict]) -> None:
    """The cell's two result rows (ours, onboard), then the onboard statuses and how runs ended."""
    rows = [r for run in runs for r in run["rows"]]
    if not runs:
        lines.append(f"| {label} | {noise:g} mG | (every run failed) | | | | | | | | | |")
        return
    per_run = (f"{np.mean([r['vehicle_s'] for r in runs]):.0f} | {np.mean([r['cpu_s'] for r in runs]):.1f} | "
               f"{np.mean([r['wall_s'] for r in runs]):.1f}")
    samples = f"{np.median([n for run in runs for n in run['samples']]):.0f}"
    sections = f"{np.median([n for run in runs for n in run['sections']]):.0f}"
    gate = f"{sum(ok for run in runs for ok in run['gate_ok'])} / {len(rows)}"
    for key in ("ours", "onboard"):
        have = sum(r[f"{key}_ut"] is not None for r in rows)
        extra = f"{samples} | {sections} | {gate}" if key == "ours" else " | | "
        lines.append(f"| {label} | {noise:g} mG | {key} | {_stats([r[f'{key}_ut'] for r in rows])} | "
                     f"{_stats([r[f'{key}_deg'] for r in rows])} | {have} / {len(rows)} | {extra} | {per_run} |")
    statuses = sorted({str(r["onboard_status"]) for r in rows})
    finished = sum(run["onboard_finished"] for run in runs)
    offered = {c: sum(run["default"] == c for run in runs) for c in ("ours", "onboard", "cancel")}
    lines.append(f"| | | onboard status seen: {', '.join(statuses)}; the onboard run ended the collection in "
                 f"{finished} / {len(runs)} runs; default offered: ours {offered['ours']}, onboard "
                 f"{offered['onboard']}, cancel {offered['cancel']}; the default is no worse against the truth than "
                 f"the other (worst heading of the run's compasses, within our predicted ±) in "
                 f"{sum(_default_right(run) for run in runs)} / {len(runs)}, strictly nearer the truth in "
                 f"{sum(_default_right(run, within_predicted=False) for run in runs)} / {len(runs)} "
                 "| | | | | | | | | | | |")


def _default_right(run: dict, *, within_predicted: bool = True) -> bool:
    """The default offered is not the worse result against the truth (worst true heading error over the
    run's compasses): by more than our largest predicted heading error (the margin the choice itself
    works with: within it the two agree), or, ``within_predicted`` False, at all. Cancel: neither exists."""
    worst = {key: max((r[f"{key}_deg"] for r in run["rows"] if r[f"{key}_deg"] is not None), default=None)
             for key in ("ours", "onboard")}
    if run["default"] == "cancel":
        return worst["ours"] is None and worst["onboard"] is None
    other = "onboard" if run["default"] == "ours" else "ours"
    mine = worst[run["default"]]
    margin = max((r["ours_predicted_deg"] or 0.0 for r in run["rows"]), default=0.0) if within_predicted else 0.0
    return mine is not None and (worst[other] is None or mine <= worst[other] + margin)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50, help="in-process runs per firmware and noise level (50)")
    parser.add_argument("--link-runs", type=int, default=2, help="runs over TCP per firmware and noise level (2)")
    parser.add_argument("--speed", type=float, default=4.0,
                        help="simulator speed-up over the link (default 4: the screen, which the pilot reads, "
                             "is redrawn every 0.1 s of wall time, 0.4 s of vehicle time)")
    parser.add_argument("--max-collect", type=float, default=300.0, help="vehicle seconds per run at most")
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), action="append")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"results file (default {RESULTS.name})")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once, each in its own process (default 1)")
    args = parser.parse_args()
    os.environ.setdefault("RERUN_ANALYTICS", "false")
    scratch = Path(tempfile.mkdtemp(prefix="onboard-bench-"))
    os.environ["GCS_MAGCAL_SESSIONS_DIR"] = str(scratch / "sessions")
    os.environ["GCS_MAGCAL_BACKUP_DIR"] = str(scratch / "backups")
    command = "python benchmarks/onboard_vs_ours.py " + " ".join(sys.argv[1:])
    lines = [header("Onboard calibrator vs our fit, same coached motion", command)]
    lines.append(
        f"{args.runs} in-process runs per firmware and noise level (seeds 0…{args.runs - 1}), and "
        f"{args.link_runs} over TCP at simulator speed {args.speed:g}× (\"link\" rows); at most "
        f"{args.max_collect:g} s of vehicle time per run. The simulated pilot follows `calibrate --onboard`'s "
        "instruction: ArduPilot, our coach aimed at the sections the autopilot's completion mask lacks; PX4, "
        "its `[cal]` side prompts. Collection ends when the onboard calibrator ends. Offset error "
        "|b − b_true| in µT (1 µT = 10 mG); heading: worst level-heading error against the truth, degrees. "
        "Median and p95 over every compass of every run. \"samples\": accepted samples per compass "
        "(median), what our fit is made of (the onboard calibrator keeps 300 on ArduPilot, 240 on PX4); "
        "\"sections\": our coverage (lit of 80, median); \"gate\": compasses our gate passed. Per run "
        "(mean): vehicle seconds, CPU seconds of this process (the vehicle and the tool), wall seconds.\n")
    lines.append("| firmware | noise σ | result | offset error µT median | p95 | heading ° median | p95 "
                 "| results / compasses | samples | sections | gate | vehicle s | CPU s | wall s |")
    lines.append("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    autopilots = args.autopilot or ("ardupilot", "px4")
    cells = [(ap, noise, kind) for kind in ("in-process", "link") for ap in autopilots for noise in NOISES_MG
             if (args.runs if kind == "in-process" else args.link_runs) > 0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {}
        for ap, noise, kind in cells:
            n = args.runs if kind == "in-process" else args.link_runs
            for seed in range(n):
                futures[(ap, noise, kind), seed] = (
                    pool.submit(one_run, ap, seed, noise, args.max_collect) if kind == "in-process"
                    else pool.submit(link_run, ap, seed, noise, args.speed, args.max_collect))
        for ap, noise, kind in cells:
            runs = []
            for (cell, seed), future in futures.items():
                if cell != (ap, noise, kind):
                    continue
                try:
                    runs.append(future.result())
                except Exception as err:  # a benchmark keeps going; the count below shows the loss
                    print(f"{ap} {kind} noise {noise} seed {seed}: {err!r}", file=sys.stderr)
                print(f"{ap} {kind} noise {noise:g} mG seed {seed} done", file=sys.stderr, flush=True)
            _table_rows(lines, ap if kind == "in-process" else f"{ap} (link)", noise, runs)
            args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")  # each cell as it is done
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    lines.append(f"\nCPU of every run together: {usage.ru_utime + usage.ru_stime:.0f} s.")
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The autopilot's own calibrator against our fit, on the same motion (issue 13's benchmark).

Each run is ``calibrate --onboard`` in this process (``SessionRunner``, real TCP on loopback)
against a simulated vehicle whose onboard calibrator is the firmware's, written from the
reference (``gcs_magcal/sim/onboard_ardupilot.py``, ``onboard_px4.py``), never from our fit:

* ArduPilot: motion "tumble" (spins about changing axes, as a pilot turning the vehicle by
  hand); ArduPilot's CompassCalibrator samples the same raw field. ("follow", the pilot that
  obeys our coach, stops moving once our coach is satisfied, and the onboard run then never
  completes.)
* PX4: motion "sides" (the six sides PX4's ``[cal]`` protocol asks for, each held and turned
  about the vertical), which is what a pilot following PX4's prompts does.

Sensor noise is set on every compass (``SimVehicle(mag_noise_mg=…)``, Gaussian σ per axis;
the issue's "±3 mG and ±10 mG"). At the review the pilot keeps neither result, so nothing is
written and every run starts from the same vehicle. Per compass and result: the offset error
against the simulator's truth (µT) and the worst level-heading error against the truth
(``report.level_heading_error_deg`` with the true calibration as the reference); the table gives
the median and p95 over runs and compasses. A result that does not exist (the onboard run failed
or never finished) is counted as a failure, not as an error figure.

Run: python benchmarks/onboard_vs_ours.py [--runs 50] [--speed 10]
(writes benchmarks/results/onboard_vs_ours.md)
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

RESULTS = Path(__file__).resolve().parent / "results" / "onboard_vs_ours.md"
NOISES_MG = (3.0, 10.0)
MOTION = {"ardupilot": "tumble", "px4": "sides"}


def one_run(autopilot: str, seed: int, noise_mg: float, speed: float, max_collect_s: float) -> dict:
    from gcs_magcal.calibration import Calibration
    from gcs_magcal.report import level_heading_error_deg
    from gcs_magcal.session.machine import SessionConfig
    from gcs_magcal.session.runner import LiveOptions, SessionRunner
    from gcs_magcal.sim import SimVehicle

    start = time.monotonic()
    with SimVehicle(autopilot, seed=seed, motion=MOTION[autopilot], speed=speed, mag_noise_mg=noise_mg) as sim, \
            open(os.devnull, "w") as quiet:
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        options = LiveOptions(url=url, config=SessionConfig(onboard=True, max_collect_s=max_collect_s),
                              onboard=True)

        runner = SessionRunner(options, out=quiet, prompt=lambda q: False,
                               choose=lambda question, choices, default: "cancel")
        result = runner.run()
        truth = {c["instance"]: c for c in sim.truth["compasses"]}
        field = np.asarray(sim.field_ned_ut, dtype=float)
    rows = []
    for entry in result.report["compasses"]:
        true = truth[entry["instance"]]["calibration"]
        ref = Calibration(np.asarray(true["offset_ut"]), np.asarray(true["matrix"]), float(np.linalg.norm(field)))
        row = {"ours_ut": None, "ours_deg": None, "onboard_ut": None, "onboard_deg": None,
               "onboard_status": (entry.get("onboard") or {}).get("status")}
        for key, offset, matrix in (("ours", entry.get("offset_ut"), entry.get("matrix")),
                                    ("onboard", (entry.get("onboard") or {}).get("offset_ut"),
                                     (entry.get("onboard") or {}).get("matrix"))):
            if offset is None or matrix is None:
                continue
            cal = Calibration(np.asarray(offset), np.asarray(matrix), ref.field_strength)
            row[f"{key}_ut"] = float(np.linalg.norm(cal.offset - ref.offset))
            row[f"{key}_deg"] = level_heading_error_deg(ref, cal, field)
        rows.append(row)
    session = result.session
    coach_done = session.covered_at_us is not None or any(
        t.reason == "the coach says every compass is covered" for t in session.transitions)
    return {"rows": rows, "wall_s": time.monotonic() - start, "state": session.state.value,
            "coach_done": coach_done,
            "samples": [track.n_samples for track in session.tracks.values() if not track.silent]}


def _stats(values: list[float | None]) -> str:
    """'median | p95' of the values that exist (two table cells)."""
    got = np.array([v for v in values if v is not None], dtype=float)
    if not len(got):
        return "n/a | n/a"
    return f"{np.median(got):.3f} | {np.percentile(got, 95):.3f}"


def _table_rows(lines: list[str], autopilot: str, noise: float, runs: list[dict]) -> None:
    """The cell's two result rows (ours, onboard) and the onboard statuses seen."""
    rows = [r for run in runs for r in run["rows"]]
    wall = np.mean([run["wall_s"] for run in runs]) if runs else float("nan")
    done = f"{sum(run['coach_done'] for run in runs)} / {len(runs)}"
    samples = f"{np.median([n for run in runs for n in run['samples']]):.0f}" if runs else "n/a"
    for key in ("ours", "onboard"):
        have = sum(r[f"{key}_ut"] is not None for r in rows)
        extra = f"{done} | {samples}" if key == "ours" else " | "
        lines.append(f"| {autopilot} | {noise:g} mG | {key} | {_stats([r[f'{key}_ut'] for r in rows])} | "
                     f"{_stats([r[f'{key}_deg'] for r in rows])} | {have} / {len(rows)} | {extra} | {wall:.0f} |")
    statuses = sorted({str(r["onboard_status"]) for r in rows})
    lines.append(f"| | | onboard status seen: {', '.join(statuses)} | | | | | | | | |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50, help="runs per firmware and noise level (default 50)")
    parser.add_argument("--speed", type=float, default=10.0, help="simulator speed-up (default 10)")
    parser.add_argument("--max-collect", type=float, default=240.0, help="vehicle seconds per run at most")
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), action="append")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"results file (default {RESULTS.name})")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once, each in its own process (default 1)")
    args = parser.parse_args()
    os.environ.setdefault("RERUN_ANALYTICS", "false")
    scratch = Path(tempfile.mkdtemp(prefix="onboard-bench-"))
    os.environ["GCS_MAGCAL_SESSIONS_DIR"] = str(scratch / "sessions")
    os.environ["GCS_MAGCAL_BACKUP_DIR"] = str(scratch / "backups")
    command = "python benchmarks/onboard_vs_ours.py " + " ".join(sys.argv[1:])
    lines = [header("Onboard calibrator vs our fit, same motion", command)]
    lines.append(f"{args.runs} runs per firmware and noise level (seeds 0…{args.runs - 1}), simulator speed "
                 f"{args.speed:g}×, at most {args.max_collect:g} s of vehicle time per run. Offset error "
                 "|b − b_true| in µT (1 µT = 10 mG); heading: worst level-heading error against the truth, "
                 "degrees. Median and p95 over every compass of every run. \"coach done\": runs in which our "
                 "coach said every compass was covered before the time limit; \"samples\": accepted samples per "
                 "compass (median), what our fit is made of (the onboard calibrator samples the sensor inside "
                 "the simulator, unaffected by the link or the machine's load).\n")
    lines.append("| firmware | noise σ | result | offset error µT median | p95 | heading ° median | p95 "
                 "| results / compasses | coach done | samples | wall s per run |")
    lines.append("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    cells = [(autopilot, noise) for autopilot in args.autopilot or ("ardupilot", "px4") for noise in NOISES_MG]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {((ap, noise), seed): pool.submit(one_run, ap, seed, noise, args.speed, args.max_collect)
                   for ap, noise in cells for seed in range(args.runs)}
        for autopilot, noise in cells:
            runs = []
            for seed in range(args.runs):
                try:
                    runs.append(futures[(autopilot, noise), seed].result())
                except Exception as err:  # a benchmark keeps going; the count below shows the loss
                    print(f"{autopilot} noise {noise} seed {seed}: {err!r}", file=sys.stderr)
                print(f"{autopilot} noise {noise:g} mG seed {seed} done", file=sys.stderr, flush=True)
            _table_rows(lines, autopilot, noise, runs)
    args.out.parent.mkdir(parents=True, exist_ok=True)

    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

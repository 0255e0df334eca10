"""The demo end to end: wall time, vehicle time, accuracy against the simulator's truth.

Runs ``gcs-magcal demo --json`` (a subprocess each, as a user would) for both firmwares and
several simulator seeds at the default 4× speed, and tabulates per run the wall time and CPU
time, the vehicle time spent collecting, the worst offset error, the worst matrix error, the
predicted heading error, and whether the upload verified.

``--speed`` may be given several times (``--speed 4 --speed 8``): one table each. At ×8 the
tool must keep up with the simulator. The pace column says whether it did: the vehicle seconds
collected per wall second between the ``[read_parameters → collect]`` and ``[collect → fit]``
lines (≈ the speed when the session keeps up; well below it when its queue grows and the
simulated pilot follows stale advice).

Run: python benchmarks/demo_flow.py [--seeds 5] [--speed 4 [--speed 8]]  (writes benchmarks/results/demo_flow.md)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header


def one_run(autopilot: str, seed: int, speed: float, scratch: Path) -> dict:
    env = dict(os.environ, GCS_MAGCAL_SESSIONS_DIR=str(scratch / "sessions"),
               GCS_MAGCAL_BACKUP_DIR=str(scratch / "backups"), RERUN_ANALYTICS="false")
    start = time.monotonic()
    stamps: dict[str, float] = {}
    lines: list[str] = []
    with tempfile.TemporaryFile("w+") as stdout:
        proc = subprocess.Popen([sys.executable, "-m", "gcs_magcal.cli", "demo", "--autopilot", autopilot, "--json",
                                 "--seed", str(seed), "--speed", str(speed)], stdout=stdout, stderr=subprocess.PIPE,
                                text=True, env=env)
        for line in proc.stderr:  # stamped as they come: the collect stage's wall time
            lines.append(line)
            for mark in ("[read_parameters → collect]", "[collect → fit]"):
                if mark in line:
                    stamps[mark] = time.monotonic()
        _, status, usage = os.wait4(proc.pid, 0)
        wall_s = time.monotonic() - start
        stdout.seek(0)
        report = json.loads(stdout.read())
    compasses = report["compasses"]
    # the screen's clock (vehicle time) stops with the collection: its last line, in any state
    collect_s = [line for line in lines if line[:1] == "[" and line[3:4] == ":" and line[6:8] == "] "]
    collect_vehicle_s = _elapsed(collect_s[-1]) if collect_s else float("nan")
    collect_wall_s = stamps.get("[collect → fit]", np.nan) - stamps.get("[read_parameters → collect]", np.nan)
    return {
        "autopilot": autopilot, "seed": seed, "wall_s": wall_s, "exit": os.waitstatus_to_exitcode(status),
        "cpu_s": usage.ru_utime + usage.ru_stime, "compasses": len(compasses),
        "collect_vehicle_s": collect_vehicle_s, "collect_wall_s": collect_wall_s,
        "rate_hz": (float(np.median([c["samples_received"] for c in compasses])) / collect_vehicle_s
                    if collect_vehicle_s > 0 else float("nan")),
        "offset_err_ut": max(c["offset_error_ut"] for c in compasses),
        "matrix_err": max(float(np.max(np.abs(np.subtract(c["matrix"], c["truth"]["matrix"])))) for c in compasses),
        "heading_deg": max(c["heading_error_deg"] for c in compasses),
        "verified": bool(report.get("verified")),
    }


def _elapsed(line: str) -> float:
    minutes, seconds = line.split("]")[0].lstrip("[").split(":")
    return 60 * int(minutes) + int(seconds)


def _table(rows: list[dict], speed: float) -> list[str]:
    lines = [f"### ×{speed:g} speed\n",
             "| autopilot | seed | compasses | wall s | CPU s | collect (vehicle s) | pace (vehicle s per wall s) | "
             "samples per vehicle s | offset err µT | matrix err | pred. heading ° | verified |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pace = r["collect_vehicle_s"] / r["collect_wall_s"] if r["collect_wall_s"] > 0 else float("nan")
        lines.append(f"| {r['autopilot']} | {r['seed']} | {r['compasses']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
                     f"{r['collect_vehicle_s']:.0f} | {pace:.1f} | {r['rate_hz']:.0f} | {r['offset_err_ut']:.3f} | "
                     f"{r['matrix_err']:.4f} | "
                     f"{r['heading_deg']:.2f} | {'yes' if r['verified'] else 'NO'} |")
    walls = [r["wall_s"] for r in rows]
    lines.append(f"\nWall time: median {np.median(walls):.1f} s, worst {max(walls):.1f} s (limit 120 s); CPU "
                 f"median {np.median([r['cpu_s'] for r in rows]):.1f} s. "
                 f"Verified {sum(r['verified'] for r in rows)}/{len(rows)}.\n")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--speed", type=float, action="append", help="simulator speed (repeatable; default 4)")
    args = parser.parse_args()
    speeds = args.speed or [4.0]
    tables = []
    with tempfile.TemporaryDirectory() as tmp:
        for speed in speeds:
            rows = []
            for autopilot in ("ardupilot", "px4"):
                for seed in range(args.seeds):
                    row = one_run(autopilot, seed, speed, Path(tmp))
                    print(row, flush=True)
                    rows.append(row)
            tables.append(_table(rows, speed))
    command = "python benchmarks/demo_flow.py --seeds " + str(args.seeds) + "".join(f" --speed {s:g}" for s in speeds)
    lines = [header("Demo flow: the whole calibrate flow against the simulated vehicle", command),
             "Each row is one `gcs-magcal demo --json --seed S --speed X` run in a subprocess "
             "(connect over TCP, read parameters, collect while the simulated pilot follows the coach, fit, gate, "
             "upload, verify). Collect = vehicle seconds on the screen's clock when the coach said done; pace = "
             "those over the wall seconds of the collect stage (≈ the speed when the tool keeps up with the "
             "simulator); samples per vehicle s = what one compass delivered (50 Hz asked for; the simulator runs in "
             "the demo's process, and when the cores are busy it ticks less often per vehicle second, so collecting "
             "takes more vehicle seconds while the tool still keeps up); CPU = "
             "user + system of the demo process (simulator included: it runs in the same process); errors are the "
             "worst compass of the run against the simulator's truth.\n"]
    for table in tables:
        lines += table
    out = Path(__file__).resolve().parent / "results" / "demo_flow.md"
    out.write_text("\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

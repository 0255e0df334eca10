"""The demo end to end: wall time, vehicle time, accuracy against the simulator's truth.

Runs ``gcs-magcal demo --json`` (a subprocess each, as a user would) for both firmwares and
several simulator seeds at the default 4× speed, and tabulates per run the wall time, the
vehicle time spent collecting, the worst offset error, the worst matrix error, the predicted
heading error, and whether the upload verified.

Run: python benchmarks/demo_flow.py [--seeds 5] [--speed 4]  (writes benchmarks/results/demo_flow.md)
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
    proc = subprocess.run([sys.executable, "-m", "gcs_magcal.cli", "demo", "--autopilot", autopilot, "--json",
                           "--seed", str(seed), "--speed", str(speed)], capture_output=True, text=True, env=env,
                          timeout=300)
    wall_s = time.monotonic() - start
    report = json.loads(proc.stdout)
    compasses = report["compasses"]
    collect_s = [line for line in proc.stderr.splitlines() if "] collect |" in line]
    return {
        "autopilot": autopilot, "seed": seed, "wall_s": wall_s, "exit": proc.returncode,
        "compasses": len(compasses),
        "collect_vehicle_s": _elapsed(collect_s[-1]) if collect_s else float("nan"),
        "offset_err_ut": max(c["offset_error_ut"] for c in compasses),
        "matrix_err": max(float(np.max(np.abs(np.subtract(c["matrix"], c["truth"]["matrix"])))) for c in compasses),
        "heading_deg": max(c["heading_error_deg"] for c in compasses),
        "verified": bool(report.get("verified")),
    }


def _elapsed(line: str) -> float:
    minutes, seconds = line.split("]")[0].lstrip("[").split(":")
    return 60 * int(minutes) + int(seconds)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--speed", type=float, default=4.0)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for autopilot in ("ardupilot", "px4"):
            for seed in range(args.seeds):
                row = one_run(autopilot, seed, args.speed, Path(tmp))
                print(row, flush=True)
                rows.append(row)
    lines = [header("Demo flow: the whole calibrate flow against the simulated vehicle",
                    f"python benchmarks/demo_flow.py --seeds {args.seeds} --speed {args.speed:g}"),
             f"Each row is one `gcs-magcal demo --json --seed S --speed {args.speed:g}` run in a subprocess "
             "(connect over TCP, read parameters, collect while the simulated pilot follows the coach, fit, gate, "
             "upload, verify). Collect = vehicle seconds on the screen's clock when the coach said done; errors "
             "are the worst compass of the run against the simulator's truth.\n",
             "| autopilot | seed | compasses | wall s | collect (vehicle s) | offset err µT | matrix err | "
             "pred. heading ° | verified |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['autopilot']} | {r['seed']} | {r['compasses']} | {r['wall_s']:.1f} | "
                     f"{r['collect_vehicle_s']:.0f} | {r['offset_err_ut']:.3f} | {r['matrix_err']:.4f} | "
                     f"{r['heading_deg']:.2f} | {'yes' if r['verified'] else 'NO'} |")
    walls = [r["wall_s"] for r in rows]
    lines.append(f"\nWall time: median {np.median(walls):.1f} s, worst {max(walls):.1f} s (limit 120 s). "
                 f"Verified {sum(r['verified'] for r in rows)}/{len(rows)}.\n")
    out = Path(__file__).resolve().parent / "results" / "demo_flow.md"
    out.write_text("\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

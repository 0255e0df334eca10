"""Verified upload under link faults: time per upload, PARAM_SETs sent, outcome.

For each fault level and firmware, a fresh simulated vehicle (TCP on loopback) receives the plan
that writes its true calibration of every compass (ArduPilot 3 compasses = 30 parameters + 3
dev-id saves, PX4 2 compasses = 18 parameters) through ``gcs_magcal.upload.writer.write_plan``
with the default time limits. Afterwards the vehicle's parameters (``SimVehicle.params``) are
compared with the plan: "exact" means every value is what was planned, "rolled back" that every
value is the backup, anything else would be a half-applied calibration.

    python benchmarks/upload_faults.py [--runs 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

from gcs_magcal.calibration import Calibration
from gcs_magcal.link import open_link
from gcs_magcal.sim import FaultConfig, SimVehicle
from gcs_magcal.upload.plan import make_plan, same_value
from gcs_magcal.upload.writer import write_plan

RESULTS = Path(__file__).resolve().parent / "results" / "upload_faults.md"
LEVELS = {
    "none": FaultConfig(),
    "10 % loss": FaultConfig(loss=0.1),
    "30 % loss, 30 % lost echoes, 20 % dup + reorder": FaultConfig(loss=0.3, lose_param_echo=0.3, duplicate=0.2,
                                                                   reorder=0.2),
}


def one_upload(autopilot: str, faults: FaultConfig, seed: int) -> dict:
    with SimVehicle(autopilot, seed=seed, faults=faults) as sim:
        port = sim.listen_tcp()
        sim.start()
        link = open_link(f"tcp:127.0.0.1:{port}")
        try:
            params = link.params.fetch_all()
            truth = sim.truth["compasses"]
            if autopilot == "px4":
                link.firmware = link.firmware.with_device_ids({c["instance"]: c["device_id"] for c in truth})
            plan = make_plan(link.firmware, params, {c["instance"]: Calibration.from_dict(c["calibration"])
                                                     for c in truth})
            sent = []
            original_set = link.params.set

            def counting_set(*args, **kwargs):
                result = original_set(*args, **kwargs)
                sent.append(result.attempts)
                return result

            link.params.set = counting_set
            with tempfile.TemporaryDirectory() as folder:
                start = time.monotonic()
                report = write_plan(link, plan, backup_dir=Path(folder))
                elapsed = time.monotonic() - start
            held = sim.params
            exact = all(same_value(held[c.name], c.new) for c in plan.changes)
            back = all(same_value(held[c.name], c.old) for c in plan.changes)
            return {"seconds": elapsed, "params": len(plan.changes), "param_sets": sum(sent),
                    "outcome": "exact" if exact and report.ok else "rolled back" if back and report.rolled_back
                    else "MISMATCH" if report.ok or report.rolled_back else "reported half-applied"}
        finally:
            link.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    command = f"python benchmarks/upload_faults.py --runs {args.runs}"
    lines = [header("Verified parameter upload under link faults", command),
             "| firmware | faults | runs | params | median s | max s | PARAM_SETs sent / param | outcomes |",
             "|---|---|---|---|---|---|---|---|"]
    for autopilot in ("ardupilot", "px4"):
        for name, faults in LEVELS.items():
            rows = [one_upload(autopilot, faults, seed) for seed in range(args.runs)]
            seconds = np.array([r["seconds"] for r in rows])
            per_param = sum(r["param_sets"] for r in rows) / sum(r["params"] for r in rows)
            outcomes = ", ".join(f"{o} {sum(r['outcome'] == o for r in rows)}" for o in
                                 sorted({r["outcome"] for r in rows}))
            lines.append(f"| {autopilot} | {name} | {len(rows)} | {rows[0]['params']} | {np.median(seconds):.1f} | "
                         f"{seconds.max():.1f} | {per_param:.2f} | {outcomes} |")
            print(lines[-1], flush=True)
    lines.append("\nTime is wall time of `write_plan` (read, backup, writes, dev-id saves, read-back), after the "
                 "parameter list was fetched. PARAM_SETs counts the link's attempts (each `params.set` call may "
                 "send twice). \"exact\" is checked on the simulator's own parameter store.")
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()

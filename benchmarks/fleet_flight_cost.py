"""Per-log CPU of the fleet analysis on real flight logs: one read and one replay of a flight.

    python benchmarks/fleet_flight_cost.py recordings/flight_box_A_trim.tlog \\
        recordings/flight_box_A_dataflash_trim.bin ../shared/datasets/ardupilot-sitl/flight_box_A.tlog

(writes benchmarks/results/fleet_flight_cost.md). Each log is analysed ``--runs`` times in this
process after one warm-up (the imports), the least CPU time kept. Beside it, the CPU of one plain
replay of the same log: what the analysis spent on top before it replayed a flight once (it
replayed it plain to learn that it was a flight, then again with the flight fit).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
RESULTS = HERE / "results" / "fleet_flight_cost.md"


def _replay_cpu(path: Path) -> float:
    from gcs_magcal.replay import replay

    started = time.process_time()
    replay(path)
    return time.process_time() - started


def main() -> None:
    from _machine import header

    from gcs_magcal.fleet.analysis import analyse_log
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", type=Path)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    text = header("fleet analysis, per-log CPU of a flight log",
                  "python benchmarks/fleet_flight_cost.py " + " ".join(sys.argv[1:]))
    analyse_log(args.logs[0], "warm-up")
    text += ("| log | MB | motion | analysis CPU s | one plain replay CPU s (no longer spent) |\n"
             "|---|---:|---|---:|---:|\n")
    for path in args.logs:
        results = [analyse_log(path, "h") for _ in range(args.runs)]
        cpu = min(r.log["cpu_seconds"] for r in results)
        plain = min(_replay_cpu(path) for _ in range(args.runs))
        text += (f"| `{path.name}` | {path.stat().st_size / 1e6:.1f} | {results[0].log.get('motion')} | "
                 f"{cpu:.2f} | {plain:.2f} |\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

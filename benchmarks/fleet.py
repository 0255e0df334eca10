"""Fleet compass health: detection on a simulated archive, throughput, 1 → 2 worker speed-up,
and every real recording of ../shared/datasets/ ending in a row.

Run: python benchmarks/fleet.py [--vehicles 200] [--flights 20] [--scaling-logs 400]
(writes benchmarks/results/fleet.md; the archive and databases go to /tmp, not the repo)

1. The archive: :func:`gcs_magcal.sim.fleet.write_archive` (N vehicles × M flights, one every
   2 days; kinds in turn: clean, step, clean, drift, interference, clean, failing, recalibrated;
   truth in ``truth.json``), written in 2 processes.
2. ``fleet ingest`` of the whole archive on a LocalCluster of 2 workers; then ``fleet report``.
   Detection: each vehicle's events against its truth. An event is **found** when the report
   has an event of the vehicle's class whose first flight after the change is within 2 flights
   of the truth's; a **false alarm** is any event on a clean vehicle (or a verdict other than
   ok). Recalibrated vehicles must show the recalibration and no event.
3. Scaling: the first ``--scaling-logs`` logs ingested into fresh databases with 1 worker, then
   2 workers, in this one run; the speed-up is of the analysis time (first task out → last
   result in; the cluster's start, ~3 s, is left out and reported).
4. ../shared/datasets/: ingested into its own database; every log's status listed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results" / "fleet.md"
WORK = Path("/tmp/gcs_magcal_bench/fleet")
DATASETS = ROOT.parent / "shared" / "datasets"
CLASSES = ("clean", "step", "drift", "interference", "failing", "recalibrated")


def _write_part(args: tuple[Path, int, int, int, int]) -> dict:
    from gcs_magcal.sim import fleet

    root, n_vehicles, n_flights, seed, part = args
    return fleet.write_archive(root / f"part{part}", n_vehicles, n_flights, seed, part=(part, 2))


def make_archive(root: Path, n_vehicles: int, n_flights: int, seed: int) -> dict:
    marker = root / "truth.json"
    if marker.exists():
        truth = json.loads(marker.read_text())
        if truth.get("shape") == [n_vehicles, n_flights, seed]:
            return truth
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    with ProcessPoolExecutor(2) as pool:
        parts = list(pool.map(_write_part, [(root, n_vehicles, n_flights, seed, p) for p in (0, 1)]))
    truth = {"shape": [n_vehicles, n_flights, seed], "field_ned_ut": parts[0]["field_ned_ut"],
             "tumble_s": parts[0]["tumble_s"], "hover_s": parts[0]["hover_s"], "vehicles": []}
    for part, t in enumerate(parts):
        (root / f"part{part}" / "truth.json").unlink()
        for v in t["vehicles"]:
            for log in v["logs"]:
                log["log"] = f"part{part}/{log['log']}"
            truth["vehicles"].append(v)
    marker.write_text(json.dumps(truth))
    return truth


def detected_class(compass: dict) -> str:
    kinds = [e["kind"] for e in compass["events"]]
    if kinds:
        return Counter(kinds).most_common(1)[0][0]
    if any(r.startswith("recalibrated between") for r in compass["reasons"]):
        return "recalibrated"
    return "none"


def judge_detection(report: dict, truth: dict, root: Path) -> dict:
    by_uid = {v["vehicle"].split(" uid ")[-1]: v for v in report["vehicles"] if " uid " in v["vehicle"]}
    confusion: Counter = Counter()
    found = missed = false_alarms = 0
    late: list[int] = []
    misses: list[str] = []
    for v in truth["vehicles"]:
        got = by_uid.get(f"{v['uid']:016x}")
        compass = got["compasses"][0] if got else {"events": [], "reasons": [], "verdict": "none", "history": []}
        cls = detected_class(compass)
        confusion[(v["kind"], cls)] += 1
        paths = [str(root / log["log"]) for log in v["logs"]]
        if v["kind"] == "clean":
            if compass["events"] or compass["verdict"] != "ok":
                false_alarms += 1
                misses.append(f"{v['name']} (clean): {compass['verdict']}, {compass['reasons']}")
            continue
        if v["kind"] == "recalibrated":
            ok = cls == "recalibrated"
            found, missed = found + ok, missed + (not ok)
            if not ok:
                misses.append(f"{v['name']} (recalibrated): {compass['reasons']}")
            continue
        hits = [e for e in compass["events"] if e["kind"] == v["kind"] and e["between"][1] in paths]
        offsets = [abs(paths.index(e["between"][1]) - v["event_flight"]) for e in hits]
        if offsets and min(offsets) <= 2:
            found += 1
            late.append(min(offsets))
        else:
            missed += 1
            misses.append(f"{v['name']} ({v['kind']} at flight {v['event_flight']}): {compass['reasons']}")
    return {"confusion": confusion, "found": found, "missed": missed, "false_alarms": false_alarms,
            "late": Counter(late), "misses": misses,
            "clean": sum(v["kind"] == "clean" for v in truth["vehicles"]),
            "events": sum(v["kind"] != "clean" for v in truth["vehicles"])}


def ingest_into(paths: list[Path], db: Path, workers: int) -> dict:
    from gcs_magcal.fleet.ingest import ingest

    db.unlink(missing_ok=True)
    return ingest(paths, db, workers=workers).to_json()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=200)
    parser.add_argument("--flights", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scaling-logs", type=int, default=400)
    parser.add_argument("--scaling-only", action="store_true",
                        help="only the 1 → 2 worker scaling, into results/fleet_scaling.md (a quiet moment)")
    args = parser.parse_args()
    from gcs_magcal.fleet.report import build, html_page
    from gcs_magcal.fleet.store import Store
    from gcs_magcal.sim import fleet as sim_fleet

    WORK.mkdir(parents=True, exist_ok=True)
    root = WORK / "archive"
    t0 = time.perf_counter()
    truth = make_archive(root, args.vehicles, args.flights, args.seed)
    n_logs = sum(len(v["logs"]) for v in truth["vehicles"])
    size_mb = sum(p.stat().st_size for p in root.rglob("*.tlog")) / 1e6
    print(f"archive: {n_logs} logs, {size_mb:.0f} MB ({time.perf_counter() - t0:.0f} s)", flush=True)
    load_start = os.getloadavg()[0]

    # scaling, first: 1 then 2 workers on the same logs, in this run
    subset_dir = WORK / "subset"
    shutil.rmtree(subset_dir, ignore_errors=True)
    subset = sorted(root.rglob("*.tlog"))[:args.scaling_logs]
    for p in subset:
        target = subset_dir / p.relative_to(root)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.link(p, target)
    scaling = {}
    for workers in (1, 2):
        scaling[workers] = ingest_into([subset_dir], WORK / f"scaling_{workers}.duckdb", workers)
        scaling[workers]["load"] = os.getloadavg()[0]
        print(f"{workers} worker(s): {scaling[workers]}", flush=True)
    with Store(WORK / "scaling_1.duckdb", read_only=True) as store:
        (cpu_per_log, wall_per_log) = store.db.execute("SELECT avg(cpu_seconds), avg(seconds) FROM logs").fetchone()
    if args.scaling_only:
        speedup = scaling[1]["analysis_seconds"] / scaling[2]["analysis_seconds"]
        text = header("fleet ingest scaling, 1 → 2 workers", f"python benchmarks/fleet.py --scaling-only "
                      f"--scaling-logs {args.scaling_logs}")
        text += (f"{len(subset)} logs of the simulated archive, ingested into fresh databases with 1 worker, then "
                 f"2, in this one run: 1 worker {scaling[1]['analysis_seconds']:.1f} s (load average "
                 f"{scaling[1]['load']:.1f} after), 2 workers {scaling[2]['analysis_seconds']:.1f} s (load "
                 f"{scaling[2]['load']:.1f}): **speed-up {speedup:.2f}×** (target ≥ 1.8×); load average "
                 f"{load_start:.2f} at the start on {os.cpu_count()} cores. Per log {cpu_per_log * 1e3:.0f} ms "
                 f"CPU, {wall_per_log * 1e3:.0f} ms wall in the task.\n")
        RESULTS.with_name("fleet_scaling.md").write_text(text)
        print(text)
        return

    # the whole archive on 2 workers
    full = ingest_into([root], WORK / "fleet.duckdb", 2)
    print(f"archive ingest: {full}", flush=True)
    t = time.perf_counter()
    with Store(WORK / "fleet.duckdb", read_only=True) as store:
        report = build(store)
        statuses = dict(store.db.execute("SELECT status, count(*) FROM logs GROUP BY status").fetchall())
    report_s = time.perf_counter() - t
    (WORK / "fleet.html").write_text(html_page(report))
    verdicts = Counter(c["verdict"] for v in report["vehicles"] for c in v["compasses"])
    det = judge_detection(report, truth, root)
    print(json.dumps({k: (dict(v) if isinstance(v, Counter) else v) for k, v in det.items() if k != "confusion"},
                     default=str)[:2000], flush=True)

    # the real recordings
    ds = ingest_into([DATASETS], WORK / "datasets.duckdb", 2)
    with Store(WORK / "datasets.duckdb", read_only=True) as store:
        ds_logs = store.query("SELECT path, kind, status, error, motion, identity, time_source, flight_id, "
                              "flight_role, seconds FROM logs ORDER BY path")
        ds_rows = dict(store.db.execute("SELECT hash, count(*) FROM compass_rows GROUP BY hash").fetchall())
        ds_hashes = dict(store.db.execute("SELECT path, hash FROM logs").fetchall())
        ds_report = build(store)

    speedup = scaling[1]["analysis_seconds"] / scaling[2]["analysis_seconds"]
    per_core = full["logs"]["ingested"] / full["analysis_seconds"] / 2
    text = header("fleet compass health", f"python benchmarks/fleet.py --vehicles {args.vehicles} --flights "
                  f"{args.flights} --scaling-logs {args.scaling_logs}")
    text += (f"Archive: {n_logs} tlogs ({args.vehicles} vehicles × {args.flights} flights, one every "
             f"{sim_fleet.FLIGHT_SPACING_DAYS:g} days from {sim_fleet.START.date()}), {size_mb:.0f} MB, written by "
             f"`gcs_magcal.sim.fleet` (real pymavlink MAVLink 2 framing; each log {sim_fleet.TUMBLE_S:g} s of "
             f"tumble + {sim_fleet.HOVER_S:g} s of hover at 8 → 30 A, mag at {sim_fleet.MAG_RATE_HZ:g} Hz, "
             f"~{size_mb * 1e3 / n_logs:.0f} kB). Events: a {sim_fleet.STEP_UT:g} µT step "
             f"({sim_fleet.STEP_UT * 10:g} mG) in the hard iron, a drift of {sim_fleet.DRIFT_UT_PER_FLIGHT:g} µT "
             f"a flight, motor interference from {sim_fleet.CLEAN_MG_PER_A:g} to "
             f"{sim_fleet.INTERFERENCE_MG_PER_A:g} mG/A, sensor noise ×{sim_fleet.FAILING_NOISE_FACTOR:g}, a stale "
             "calibration (offsets ~8 µT off) replaced by a good one; each on a flight between the 5th and the "
             "4th from last. Truth in the archive's `truth.json` only.\n\n")
    text += "### Detection\n\n"
    text += (f"**{det['found']} of {det['events']} injected events found within 2 flights** "
             f"(first flight after the change: "
             + ", ".join(f"{k} off: {n}" for k, n in sorted(det["late"].items())) + "); "
             f"**{det['false_alarms']} false alarms on {det['clean']} clean vehicles**. Verdicts: "
             + ", ".join(f"{verdicts[v]} {v}" for v in ("ok", "recalibrate", "inspect"))
             + f". Log statuses: {statuses}.\n\n")
    cols = [*CLASSES[1:], "none"]
    text += "Confusion (rows: the truth; columns: what the report says, the vehicle's main event):\n\n"
    text += "| truth \\ found | " + " | ".join(cols) + " |\n|---|" + "---:|" * len(cols) + "\n"
    for cls in CLASSES:
        text += f"| {cls} | " + " | ".join(str(det["confusion"][(cls, c)]) for c in cols) + " |\n"
    if det["misses"]:
        text += "\nMissed or false:\n\n" + "\n".join(f"- {m}" for m in det["misses"][:20]) + "\n"
    text += "\n### Throughput and scaling\n\n"
    text += (f"Whole archive, 2 workers: {full['logs']['ingested']} logs in {full['analysis_seconds']:.1f} s of "
             f"analysis ({full['seconds']:.1f} s with the cluster's start and the hashing), "
             f"**{per_core:.2f} logs/s per core**; report of the whole database in {report_s:.1f} s.\n\n"
             f"Scaling, {len(subset)} logs, same run: 1 worker {scaling[1]['analysis_seconds']:.1f} s "
             f"(load average {scaling[1]['load']:.1f} after), 2 workers {scaling[2]['analysis_seconds']:.1f} s "
             f"(load {scaling[2]['load']:.1f}): **speed-up {speedup:.2f}×** (target ≥ 1.8×). The load average "
             f"at the start was {load_start:.2f} on {os.cpu_count()} cores: other jobs shared them, so two "
             "workers did not get two cores to themselves; the per-log CPU time below is what does not "
             "depend on it.\n\n"
             f"Per log (1-worker run): {cpu_per_log * 1e3:.0f} ms CPU, {wall_per_log * 1e3:.0f} ms wall inside "
             "the task (replay, vehicle state, fresh fit, motor regression).\n\n")
    text += ("**One million logs on a 64-core Dask cluster** (estimate from the per-log cost): logs like "
             f"these take {cpu_per_log * 1e3:.0f} ms CPU, so 10⁶ of them are {cpu_per_log * 1e6 / 3600:.0f} "
             f"core-hours: **{cpu_per_log * 1e6 / 64 / 60:.0f} minutes** on 64 cores if the workers are "
             "busy all the time. Real flight logs cost more: the 3.5 MB SITL flights of ../shared/datasets take "
             + _flight_cost(ds_logs)
             + " The driver's share is small: hashing reads each file once (~1 GB/s), one DuckDB "
             "transaction a second writes hundreds of rows, and the result of a task is a few kB. At 64 "
             "workers and ~0.1 s a task the scheduler sees ~640 tasks/s, inside what one Dask scheduler "
             "handles (~5 000/s); for much shorter tasks, batch several logs per task.\n\n")
    text += "### ../shared/datasets/\n\n"
    text += (f"{ds['logs']['found']} logs found, {ds['logs']['ingested']} analysed, {ds['logs']['failed']} failed "
             f"(a row each, with the error): every real log ends in a row, none crashed the run. "
             f"{ds_report['logs']['flights']} flights: each tlog + DataFlash pair of one SITL flight "
             "is linked as one flight.\n\n")
    text += "| log | kind | status | motion | identity | time | flight role | compass rows | s |\n"
    text += "|---|---|---|---|---|---|---|---:|---:|\n"
    for log in ds_logs:
        name = Path(log["path"]).relative_to(DATASETS)
        rows = ds_rows.get(ds_hashes[log["path"]], 0)
        status = log["status"] if log["status"] == "ok" else f"{log['status']}: {log['error']}"
        text += (f"| `{name}` | {log['kind']} | {status} | {log['motion']} | {log['identity']} | "
                 f"{log['time_source']} | {log['flight_role']} | {rows} | {log['seconds']:.1f} |\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


def _flight_cost(logs: list[dict]) -> str:
    flights = [log["seconds"] for log in logs if log["motion"] == "flight" and log["seconds"]]
    if not flights:
        return "no flight log was analysed."
    mean = sum(flights) / len(flights)
    return (f"{mean:.0f} s each (one read, one replay and the flight fit), so an archive of real 3-minute flights "
            f"is ~{mean * 1e6 / 64 / 3600:.0f} hours for 10⁶ on 64 cores.")


if __name__ == "__main__":
    main()

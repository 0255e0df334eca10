"""Replay of a ~100 MB tlog vs a plain pymavlink ``recv_match`` loop over its magnetometer messages.

Run: python benchmarks/replay_speed.py [--size-mb 100] [--source TLOG]
(writes benchmarks/results/replay_speed.md; the generated tlog goes to /tmp, not the repo)

The tlog is a real recording (default: the ArduPilot SITL flight
``../shared/datasets/ardupilot-sitl/flight_box_A.tlog``, three compasses) concatenated with
itself and re-timed until it reaches the size, as a 2-hour flight log would look: the first copy
whole, with its parameter download, the following ones without PARAM_VALUEs (a flight log
downloads the parameters once), every record's tlog timestamp moved on so time runs forward.

Both sides run in their own process (so each one's peak RSS is its own) on the same file:

* **pymavlink**: ``mavutil.mavlink_connection(tlog).recv_match(type=[the magnetometer
  messages])`` until the end, counting the readings the session would get (the vehicle's
  messages with a non-zero field) — the least any replay built on pymavlink must do;
* **gcs-magcal replay**: ``gcs_magcal.replay.replay(tlog)`` — first pass, every event through
  the session (acceptance, coverage), the fit, the gate and the plan; its sample count is the
  session's readings (accepted and refused).

Target (issue 10): replay ≥ 20× faster, with the same sample count, memory bounded.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SOURCE = ROOT.parent / "shared" / "datasets" / "ardupilot-sitl" / "flight_box_A.tlog"
RESULTS = Path(__file__).resolve().parent / "results" / "replay_speed.md"
WORK = Path("/tmp/gcs_magcal_bench")
PARAM_VALUE = 22


def generate(source: Path, path: Path, size_bytes: int) -> int:
    """Concatenate and re-time ``source`` up to ``size_bytes``; returns the number of copies."""
    from gcs_magcal.link.tlog import _message_ids, _read_buffer, walk_records

    buf = _read_buffer(source)
    starts, lengths, _ = walk_records(buf)
    _, msgid = _message_ids(buf, starts)
    stamps = np.array([int(buf[s - 8:s].view(">u8")[0]) for s in starts.tolist()], np.int64)
    span = int(stamps[-1] - stamps[0]) + 1_000_000
    whole = np.ones(len(starts), bool)
    flight = msgid != PARAM_VALUE
    copies = 0
    with open(path, "wb") as out:
        while out.tell() < size_bytes:
            keep = whole if copies == 0 else flight
            shift = copies * span
            for s, n, t in zip(starts[keep].tolist(), lengths[keep].tolist(), stamps[keep].tolist(), strict=True):
                out.write((t + shift).to_bytes(8, "big") + buf[s:s + n].tobytes())
            copies += 1
    return copies


def pymavlink_loop(path: Path) -> dict:
    from pymavlink import mavutil

    from gcs_magcal.link.tlog import TlogLink

    target = TlogLink(path).target_system  # the vehicle's system id, as replay takes it
    types = ["RAW_IMU", "SCALED_IMU2", "SCALED_IMU3"]
    start, cpu = time.perf_counter(), time.process_time()
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    readings = messages = 0
    while (msg := conn.recv_match(type=types)) is not None:
        messages += 1
        first_imu = msg.get_type() != "RAW_IMU" or msg.id == 0  # RAW_IMU.id: which IMU (an extension field)
        if msg.get_srcSystem() == target and (msg.xmag or msg.ymag or msg.zmag) and first_imu:
            readings += 1
    return {"seconds": time.perf_counter() - start, "cpu_s": time.process_time() - cpu, "samples": readings,
            "messages": messages}


def gcs_magcal_replay(path: Path) -> dict:
    from gcs_magcal.replay import replay
    from gcs_magcal.session.machine import CalibrationSession

    final = {"s": 0.0, "cpu_s": 0.0}
    final_fit = CalibrationSession._final_fit

    def timed_final_fit(self: CalibrationSession) -> None:  # the end: fit, rotation check, gate, plan
        t, c = time.perf_counter(), time.process_time()
        final_fit(self)
        final["s"] += time.perf_counter() - t
        final["cpu_s"] += time.process_time() - c

    CalibrationSession._final_fit = timed_final_fit
    start, cpu = time.perf_counter(), time.process_time()
    session, _ = replay(path)
    seconds, cpu_s = time.perf_counter() - start, time.process_time() - cpu
    readings = sum(t.n_readings for t in session.tracks.values()) + sum(session.rejected.values())
    accepted = sum(t.n_samples for t in session.tracks.values())
    return {"seconds": seconds, "cpu_s": cpu_s, "final_s": final["s"], "final_cpu_s": final["cpu_s"],
            "samples": readings, "accepted": accepted,
            "state": session.state.value,
            "kept": sum(t.coverage.n_kept for t in session.tracks.values())}


def _child(kind: str, path: Path) -> None:
    result = (pymavlink_loop if kind == "pymavlink" else gcs_magcal_replay)(path)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def _run(kind: str, path: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", kind, str(path)], check=True, capture_output=True,
                         text=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size-mb", type=float, default=100.0)
    parser.add_argument("--source", type=Path, default=DEFAULT_SOURCE)
    parser.add_argument("--child", nargs=2, metavar=("KIND", "TLOG"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args.child[0], Path(args.child[1]))
        return
    WORK.mkdir(parents=True, exist_ok=True)
    path = WORK / "replay_speed.tlog"
    copies = generate(args.source, path, int(args.size_mb * 1e6))
    size_mb = path.stat().st_size / 1e6
    print(f"generated {size_mb:.1f} MB ({copies} copies of {args.source.name})", flush=True)
    ours = _run("replay", path)
    print(f"replay: {ours}", flush=True)
    base = _run("pymavlink", path)
    print(f"pymavlink: {base}", flush=True)
    ratio = base["seconds"] / ours["seconds"]
    cpu_ratio = base["cpu_s"] / ours["cpu_s"]
    text = header("replay speed", f"python benchmarks/replay_speed.py --size-mb {args.size_mb:g}")
    text += (f"File: {size_mb:.1f} MB tlog (`/tmp`), {copies} copies of `{args.source.name}` (real ArduPilot "
             f"SITL flight, 3 compasses), re-timed, with one parameter download. Each side ran in its own "
             f"process on the same file (page cache warm).\n\n"
             "| reader | time s | CPU s | samples | peak RSS MB |\n|---|---:|---:|---:|---:|\n"
             f"| pymavlink `recv_match` loop over the magnetometer messages | {base['seconds']:.2f} | "
             f"{base['cpu_s']:.2f} | {base['samples']:,} | {base['peak_rss_mb']:.0f} |\n"
             f"| `gcs_magcal.replay.replay` (read, session, fit, gate, plan) | {ours['seconds']:.2f} | "
             f"{ours['cpu_s']:.2f} | {ours['samples']:,} | {ours['peak_rss_mb']:.0f} |\n"
             f"| … of which reading the file and every sample through the session | "
             f"{ours['seconds'] - ours['final_s']:.2f} | {ours['cpu_s'] - ours['final_cpu_s']:.2f} | | |\n"
             f"| … of which the end: final fit, mount-rotation check, gate, plan | {ours['final_s']:.2f} | "
             f"{ours['final_cpu_s']:.2f} | | |\n\n"
             f"**Speed-up: {ratio:.1f}×** in wall time, **{cpu_ratio:.1f}×** in CPU time (target ≥ 20×; on a "
             f"loaded machine the wall time also counts the waits for a core, CPU time the work done); "
             f"reading and session alone: {base['seconds'] / (ours['seconds'] - ours['final_s']):.1f}× wall, "
             f"{base['cpu_s'] / (ours['cpu_s'] - ours['final_cpu_s']):.1f}× CPU. Sample counts "
             f"{'agree' if base['samples'] == ours['samples'] else 'DIFFER'}; the session accepted "
             f"{ours['accepted']:,} of them (the others repeat a timestamp or come before the calibration "
             f"is known) and kept {ours['kept']:,} for the fit; it ended in {ours['state']}.\n\n"
             "The reader walks the file in 4 MB stretches; its peak RSS counts the memory-mapped file's pages "
             "(file-backed, given back under pressure) and the session's own per-sample records (every "
             "accepted sample with its time, every attitude, in growing numpy arrays: 32 and 40 bytes "
             "each). The final fit takes an evenly spread subset of at most "
             "`SessionConfig.final_fit_max_samples` samples per compass, the mount-rotation check about "
             "3000.\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

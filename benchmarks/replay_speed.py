"""Replay of a ~100 MB tlog vs a plain pymavlink ``recv_match`` loop over its magnetometer messages.

Run: python benchmarks/replay_speed.py [--size-mb 100] [--source TLOG] [--runs 3]
(writes benchmarks/results/replay_speed.md; the generated tlog goes to /tmp, not the repo)

The tlog is a real recording (default: the ArduPilot SITL flight
``../shared/datasets/ardupilot-sitl/flight_box_A.tlog``, three compasses) concatenated with
itself and re-timed until it reaches the size, as a 2-hour flight log would look: the first copy
whole, with its parameter download, the following ones without PARAM_VALUEs (a flight log
downloads the parameters once), every record's tlog timestamp and the vehicle's own clock in it
(``time_boot_ms`` / ``time_usec``, the frame's CRC recomputed) moved on, so both clocks run
forward as in one long flight.

Both sides run in their own process (so each one's peak RSS is its own) on the same file, with
their imports done before the clock starts (the loop imports mavutil; replay first replays the
source file once, for the modules it imports on first use):

* **pymavlink**: ``mavutil.mavlink_connection(tlog).recv_match(type=[the magnetometer
  messages])`` until the end, counting the readings the session would get (the vehicle's
  messages with a non-zero field) — the least any replay built on pymavlink must do;
* **gcs-magcal replay**: ``gcs_magcal.replay.replay(tlog)`` — first pass, every event through
  the session (acceptance, coverage), the fit, the gate and the plan; its sample count is the
  session's readings (accepted and refused).

Target (issue 10): replay ≥ 20× faster, with the same sample count, memory bounded.

``--continuous`` (issue 22) uses instead ONE continuous two-hour tumble at 100 Hz, three
compasses, written by the simulated fleet's log writer (:func:`gcs_magcal.sim.fleet.write_log`:
the simulator's chip model and ArduPilot compass pipeline, pymavlink framing): ~100 MB where
every sample is new, so coverage thinning cannot lean on repeats
(results in ``benchmarks/results/replay_speed_continuous.md``).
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


def _time_fields(buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
                 msgid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per record: byte offset of its vehicle clock field in the frame (−1: none), its width
    (4: time_boot_ms, 8: time_usec) and its unit in µs."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from gcs_magcal.logs.records import payload_dtype

    where = np.full(len(starts), -1, np.int64)
    width = np.zeros(len(starts), np.int64)
    unit_us = np.zeros(len(starts), np.int64)
    for mid in np.unique(msgid).tolist():
        cls = mavlink2.mavlink_map.get(mid)
        fields = payload_dtype(cls).fields if cls is not None else {}
        name = next((f for f in ("time_usec", "time_boot_ms") if f in fields), None)
        if name is None:
            continue
        mine = msgid == mid
        v2 = buf[starts[mine]] == 0xFD
        payload_len = buf[starts[mine] + 1].astype(np.int64)
        offset = fields[name][1]
        size = fields[name][0].itemsize
        present = payload_len >= offset + size  # MAVLink 2 trims a payload's trailing zeros
        where[np.flatnonzero(mine)[present]] = (np.where(v2, 10, 6) + offset)[present]
        width[mine], unit_us[mine] = size, 1 if name == "time_usec" else 1000
    return where, width, unit_us


def generate(source: Path, path: Path, size_bytes: int) -> int:
    """Concatenate ``source`` up to ``size_bytes``, each copy re-timed on both clocks: the tlog's
    timestamps and the vehicle's own (``time_boot_ms`` / ``time_usec``, CRCs recomputed), so the
    copies follow one another as one long flight would; only the first keeps its parameter
    download. Returns the number of copies."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from gcs_magcal.logs.records import message_ids, read_buffer, walk_records, x25_crc

    buf = read_buffer(source)
    starts, lengths, _ = walk_records(buf)
    v2, msgid = message_ids(buf, starts)
    if (buf[starts[v2] + 2] & 1).any():
        raise SystemExit(f"{source} has signed frames: re-timing them would break their signatures")
    stamps = np.array([int(buf[s - 8:s].view(">u8")[0]) for s in starts.tolist()], np.int64)
    where, width, unit_us = _time_fields(buf, starts, lengths, msgid)
    vehicle_us = np.array([int.from_bytes(buf[s + w:s + w + n].tobytes(), "little") * u if w >= 0 else 0
                           for s, w, n, u in zip(starts.tolist(), where.tolist(), width.tolist(), unit_us.tolist(),
                                                 strict=True)], np.int64)
    span = max(int(stamps[-1] - stamps[0]), int(vehicle_us.max() - vehicle_us[where >= 0].min())) + 1_000_000
    span -= span % 1000  # whole milliseconds, for time_boot_ms
    copies = 0
    with open(path, "wb") as out:
        while out.tell() < size_bytes:
            keep = np.ones(len(starts), bool) if copies == 0 else msgid != PARAM_VALUE
            s, n, t = starts[keep], lengths[keep], stamps[keep]
            rec_at = np.concatenate([[0], np.cumsum(n + 8)[:-1]])  # record offsets in this copy
            copy = np.concatenate([buf[a - 8:a + b] for a, b in zip(s.tolist(), n.tolist(), strict=True)])
            shift = copies * span
            copy[rec_at[:, None] + np.arange(8)] = ((t + shift)[:, None] >> (56 - 8 * np.arange(8))) & 0xFF
            timed = np.flatnonzero(where[keep] >= 0)
            for w in (4, 8):
                sel = timed[width[keep][timed] == w]
                at = rec_at[sel] + 8 + where[keep][sel]
                raw = copy[at[:, None] + np.arange(w)].astype(np.uint64)
                value = (raw << (8 * np.arange(w, dtype=np.uint64))).sum(axis=1)
                value += np.uint64(shift) // unit_us[keep][sel].astype(np.uint64)
                copy[at[:, None] + np.arange(w)] = (value[:, None] >> (8 * np.arange(w, dtype=np.uint64))) & 0xFF
            frames = rec_at[timed] + 8
            for mid, length in {(int(a), int(b)) for a, b in zip(msgid[keep][timed], n[timed], strict=True)}:
                sel = frames[(msgid[keep][timed] == mid) & (n[timed] == length)]
                rows = copy[sel[:, None] + np.arange(length)]
                crc = x25_crc(rows[:, 1:], np.full(len(sel), length - 3), mavlink2.mavlink_map[mid].crc_extra)
                copy[sel + length - 2], copy[sel + length - 1] = crc & 0xFF, crc >> 8
            out.write(copy.tobytes())
            copies += 1
    return copies


CONTINUOUS_S = 7200.0
CONTINUOUS_HZ = 100.0


def generate_continuous(path: Path) -> None:
    """One continuous two-hour tumble at 100 Hz, three compasses (cached: written once)."""
    import datetime as dt

    from gcs_magcal.geomag import earth_field
    from gcs_magcal.sim import fleet
    from gcs_magcal.sim.truth import generate_truth

    if path.exists() and path.with_suffix(".done").exists():
        return
    start = dt.datetime(2026, 12, 1, 10, 0, tzinfo=dt.UTC)
    truth = generate_truth("ardupilot", 22, date=start.date())
    params = {k: v for spec in truth["compasses"] for k, v in spec["current_params"].items()}
    field = earth_field(47.397742, 8.545594, 488.0, start.date())
    plan = fleet.VehiclePlan(sysid=1, uid=0x5349_4D00_0000_2222, kind="clean", event_flight=None, seed=22)
    fleet.write_log(path, plan, truth["compasses"], params, start, field.ned_ut, (47.397742, 8.545594, 488.0),
                    seed=22, tumble_s=CONTINUOUS_S, hover_s=0.0, rate_hz=CONTINUOUS_HZ)
    path.with_suffix(".done").write_text("")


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


def gcs_magcal_replay(path: Path, warm_up: Path) -> dict:
    from gcs_magcal.replay import replay
    from gcs_magcal.session.machine import CalibrationSession

    replay(warm_up)  # the modules a replay imports on first use, as the loop imports mavutil first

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


def _child(kind: str, path: Path, warm_up: Path) -> None:
    result = pymavlink_loop(path) if kind == "pymavlink" else gcs_magcal_replay(path, warm_up)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def _run(kind: str, path: Path, warm_up: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", kind, str(path), str(warm_up)], check=True,
                         capture_output=True,
                         text=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _cpu_list(runs: list[dict]) -> str:
    return ", ".join(f"{r['cpu_s']:.2f}" for r in runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size-mb", type=float, default=100.0)
    parser.add_argument("--source", type=Path, default=DEFAULT_SOURCE)
    parser.add_argument("--runs", type=int, default=3, help="runs of each side (the median is reported)")
    parser.add_argument("--continuous", action="store_true",
                        help="one continuous two-hour 100 Hz tumble instead of copies of a real file")
    parser.add_argument("--child", nargs=3, metavar=("KIND", "TLOG", "WARM_UP"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args.child[0], Path(args.child[1]), Path(args.child[2]))
        return
    WORK.mkdir(parents=True, exist_ok=True)
    if args.continuous:
        path = WORK / "replay_speed_continuous.tlog"
        generate_continuous(path)
        copies = 1
        print(f"continuous tumble: {path.stat().st_size / 1e6:.1f} MB", flush=True)
    else:
        path = WORK / "replay_speed.tlog"
        copies = generate(args.source, path, int(args.size_mb * 1e6))
    size_mb = path.stat().st_size / 1e6
    print(f"generated {size_mb:.1f} MB ({copies} copies of {args.source.name})", flush=True)
    runs: dict[str, list[dict]] = {"replay": [], "pymavlink": []}
    for _ in range(args.runs):  # interleaved, so a change in the machine's speed hits both sides
        for kind in runs:
            runs[kind].append(_run(kind, path, args.source))
            print(f"{kind}: {runs[kind][-1]}", flush=True)
    ours = sorted(runs["replay"], key=lambda r: r["cpu_s"])[len(runs["replay"]) // 2]  # the median run
    base = sorted(runs["pymavlink"], key=lambda r: r["cpu_s"])[len(runs["pymavlink"]) // 2]
    ratio = base["seconds"] / ours["seconds"]
    cpu_ratio = base["cpu_s"] / ours["cpu_s"]
    if args.continuous:
        text = header("replay speed, one continuous tumble",
                      f"python benchmarks/replay_speed.py --continuous --runs {args.runs}")
        text += (f"File: {size_mb:.1f} MB tlog (`/tmp`), ONE continuous {CONTINUOUS_S / 3600:g}-hour tumble at "
                 f"{CONTINUOUS_HZ:g} Hz, 3 compasses (RAW_IMU, SCALED_IMU2, SCALED_IMU3), ATTITUDE at 10 Hz, one "
                 "parameter download, written by `gcs_magcal.sim.fleet.write_log` (the simulator's chip model "
                 "and ArduPilot compass pipeline, pymavlink framing, noise 0.3–0.6 µT): every sample is new, "
                 "nothing repeats. ")
    else:
        text = header("replay speed", f"python benchmarks/replay_speed.py --size-mb {args.size_mb:g} "
                                      f"--runs {args.runs}")
        text += (f"File: {size_mb:.1f} MB tlog (`/tmp`), {copies} copies of `{args.source.name}` (real ArduPilot "
                 f"SITL flight, 3 compasses), re-timed on the tlog's and the vehicle's clocks, with one parameter "
                 f"download. ")
    text += ("Each side ran in its own process on the same file (page cache warm), its imports done "
             f"before the clock started, {args.runs} times, interleaved; the table gives each side's median "
             f"run (by CPU time). All runs' CPU s: pymavlink "
             f"{_cpu_list(runs['pymavlink'])}; replay {_cpu_list(runs['replay'])}.\n\n"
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
             f"is known); {ours['kept']:,} were kept by coverage thinning (what measures coverage: the fit takes "
             f"every distinct sample, evenly spread); it ended in {ours['state']}.\n\n"
             "The reader walks the file once, in 4 MB stretches, and keeps what the walk found for the second "
             "pass (9 bytes a record); its peak RSS counts the memory-mapped file's pages "
             "(file-backed, given back under pressure) and the session's own per-sample records (every "
             "accepted sample with its time, every attitude, in growing numpy arrays: 32 and 40 bytes "
             "each). The final fit takes an evenly spread subset of at most "
             "`SessionConfig.final_fit_max_samples` samples per compass, the mount-rotation check about "
             "3000.\n")
    results = RESULTS.with_name("replay_speed_continuous.md") if args.continuous else RESULTS
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

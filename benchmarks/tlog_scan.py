"""Fast tlog scanner vs a plain pymavlink ``recv_match`` loop over the same 100 MB tlog.

Run: python benchmarks/tlog_scan.py [--size-mb 100]   (writes benchmarks/results/tlog_scan.md;
the generated tlog goes to /tmp, not the repo)

The tlog holds a calibration session's traffic at ArduPilot-like rates (RAW_IMU, SCALED_IMU2/3
at 50 Hz, ATTITUDE 10 Hz, positions 2 Hz, heartbeat, and unwanted SYS_STATUS/VFR_HUD/
SERVO_OUTPUT_RAW/RC_CHANNELS) with a parameter list at the start. 600 distinct seconds are
packed with pymavlink, then repeated with fresh timestamps up to the size. Both readers pull
the same message types; their counts are checked against each other.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

from gcs_magcal.link.tlog import TlogLink
from gcs_magcal.logs.records import SCAN_TYPES, scan_tlog, walk_records

T0_US = 1_765_000_000_000_000
RESULTS = Path(__file__).resolve().parent / "results" / "tlog_scan.md"


def _second(mav: mavlink2.MAVLink, rng: np.random.Generator, s: int) -> list[bytes]:
    out = [mav.heartbeat_encode(2, 3, 81, 0, 3).pack(mav)]
    for k in range(50):
        t_ms = s * 1000 + 20 * k
        m = rng.integers(-600, 600, 9).tolist()
        out.append(mav.raw_imu_encode(t_ms * 1000, *rng.integers(-1000, 1000, 6).tolist(), *m[:3], 0, 0).pack(mav))
        out.append(mav.scaled_imu2_encode(t_ms, *rng.integers(-1000, 1000, 6).tolist(), *m[3:6], 3500).pack(mav))
        out.append(mav.scaled_imu3_encode(t_ms, *rng.integers(-1000, 1000, 6).tolist(), *m[6:], 3500).pack(mav))
        if k % 5 == 0:
            out.append(mav.attitude_encode(t_ms, *rng.normal(size=6).tolist()).pack(mav))
            out.append(mav.servo_output_raw_encode(t_ms * 1000, 0, *[1500] * 8).pack(mav))
        if k % 10 == 0:
            out.append(mav.rc_channels_encode(t_ms, 16, *[1500] * 18, 255).pack(mav))
        if k % 12 == 0:
            out.append(mav.vfr_hud_encode(0.0, 0.0, 90, 0, 488.0, 0.0).pack(mav))
        if k % 25 == 0:
            out.append(mav.global_position_int_encode(t_ms, 473977420, 85455940, 488000, 0, 0, 0, 0, 9000).pack(mav))
            gps = mav.gps_raw_int_encode(t_ms * 1000, 3, 473977420, 85455940, 488000, 100, 100, 0, 0, 12)
            out.append(gps.pack(mav))
            out.append(mav.sys_status_encode(*[0] * 13).pack(mav))
    return out


def generate(path: Path, size_bytes: int, seconds: int = 600) -> int:
    """Write the benchmark tlog; returns its number of records."""
    rng = np.random.default_rng(0)
    mav = mavlink2.MAVLink(None, 1, 1)
    frames = [mav.param_value_encode(f"PARAM_{i:04d}".encode(), float(i), 9, 400, i).pack(mav) for i in range(400)]
    for s in range(seconds):
        frames.extend(_second(mav, rng, s))
    block = bytearray()
    stamp_at = []
    for frame in frames:
        stamp_at.append(len(block))
        block += b"\0" * 8 + frame
    per_block = len(frames)
    repeats = max(1, -(-size_bytes // len(block)))  # at least size_bytes
    data = np.frombuffer(bytes(block) * repeats, np.uint8).copy()
    offsets = (np.arange(repeats)[:, None] * len(block) + np.array(stamp_at)[None, :]).reshape(-1)
    stamps = (T0_US + np.arange(len(offsets), dtype=np.uint64) * 5000).astype(">u8")
    data[(offsets[:, None] + np.arange(8)[None, :]).reshape(-1)] = stamps.view(np.uint8)
    data.tofile(path)
    return per_block * repeats


def pymavlink_loop(path: Path) -> dict[str, int]:
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    counts: dict[str, int] = {}
    wanted = list(SCAN_TYPES)
    while (msg := conn.recv_match(type=wanted)) is not None:
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size-mb", type=float, default=100.0)
    args = parser.parse_args()
    path = Path("/tmp/gcs_magcal_bench/tlog_scan.tlog")
    path.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    records = generate(path, int(args.size_mb * 1e6))
    gen_s = time.perf_counter() - t
    size = path.stat().st_size
    print(f"generated {size / 1e6:.1f} MB, {records} records in {gen_s:.1f} s", flush=True)

    scan_times = []
    for _ in range(3):
        t = time.perf_counter()
        scan = scan_tlog(path)
        scan_times.append(time.perf_counter() - t)
    scan_s = min(scan_times)
    scan_counts = {k: len(v["t_us"]) for k, v in scan.messages.items() if len(v["t_us"])}
    wanted_n = sum(scan_counts.values())
    print(f"scan_tlog: {scan_s:.2f} s", flush=True)

    # A damaged copy takes the careful resynchronising walk: 20 random bytes overwritten,
    # 10 frames' length bytes changed and 5 bursts of 7 junk bytes inserted.
    damaged = path.with_name("tlog_scan_damaged.tlog")
    data = np.fromfile(path, np.uint8)
    rng = np.random.default_rng(1)
    data[rng.integers(0, len(data), 20)] = rng.integers(0, 256, 20)
    starts, _, _ = walk_records(data)
    data[rng.choice(starts, 10, replace=False) + 1] ^= 0x40
    cuts = np.sort(rng.choice(starts[1:] - 8, 5, replace=False))
    data = np.insert(data, np.repeat(cuts, 7), rng.integers(0, 256, 35).astype(np.uint8))
    data.tofile(damaged)
    damaged_times = []
    for _ in range(2):
        t = time.perf_counter()
        damaged_scan = scan_tlog(damaged)
        damaged_times.append(time.perf_counter() - t)
    damaged_s = min(damaged_times)
    damaged_n = sum(len(v["t_us"]) for v in damaged_scan.messages.values())
    print(f"scan_tlog damaged: {damaged_s:.2f} s", flush=True)

    t = time.perf_counter()
    replay = TlogLink(path)
    sub = replay.subscribe(set(SCAN_TYPES), maxsize=1_000_000)
    replay_n = 0
    replay_limit = 200_000  # replay decodes every frame in Python: time a slice, not the whole file
    while replay_n < replay_limit and sub.get() is not None:
        replay_n += 1
    replay_s = time.perf_counter() - t
    replayed_records = replay._next
    print(f"TlogLink: {replay_n} messages in {replay_s:.2f} s", flush=True)

    t = time.perf_counter()
    pm_counts = pymavlink_loop(path)
    pm_s = time.perf_counter() - t
    print(f"pymavlink recv_match: {pm_s:.1f} s", flush=True)
    agree = pm_counts == scan_counts

    mb = size / 1e6
    rows = [
        ("scan_tlog (numpy)", scan_s, mb / scan_s, records / scan_s, wanted_n / scan_s),
        ("scan_tlog, damaged copy (careful walk)", damaged_s, mb / damaged_s, records / damaged_s,
         damaged_n / damaged_s),
        ("pymavlink recv_match loop", pm_s, mb / pm_s, records / pm_s, sum(pm_counts.values()) / pm_s),
    ]
    text = header("tlog scan throughput", f"python benchmarks/tlog_scan.py --size-mb {args.size_mb:g}")
    text += (f"File: {mb:.1f} MB generated tlog (`/tmp`), {records:,} records; wanted types "
             f"{', '.join(SCAN_TYPES)} = {wanted_n:,} messages. Scanner time is the best of 3 runs "
             f"(page cache warm for both readers).\n\n"
             "| reader | time s | MB/s | records/s | wanted msgs/s |\n|---|---:|---:|---:|---:|\n")
    for name, sec, mbs, rps, wps in rows:
        text += f"| {name} | {sec:.2f} | {mbs:,.1f} | {rps:,.0f} | {wps:,.0f} |\n"
    text += (f"\n**Speed-up: {pm_s / scan_s:.0f}×** (target ≥ 20×). Per-type counts of both readers "
             f"{'agree' if agree else 'DIFFER: ' + repr((scan_counts, pm_counts))}. On the damaged copy "
             f"the scanner kept {damaged_n:,} wanted messages, skipped {damaged_scan.walk.skipped_bytes} bytes "
             f"in {damaged_scan.walk.resyncs} resynchronisations and rejected "
             f"{sum(damaged_scan.bad_crc.values())} frames by CRC.\n\n"
             f"For reference, the replay link (`TlogLink`, full pymavlink decode of each frame, dispatch to "
             f"a subscription) delivered {replay_n:,} wanted messages from {replayed_records:,} records in "
             f"{replay_s:.2f} s = {replayed_records / replay_s:,.0f} records/s.\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

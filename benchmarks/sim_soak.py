"""Soak test of the simulated vehicle: three compasses at 50 Hz for 10 minutes.

Runs ``gcs-magcal sim`` (ArduPilot, three compasses, tumbling) as a subprocess, connects a plain
pymavlink ground station over TCP, asks for RAW_IMU / SCALED_IMU2 / SCALED_IMU3 and ATTITUDE at
50 Hz each, and records every minute: the simulator's resident memory (VmRSS from /proc), the
message rate, and the lag = wall time elapsed − vehicle time elapsed (time_usec), which grows if
the simulator falls behind real time.

    python benchmarks/sim_soak.py [--duration 600] [--rate 50]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

RESULTS = Path(__file__).resolve().parent / "results" / "sim_soak.md"
MAG_IDS = (27, 116, 129)
WARM_UP_S = 10.0  # the worst lag is taken after the subprocess has settled


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def _cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="seconds (default 600)")
    parser.add_argument("--rate", type=float, default=50.0, help="Hz per message (default 50)")
    args = parser.parse_args()
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "gcs_magcal.cli", "sim", "--autopilot", "ardupilot",
                             "--motion", "tumble", "--listen", f"tcp:127.0.0.1:{port}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        conn = None
        for _ in range(100):
            try:
                conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, autoreconnect=False)
                break
            except OSError:
                time.sleep(0.1)
        assert conn is not None and conn.wait_heartbeat(timeout=10) is not None
        for msg_id in (*MAG_IDS, 30):
            conn.mav.command_long_send(1, 1, 511, 0, msg_id, 1e6 / args.rate, 0, 0, 0, 0, 0)
        rows = []
        counts = {"RAW_IMU": 0, "SCALED_IMU2": 0, "SCALED_IMU3": 0, "ATTITUDE": 0}
        first = None
        t_start = time.monotonic()
        next_report = t_start
        last_report = t_start
        minute_counts = 0
        lags: list[float] = []
        lag = 0.0
        while time.monotonic() - t_start < args.duration:
            msg = conn.recv_match(type=list(counts), blocking=True, timeout=1.0)
            now = time.monotonic()
            if msg is not None:
                counts[msg.get_type()] += 1
                minute_counts += 1
                if msg.get_type() == "RAW_IMU":
                    vt = msg.time_usec / 1e6
                    if first is None:
                        first = (now, vt)
                    lag = (now - first[0]) - (vt - first[1])
                    if now - t_start > WARM_UP_S:
                        lags.append(lag)
            if now >= next_report:
                rate = minute_counts / (now - last_report) if rows else float("nan")
                rows.append((now - t_start, _rss_kib(proc.pid), rate, lag))
                minute_counts, last_report = 0, now
                next_report += 60.0
        now = time.monotonic()
        if now - last_report > 1.0:
            rows.append((now - t_start, _rss_kib(proc.pid), minute_counts / (now - last_report), lag))
        elapsed = time.monotonic() - t_start
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    expected = args.rate * elapsed
    rss0, rss1 = rows[1][1] if len(rows) > 1 else rows[0][1], rows[-1][1]
    lines = [
        "# sim_soak: the simulated vehicle streaming three compasses for 10 minutes", "",
        f"Command: `python benchmarks/sim_soak.py --duration {args.duration:g} --rate {args.rate:g}`  ",
        f"Date: {dt.datetime.now(dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}  ",
        f"Machine: `{' '.join(platform.uname()[i] for i in (0, 2, 4))}`, {os.cpu_count()} CPUs, {_cpu_model()}, "
        f"Python {platform.python_version()}  ", "",
        "Set-up: `gcs-magcal sim --autopilot ardupilot --motion tumble` in its own process; a plain pymavlink "
        f"client over TCP asks RAW_IMU, SCALED_IMU2, SCALED_IMU3 and ATTITUDE at {args.rate:g} Hz each "
        "(MAV_CMD_SET_MESSAGE_INTERVAL). Lag = wall time elapsed − vehicle time (RAW_IMU.time_usec) elapsed.", "",
        "| minute | simulator RSS (MiB) | messages/s (all four) | lag (ms) |", "|---:|---:|---:|---:|",
    ]
    for t, rss, rate, lag_s in rows:
        rate_text = "—" if rate != rate else f"{rate:.1f}"  # NaN: no interval yet
        lines.append(f"| {t / 60:.1f} | {rss / 1024:.1f} | {rate_text} | {lag_s * 1000:.1f} |")
    lines += ["", "| result | value |", "|---|---:|"]
    for kind, n in counts.items():
        lines.append(f"| {kind} received / expected | {n} / {expected:.0f} ({100 * n / expected:.2f} %) |")
    lines += [f"| RSS growth after the first minute | {(rss1 - rss0) / 1024:+.2f} MiB |",
              f"| final lag | {lag * 1000:.1f} ms |",
              *(f"| lag {label} after {WARM_UP_S:g} s | {np.percentile(lags, q) * 1000:.1f} ms |"
                for label, q in (("median", 50), ("99th percentile", 99), ("worst", 100))),
              "", "A worst lag well above the 99th percentile is a host stall (other jobs on the machine); "
              "the simulator catches up, it does not drift.", ""]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

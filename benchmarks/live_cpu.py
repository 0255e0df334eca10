"""CPU used by a live ``calibrate`` session against the simulated vehicle, terminal view on.

Run: python benchmarks/live_cpu.py [--speed 2] [--runs 3] [--profile FILE.prof]
(writes benchmarks/results/live_cpu.md)

``gcs-magcal sim --speed 2`` (ArduPilot, three compasses, tumbling) runs in one process;
``gcs-magcal calibrate tcp:…`` in another, its stdin and stdout on a pseudo-terminal so the rich
terminal view draws live as for a pilot (the 100 Hz of vehicle time per compass the runner asks
for). The session runs to its end (the coach says every compass is covered, the report, "no"
to the upload). The CPU time of the calibrate process (user + system, from ``wait4``) over its
wall time is the share of one core it used. The samples each compass sent (the report's
``samples_received``) are counted too: a share that falls because fewer samples arrived (a
loaded machine slows the simulator) is not a saving. Each thread's CPU is read from
``/proc/PID/task`` while the session runs, in the order the threads start (main, tlog flush,
MAVLink receiver, heartbeat, then the parameter-read ticker and the terminal view). The machine
is shared, so a run is repeated and the median reported. ``--profile`` runs it once under
cProfile instead (the main thread only).

Target (issue 10): < 25 % of one core (it was 49 %: 12.7 s CPU in 25.7 s; 45 % before the live
fit was scheduled on new information and the terminal view bounded to 4 redraws a second; 27 %
before the receiver read in bursts and the per-sample path ran on plain floats).
"""

from __future__ import annotations

import argparse
import json
import os
import pty
import select
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results" / "live_cpu.md"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _thread_cpu_s(pid: int, seen: dict[int, float]) -> None:
    """Each thread's user + system CPU (s) so far, into ``seen`` (a thread that ended keeps its last)."""
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        seen[int(tid)] = (int(fields[11]) + int(fields[12])) / tick


def _samples_received(tmp: Path, before: set[Path]) -> list[int]:
    """Per compass, the samples the session received (the report of the session folder it made)."""
    for folder in sorted(set(tmp.iterdir()) - before):
        report = folder / "report.json"
        if report.exists():
            return [int(c.get("samples_received", 0)) for c in json.loads(report.read_text())["compasses"]]
    return []


def run(speed: float, profile: Path | None, tmp: Path, timeout_s: float = 240.0) -> dict:
    port = _free_port()
    sim = subprocess.Popen([sys.executable, "-m", "gcs_magcal.cli", "sim", "--autopilot", "ardupilot",
                            "--motion", "tumble", "--speed", f"{speed:g}", "--listen", f"tcp:127.0.0.1:{port}"],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:  # the simulator listens once it has started
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            break
        except OSError:
            time.sleep(0.3)
    cmd = [sys.executable] + (["-m", "cProfile", "-o", str(profile)] if profile else []) + [
        "-m", "gcs_magcal.cli", "calibrate", f"tcp:127.0.0.1:{port}", "--sessions-dir", str(tmp)]
    before = set(tmp.iterdir())
    threads: dict[int, float] = {}
    master, slave = pty.openpty()
    env = dict(os.environ, COLUMNS="100", LINES="40", TERM="xterm-256color")
    start = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdin=slave, stdout=slave, stderr=slave, env=env)
    os.close(slave)
    screen = b""
    answered = False
    try:
        while proc.poll() is None and time.monotonic() - start < timeout_s:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    screen = (screen + os.read(master, 65536))[-20000:]
                except OSError:
                    break
            _thread_cpu_s(proc.pid, threads)
            if not answered and b"[y/N]" in screen:
                os.write(master, b"n\n")
                answered = True
        _, status, usage = os.wait4(proc.pid, 0)
    finally:
        sim.terminate()
        sim.wait(timeout=10)
        os.close(master)
    wall = time.monotonic() - start
    cpu = usage.ru_utime + usage.ru_stime
    return {"wall_s": wall, "cpu_s": cpu, "share": cpu / wall, "exit": os.waitstatus_to_exitcode(status),
            "answered": answered, "samples": _samples_received(tmp, before),
            "threads_s": [round(threads[t], 2) for t in sorted(threads)],
            "screen_tail": screen[-600:].decode("utf-8", "replace")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", type=float, default=2.0)
    parser.add_argument("--runs", type=int, default=3, help="sessions to run; the median is reported")
    parser.add_argument("--profile", type=Path)
    args = parser.parse_args()
    tmp = Path("/tmp/gcs_magcal_bench/live_cpu_sessions")
    tmp.mkdir(parents=True, exist_ok=True)
    results = []
    for _ in range(1 if args.profile else max(1, args.runs)):
        result = run(args.speed, args.profile, tmp)
        print({k: v for k, v in result.items() if k != "screen_tail"})
        if result["exit"] != 0:
            print(result["screen_tail"])
        results.append(result)
    if args.profile:
        return
    median = sorted(results, key=lambda r: r["cpu_s"])[len(results) // 2]
    exits = sorted({r["exit"] for r in results})
    text = header("live calibrate CPU", f"python benchmarks/live_cpu.py --speed {args.speed:g} --runs {len(results)}")
    text += (f"`gcs-magcal calibrate` against `gcs-magcal sim --speed {args.speed:g}` (ArduPilot, 3 compasses, "
             f"tumbling), stdout on a pseudo-terminal so the terminal view draws live; each session ran to its end "
             f"(exit {', '.join(map(str, exits))}"
             f"{', upload declined' if all(r['answered'] for r in results) else ''}).\n\n"
             "| run | wall s | CPU s (user + sys) | share of one core | samples received per compass | "
             "CPU s per thread, in the order they started |\n"
             "|---:|---:|---:|---:|---|---|\n")
    for k, r in enumerate(results, 1):
        text += (f"| {k}{' (median)' if r is median else ''} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
                 f"{100 * r['share']:.0f} % | {', '.join(map(str, r['samples']))} | "
                 f"{', '.join(f'{t:.2f}' for t in r['threads_s'])} |\n")
    per_sample_ms = [1e3 * r["cpu_s"] / max(1, sum(r["samples"])) for r in results]
    text += (f"\nMedian: {100 * median['share']:.0f} % of one core ({median['cpu_s']:.1f} s CPU in "
             f"{median['wall_s']:.1f} s, {sum(median['samples'])} samples received; "
             f"{statistics.median(per_sample_ms):.2f} ms of CPU per sample, the whole session included).\n\n"
             f"Target < 25 % of one core (issue 10; 49 % at first: 12.7 s CPU in 25.7 s; 45 % before the live fit "
             f"was scheduled on new information and the terminal view bounded to 4 redraws a second: 12.5 s CPU "
             f"in 27.5 s; 27 % before the live link read in bursts and the per-sample path ran on plain floats, "
             f"measured the same way at load 2.6: 7.2 s CPU in 26.7 s, 7 282 samples, median of 3; 34 % when first "
             f"measured, 9.4 s in 27.3 s). On a loaded machine "
             f"(see the load average above) the simulator falls behind `--speed`, the session takes longer in "
             f"wall time and the share reads low: compare the CPU seconds and the samples received as well.\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

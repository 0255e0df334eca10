"""CPU used by a live ``calibrate`` session against the simulated vehicle, terminal view on.

Run: python benchmarks/live_cpu.py [--speed 2] [--profile FILE.prof]
(writes benchmarks/results/live_cpu.md)

``gcs-magcal sim --speed 2`` (ArduPilot, three compasses, tumbling) runs in one process;
``gcs-magcal calibrate tcp:…`` in another, its stdin and stdout on a pseudo-terminal so the rich
terminal view draws live as for a pilot (the 100 Hz of vehicle time per compass the runner asks
for). The session runs to its end (the coach says every compass is covered, the report, "no"
to the upload). The CPU time of the calibrate process (user + system, from ``wait4``) over its
wall time is the share of one core it used. ``--profile`` runs it under cProfile instead.

Target (issue 10): < 25 % of one core (it was 49 %: 12.7 s CPU in 25.7 s; 45 % before the live
fit was scheduled on new information and the terminal view bounded to 4 redraws a second).
"""

from __future__ import annotations

import argparse
import os
import pty
import select
import socket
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
            "answered": answered, "screen_tail": screen[-600:].decode("utf-8", "replace")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", type=float, default=2.0)
    parser.add_argument("--profile", type=Path)
    args = parser.parse_args()
    tmp = Path("/tmp/gcs_magcal_bench/live_cpu_sessions")
    tmp.mkdir(parents=True, exist_ok=True)
    result = run(args.speed, args.profile, tmp)
    print({k: v for k, v in result.items() if k != "screen_tail"})
    if result["exit"] != 0:
        print(result["screen_tail"])
    if args.profile:
        return
    text = header("live calibrate CPU", f"python benchmarks/live_cpu.py --speed {args.speed:g}")
    text += (f"`gcs-magcal calibrate` against `gcs-magcal sim --speed {args.speed:g}` (ArduPilot, 3 compasses, "
             f"tumbling), stdout on a pseudo-terminal so the terminal view draws live; the session ran to its end "
             f"(exit {result['exit']}{', upload declined' if result['answered'] else ''}).\n\n"
             "| wall s | CPU s (user + sys) | share of one core |\n|---:|---:|---:|\n"
             f"| {result['wall_s']:.1f} | {result['cpu_s']:.1f} | {100 * result['share']:.0f} % |\n\n"
             f"Target < 25 % of one core (issue 10; 49 % at first: 12.7 s CPU in 25.7 s; 45 % before the live fit "
             f"was scheduled on new information and the terminal view bounded to 4 redraws a second: 12.5 s CPU "
             f"in 27.5 s). On a loaded machine "
             f"(see the load average above) the simulator falls behind `--speed`, the session takes longer in "
             f"wall time and the share reads low: compare the CPU seconds of the whole session as well.\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

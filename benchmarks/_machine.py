"""The machine line every fit benchmark writes into its results (BRIEF: uname, nproc, CPU, Python)."""

from __future__ import annotations

import os
import platform
import sys
from datetime import UTC, datetime


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def header(title: str, command: str) -> str:
    u = platform.uname()
    load = os.getloadavg()[0]
    busy = " (other jobs were running: figures are pessimistic)" if load > 0.7 else " (machine otherwise idle)"
    return (f"# {title}\n\n"
            f"- command: `{command}`\n"
            f"- machine: `{u.system} {u.release} {u.machine}`, {os.cpu_count()} CPUs, {_cpu_model()}\n"
            f"- Python {sys.version.split()[0]}; load average at start {load:.2f}{busy}\n"
            f"- date: {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}\n\n")

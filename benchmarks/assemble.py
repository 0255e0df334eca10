"""Rebuild BENCHMARKS.md from the targets table and every results file the benchmarks wrote.

BENCHMARKS.md = the introduction and "Targets at a glance" kept in ``benchmarks/targets.md``
(edited by hand: one row per target, with the figure measured and whether it is met), then each
``benchmarks/results/<name>.md`` in :data:`ORDER` (any other results file after them), its own
``# title`` turned into a section heading. Run it after re-running a benchmark:

    python benchmarks/assemble.py
"""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ("fit_accuracy", "fit_speed", "fit_datasets", "flight_fit", "rotation_check", "onboard_vs_ours",
         "sitl_accuracy", "replay_speed", "live_cpu", "fuzz_replay", "tlog_scan", "firmware_decode",
         "coach_closed_loop", "web_latency", "upload_faults", "demo_flow", "sim_soak")


def section(path: Path) -> str:
    """A results file as a section: its first ``# title`` becomes ``## title``."""
    lines = path.read_text().rstrip().splitlines()
    if lines and lines[0].startswith("# "):
        lines[0] = "#" + lines[0]
    else:
        lines.insert(0, f"## {path.stem}")
    return "\n".join(lines)


def assemble() -> str:
    results = {p.stem: p for p in sorted((HERE / "results").glob("*.md"))}
    names = [n for n in ORDER if n in results] + [n for n in results if n not in ORDER]
    parts = [(HERE / "targets.md").read_text().rstrip()] + [section(results[n]) for n in names]
    return "\n\n\n".join(parts) + "\n"


if __name__ == "__main__":
    (HERE.parent / "BENCHMARKS.md").write_text(assemble())

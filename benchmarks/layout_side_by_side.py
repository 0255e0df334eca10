"""Issue 20 moved the code, not what it does: the moved paths timed side by side, before and after.

    python benchmarks/layout_side_by_side.py [--base 2df8014] [--rounds 3] [--size-mb 30]

The tree before the move (``--base``, checked out once into a temporary git worktree) and the
tree of this checkout run the same three measurements in alternating order, each in its own
process with its own package first on the path, so a slow minute of the machine falls on both:

* **replay**: ``replay()`` of a long flight tlog (``replay_speed.generate``: a real ArduPilot SITL
  flight, re-timed and repeated to ``--size-mb``), CPU seconds (``replay_speed.gcs_magcal_replay``);
* **live CPU**: a whole ``calibrate`` against the simulated vehicle tumbling at speed 2, CPU
  share of one core (``live_cpu.run``);
* **fit**: ``fit()`` of 100 000 samples, median CPU ms of 5 (the fitter did not move; a control).

The figure is the median over the rounds; the ratio after / before is what the issue asks about.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from _machine import header  # noqa: E402 — beside this file

MEASURE = {
    "replay": ("import json, sys; sys.path.insert(0, 'benchmarks'); import replay_speed as r; from pathlib import Path;"
               " print(json.dumps(r.gcs_magcal_replay(Path(sys.argv[1]), Path(sys.argv[2]))))"),
    "live": ("import json, sys, tempfile; sys.path.insert(0, 'benchmarks'); import live_cpu as l; from pathlib import"
             " Path; r = l.run(2.0, None, Path(tempfile.mkdtemp())); r.pop('screen_tail'); print(json.dumps(r))"),
}


def _fit_code() -> str:
    """fit() of 100 000 samples drawn as fit_speed.py draws them, median CPU of 5."""
    return ("import json, time; import numpy as np; from gcs_magcal import fit; from gcs_magcal.fit import synthetic"
            " as s; rng = np.random.default_rng(1); d, b = s.random_distortion(rng);"
            " x = s.samples(rng, s.body_directions(rng, 100_000), d, b, 0.5); fit(x); c = []\n"
            "for _ in range(5):\n    t = time.process_time(); fit(x); c.append(time.process_time() - t)\n"
            "print(json.dumps({'cpu_s': float(np.median(c))}))")


def _run(tree: Path, what: str, tlog: Path, warm: Path) -> float:
    code = _fit_code() if what == "fit" else MEASURE[what]
    env = dict(os.environ, PYTHONPATH=str(tree), CI="1")
    out = subprocess.run([sys.executable, "-c", code, str(tlog), str(warm)], cwd=tree, env=env, check=True,
                         capture_output=True, text=True, timeout=900)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return float(result["share"] if what == "live" else result["cpu_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="2df8014", help="the commit before the move")
    ap.add_argument("--after", default=None, help="the commit after the move (default: this checkout)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--size-mb", type=float, default=30.0)
    args = ap.parse_args()
    import replay_speed

    def checkout(commit: str) -> Path:
        tree = Path(tempfile.gettempdir()) / f"gcs-magcal-base-{commit}"
        if not tree.exists():
            subprocess.run(["git", "worktree", "add", "--detach", str(tree), commit], cwd=ROOT, check=True,
                           capture_output=True)
        return tree

    base = checkout(args.base)
    after = ROOT if args.after is None else checkout(args.after)
    tlog = Path(tempfile.gettempdir()) / f"layout-side-by-side-{args.size_mb:g}mb.tlog"
    if not tlog.exists():
        replay_speed.generate(replay_speed.DEFAULT_SOURCE, tlog, int(args.size_mb * 1e6))
    warm = ROOT / "recordings" / "ardupilot_3compass_tumble.tlog"
    trees = {"before": base, "after": after}
    figures: dict[str, dict[str, list[float]]] = {w: {t: [] for t in trees} for w in ("replay", "live", "fit")}
    for k in range(args.rounds):
        order = list(trees) if k % 2 == 0 else list(reversed(trees))
        for what in figures:
            for name in order:
                figures[what][name].append(_run(trees[name], what, tlog, warm))
                print(what, name, figures[what][name][-1], flush=True)
    rows = []
    labels = {"replay": (f"replay of a {args.size_mb:g} MB flight tlog", "CPU s", "{:.2f}"),
              "live": ("live calibrate, sim tumbling at speed 2", "share of a core", "{:.1%}"),
              "fit": ("fit() of 100 000 samples (control)", "CPU s", "{:.3f}")}
    for what, runs in figures.items():
        title, unit, fmt = labels[what]
        before, after = float(np.median(runs["before"])), float(np.median(runs["after"]))
        rows.append(f"| {title} | {unit} | {fmt.format(before)} | {fmt.format(after)} | {after / before:.2f} | "
                    f"{', '.join(fmt.format(v) for v in runs['before'])} / "
                    f"{', '.join(fmt.format(v) for v in runs['after'])} |")
    text = header("Layout before and after (issue 20)",
                  f"python benchmarks/layout_side_by_side.py --base {args.base} --rounds {args.rounds} "
                  f"--size-mb {args.size_mb:g}" + (f" --after {args.after}" if args.after else ""))
    text += ("Median of the rounds, the two trees alternating in one run. Before: the tree at "
             f"`{args.base}`; after: {f'the tree at `{args.after}`' if args.after else 'this checkout'}.\n\n"
             "| measurement | unit | before | after | after / before | every round (before / after) |\n"
             "|---|---|---:|---:|---:|---|\n" + "\n".join(rows) + "\n")
    (HERE / "results" / "layout_side_by_side.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()

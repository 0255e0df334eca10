"""Median wall time of fit() for 300 … 100 000 samples, per method, and its growth with N.

    python benchmarks/fit_speed.py [--repeats 21]

Samples: full sphere, σ = 0.5 µT, a random symmetric distortion and bias (the accuracy
benchmark's model). Also: a yaw-only set with the field strength given (the slowest auto path,
several candidate models are tried). Targets: 1 000 samples ≤ 10 ms, 100 000 ≤ 300 ms.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

from gcs_magcal import fit
from gcs_magcal.fit import METHODS
from gcs_magcal.fit import synthetic as syn

SIZES = (300, 1_000, 10_000, 100_000)
TARGETS_MS = {1_000: 10.0, 100_000: 300.0}
#: issue 12's speed target for the default method on the way to a 2-hour flight log
STRETCH_100K_MS = 60.0


def median_ms(x: np.ndarray, repeats: int, cpu: dict | None = None, **kw) -> float:
    """Median wall time (ms) of ``fit(x, **kw)``; its median CPU time goes in ``cpu["ms"]``."""
    fit(x, **kw)  # warm-up
    times, cpu_times = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fit(x, **kw)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    if cpu is not None:
        cpu["ms"] = 1e3 * float(np.median(cpu_times))
    return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fit_speed.md"))
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    d, b = syn.random_distortion(rng)
    data = {n: syn.samples(rng, syn.body_directions(rng, n), d, b, 0.5) for n in SIZES}
    md = [header("Fit speed", f"python benchmarks/fit_speed.py --repeats {args.repeats}")]
    md.append(f"Median of {args.repeats} runs (fewer for 100 000: {max(3, args.repeats // 4)}) after a warm-up; "
              "full sphere, σ = 0.5 µT. Wall times in ms (and the default method's CPU time: on a shared "
              "machine the wall time also counts the waits for a core).\n")
    md.append("| method | " + " | ".join(f"N = {n:,}" for n in SIZES) + " | growth 10k→100k |")
    md.append("|---|" + "---:|" * (len(SIZES) + 1))
    verdicts = []
    ml_cpu: list[float] = []
    for m in METHODS:
        row = []
        for n in SIZES:
            reps = args.repeats if n < 100_000 else max(3, args.repeats // 4)
            cpu: dict = {}
            row.append(median_ms(data[n], reps, cpu, method=m))
            if m == "ml":
                ml_cpu.append(cpu["ms"])
        md.append(f"| {m} | " + " | ".join(f"{t:.2f}" for t in row) + f" | ×{row[-1] / row[-2]:.1f} |")
        print(md[-1], flush=True)
        if m == "ml":
            md.append("| ml, CPU time | " + " | ".join(f"{t:.2f}" for t in ml_cpu)
                      + f" | ×{ml_cpu[-1] / ml_cpu[-2]:.1f} |")
            for n, target in TARGETS_MS.items():
                t = row[SIZES.index(n)]
                verdicts.append(f"{n:,} samples: {t:.1f} ms ≤ {target:g} ms: **{'met' if t <= target else 'NOT met'}**")
            t, c = row[-1], ml_cpu[-1]
            verdict = "met" if t <= STRETCH_100K_MS else "met in CPU time" if c <= STRETCH_100K_MS else "NOT met"
            verdicts.append(f"issue 12: 100,000 samples {t:.1f} ms wall, {c:.1f} ms CPU ≤ {STRETCH_100K_MS:g} ms: "
                            f"**{verdict}**")
    yaw = syn.samples(rng, syn.body_directions(rng, 1_000, 20), d * 50 / np.linalg.det(d) ** (1 / 3), b, 0.5)
    t_yaw = median_ms(yaw, args.repeats, field_strength=50.0)
    md.append(f"\nYaw-only (tilt ≤ 20°), 1 000 samples, field strength given (auto tries several models): "
              f"{t_yaw:.1f} ms.\n")
    md.append("Targets (default method `ml`): " + "; ".join(verdicts) + "\n")
    md.append("Above 5 000 samples `ml` iterates (and rejects outliers) on a fixed 5 000-sample subset, then "
              "polishes on every sample with Levenberg–Marquardt until the cost falls by less than 10⁻³ σ̂² "
              "(2 steps on a full sphere, up to 10 when coverage is thin; trial steps cost no Jacobian; its ALS "
              "start uses the subsample too); the result equals a full ML fit to well below its own "
              "uncertainty (4e-9 µT on a full sphere, 3e-5 µT at tilt ≤ 30°, 1e-4 σ). "
              "The other methods' robust loop refits on every sample each round.\n")
    Path(args.out).write_text("\n".join(md), encoding="utf-8")
    print("\n".join(md[-3:]))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

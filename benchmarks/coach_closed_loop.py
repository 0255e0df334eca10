"""The coach in closed loop, and the cost of coverage, coaching and drawing.

    python benchmarks/coach_closed_loop.py [--seeds 20]

A simulated pilot turns toward the coach's target at 60 °/s; 50 Hz samples of a compass with
~40 µT of hard iron and a few % of soft iron (the closed-loop test's truth), white noise σ; the
fit re-run every 0.5 s on the kept samples, the coach asked every 0.2 s (tests/test_coach_closed_loop.py
``fly``). Reported: share of runs reaching "done" within the limit (90 s of vehicle time; a
noisy 1 µT sensor also with 400 s, 5 seeds), time to done,
offset error |b − b_true| and the predicted heading uncertainty when done. Then per-sample cost
of CoverageMap.add + Coach.observe_sample, one Coach.advise, and one 80×24 render (the live
screen redraws at 10 Hz from the latest snapshot, so a render must stay well under 100 ms).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT.parent / "tests"))
from _machine import header  # noqa: E402
from test_coach_closed_loop import fly  # noqa: E402
from test_coverage_tumbles import FIELD_NED_UT, TRUE_OFFSET_UT, TRUTH, distort, tumble  # noqa: E402
from test_ui_terminal import snapshot  # noqa: E402

from gcs_magcal import fit  # noqa: E402
from gcs_magcal.calibration import Calibration  # noqa: E402
from gcs_magcal.coach.coverage import CoverageMap  # noqa: E402
from gcs_magcal.coach.tumble import Coach  # noqa: E402
from gcs_magcal.ui.terminal import render_text  # noqa: E402


def closed_loop(mode: str, noise_ut: float, seeds: int, limit_s: float = 90.0) -> str:
    truth = TRUTH if mode == "full" else Calibration(TRUE_OFFSET_UT, np.eye(3), TRUTH.field_strength)
    model = "auto" if mode == "full" else "offset"
    times, errors, heading = [], [], []
    for seed in range(seeds):
        coach = Coach(mode)
        done_at, fr, _ = fly(coach, truth, model=model, seed=seed, noise_ut=noise_ut, limit_s=limit_s)
        if done_at is not None:
            times.append(done_at)
            errors.append(float(np.linalg.norm(fr.calibration.offset - truth.offset)))
            heading.append(fr.heading_error_deg)
    if not times:
        return f"| {mode} | {noise_ut} | {limit_s:.0f} | 0/{seeds} | – | – | – |"
    t = np.array(times)
    return (f"| {mode} | {noise_ut} | {limit_s:.0f} | {len(times)}/{seeds} | {np.median(t):.1f} / {t.max():.1f} | "
            f"{np.median(errors):.3f} / {max(errors):.3f} | {np.median(heading):.2f} |")


def costs() -> list[str]:
    att = tumble("full", seconds=60)
    raw = distort(att, np.random.default_rng(0))
    cov, coach = CoverageMap(), Coach()
    t0 = time.perf_counter()
    for k, x in enumerate(raw):
        cov.add(x)
        coach.observe_sample(k * 20_000, x, cov)
    per_sample_us = (time.perf_counter() - t0) / len(raw) * 1e6
    fr = fit(cov.kept_ut, field_strength=TRUTH.field_strength)
    cov.recentre(fr.calibration)
    reps = 50
    t0 = time.perf_counter()
    for k in range(reps):
        cov.add(raw[k] * 1.01)  # a new kept sample each time: the map is re-binned too
        coach.advise(cov, fr, att[-1], FIELD_NED_UT)
    advise_ms = (time.perf_counter() - t0) / reps * 1e3
    status = snapshot(3, seconds=20)
    t0 = time.perf_counter()
    for _ in range(reps):
        render_text(status, 80, 24)
    render_ms = (time.perf_counter() - t0) / reps * 1e3
    return [
        f"| CoverageMap.add + Coach.observe_sample, per sample ({len(raw)} samples, {cov.n_kept} kept) "
        f"| {per_sample_us:.0f} µs |",
        f"| Coach.advise with {cov.n_kept} kept samples (incl. re-binning) | {advise_ms:.2f} ms |",
        f"| render one 80×24 screen, 3 compasses | {render_ms:.2f} ms |",
    ]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
    out = [header("Coach: closed loop and cost", f"python benchmarks/coach_closed_loop.py --seeds {args.seeds}")]
    out.append("| mode | noise σ (µT) | limit (s) | done in time | time to done, median / max (s) | "
               "offset error, median / max (µT) | heading ± at done (°) |")
    out.append("|---|---|---|---|---|---|---|")
    runs = [("full", 0.1, 90), ("full", 0.3, 90), ("full", 1.0, 90), ("full", 1.0, 400), ("tilt", 0.1, 90),
            ("tilt", 0.3, 90)]
    for mode, noise, limit in runs:
        out.append(closed_loop(mode, noise, args.seeds if noise < 1 else min(args.seeds, 5), limit))
        print(out[-1], flush=True)
    out += ["", "| operation | cost |", "|---|---|", *costs()]
    text = "\n".join(out) + "\n"
    (ROOT / "results").mkdir(exist_ok=True)
    (ROOT / "results" / "coach_closed_loop.md").write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()

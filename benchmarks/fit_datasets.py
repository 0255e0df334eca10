"""Every fit method on the real recordings in ../shared/datasets (see its README for units).

    python benchmarks/fit_datasets.py [--datasets /work/shared/datasets]

Per data set and method: the spread of |corrected| (std and RMS of |corrected| − H) before
(raw magnitudes about their mean) and after calibration, the model, inliers and the offset.
The stationary set must be refused with InsufficientCoverageError.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

from gcs_magcal import fit
from gcs_magcal.commands.fit import read_samples
from gcs_magcal.fit import METHODS, FitError

# (file, columns, scale to µT, description) — units per the datasets README
SETS = (
    ("sunsided-hmc5883l-full-sphere.csv", "x_gauss,y_gauss,z_gauss", 100.0, "HMC5883L, full sphere, gauss"),
    ("ck-explorer-acc-mag.csv", "mx,my,mz", 100.0, "unnamed sensor, many orientations, taken as gauss"),
    ("bazhin-mag-out.txt", None, 1.0, "raw counts, unknown scale (treated as 'µT')"),
    ("sunsided-hmc5883l-unmoved.csv", "x_gauss,y_gauss,z_gauss", 100.0, "HMC5883L, stationary (must be refused)"),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", default="/work/shared/datasets")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fit_datasets.md"))
    args = ap.parse_args()
    root = Path(args.datasets)
    md = [header("Fit methods on real recordings", f"python benchmarks/fit_datasets.py --datasets {root}")]
    md.append("Before: std of the raw |m| about its mean. After: std of |corrected| and RMS of |corrected| − H "
              "over the fit's inliers (H = fitted radius, no field strength given). Offsets in the file's units "
              "×scale (µT for the gauss sets).\n")
    for name, cols, scale, desc in SETS:
        path = root / name
        x = read_samples(path, cols, scale)
        raw_mag = np.linalg.norm(x, axis=1)
        md.append(f"\n## {name} — {desc}\n")
        md.append(f"{len(x)} samples; raw |m|: mean {raw_mag.mean():.3f}, std {raw_mag.std():.3f}.\n")
        md.append("| method | model | inliers | H | std |corr| | RMS |corr|−H | σ̂ | offset | "
                  "heading err (pred.) ° |")
        md.append("|---|---|---:|---:|---:|---:|---:|---|---:|")
        for m in METHODS:
            try:
                r = fit(x, method=m)
            except FitError as err:
                md.append(f"| {m} | refused: {type(err).__name__}: {err} | | | | | | | |")
                continue
            mag = np.linalg.norm(r.calibration.correct(x[r.inliers]), axis=1)
            md.append(f"| {m} | {r.model} | {r.n_used} | {r.calibration.field_strength:.3f} | {mag.std():.3f} | "
                      f"{r.residual_rms:.3f} | {r.noise_std:.3f} | "
                      f"({', '.join(f'{v:.2f}' for v in r.calibration.offset)}) | {r.heading_error_deg:.2f} |")
        print("\n".join(md[-(len(METHODS) + 4):]), flush=True)
    Path(args.out).write_text("\n".join(md) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

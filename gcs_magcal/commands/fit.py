"""``gcs-magcal fit FILE.csv``: fit a CSV of raw magnetometer samples and print the report.

The CSV holds one sample per row in µT (``--scale`` converts other units, e.g. 100 for gauss).
With a header row the columns named x, y, z (or mx/my/mz, x_ut, mag_x …) are used, else the
``--columns`` given; without a header a three-column file is x, y, z.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path

from gcs_magcal.errors import ExitCode, InputError

_AXIS_PATTERNS = {axis: re.compile(rf"^(m(ag)?_?)?{axis}(_.*)?$|^mag_?{axis}$", re.IGNORECASE) for axis in "xyz"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from gcs_magcal.fit import METHODS

    parser.add_argument("file", metavar="FILE.csv", help="raw samples, one per row (µT unless --scale)")
    parser.add_argument("--field-strength", type=float, metavar="UT", default=None,
                        help="expected field strength in µT (e.g. from IGRF); default: the fitted radius")
    parser.add_argument("--method", choices=METHODS, default="ml", help="estimator (default: ml)")
    parser.add_argument("--model", choices=("auto", "full", "diagonal", "offset"), default="auto",
                        help="parameters to fit (default: auto, the largest set the coverage supports)")
    parser.add_argument("--noise-std", type=float, metavar="UT", default=None,
                        help="sensor noise σ in µT if known (default: estimated)")
    parser.add_argument("--no-robust", action="store_true", help="keep every sample (no outlier rejection)")
    parser.add_argument("--columns", metavar="X,Y,Z", default=None,
                        help="the three columns to use: header names or 0-based indices")
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every value by this to get µT")
    parser.add_argument("--json", action="store_true", help="print a machine-readable report")


def read_samples(path: Path, columns: str | None = None, scale: float = 1.0):
    """(N, 3) float array in µT from a CSV (comma, semicolon, tab or space separated)."""
    import numpy as np

    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as err:
        raise InputError(f"cannot read {path}: {err.strerror or err}", "check the file name") from err
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path} holds no samples")
    delimiter = next((d for d in (",", ";", "\t") if d in lines[0]), None)
    rows = list(csv.reader(lines, delimiter=delimiter)) if delimiter else [ln.split() for ln in lines]
    rows = [[c.strip() for c in r] for r in rows]
    header = None if _numeric(rows[0]) else rows.pop(0)
    idx = _column_indices(header, len(rows[0]) if rows else 0, columns, path)
    try:
        data = np.array([[float(r[i]) for i in idx] for r in rows], dtype=float)
    except (ValueError, IndexError) as err:
        raise InputError(f"{path}: every row needs numbers in columns {idx}: {err}",
                         "check the delimiter and --columns") from err
    return data.reshape(-1, 3) * scale


def _numeric(row: list[str]) -> bool:
    try:
        [float(c) for c in row if c]
    except ValueError:
        return False
    return True


def _column_indices(header: list[str] | None, width: int, columns: str | None, path: Path) -> list[int]:
    if columns:
        names = [c.strip() for c in columns.split(",")]
        if len(names) != 3:
            raise InputError("--columns needs exactly three names or indices, e.g. mx,my,mz")
        out = []
        for name in names:
            if name.isdigit():
                out.append(int(name))
            elif header is not None and name in header:
                out.append(header.index(name))
            else:
                raise InputError(f"{path} has no column {name!r}", f"columns are: {', '.join(header or [])}")
        return out
    if header is not None:
        found = [next((i for i, h in enumerate(header) if _AXIS_PATTERNS[a].match(h)), None) for a in "xyz"]
        if all(i is not None for i in found):
            return found  # type: ignore[return-value]
        raise InputError(f"{path}: cannot tell which columns are x, y, z ({', '.join(header)})",
                         "name them with --columns, e.g. --columns mx,my,mz")
    if width == 3:
        return [0, 1, 2]
    raise InputError(f"{path} has {width} columns and no header", "name the x, y, z columns with --columns 3,4,5")


def _report(result, path: Path) -> str:
    cal = result.calibration
    held = " (raw radius held at the field strength)" if result.radius_held else ""
    lines = [
        f"{path.name}: {len(result.inliers)} samples, {result.n_used} used"
        f" ({len(result.inliers) - result.n_used - result.n_nonfinite} outliers, {result.n_nonfinite} not finite)",
        f"method {result.method}, model {result.model}{held}",
        "offset b (µT):        " + "  ".join(f"{v:9.3f}" for v in cal.offset)
        + "   ± " + " ".join(f"{v:.3f}" for v in result.offset_std),
        "matrix A (corrected = A (raw − b)):",
        *("    " + "  ".join(f"{v:9.5f}" for v in row) for row in cal.matrix),
        f"field strength H:     {cal.field_strength:.3f} µT (fitted radius {result.fitted_radius:.3f} µT)",
        f"residual |corr|−H:    {result.residual_rms:.3f} µT RMS; noise σ̂ {result.noise_std:.3f} µT",
        f"heading error:        ≤ {result.heading_error_deg:.2f}° predicted (95 %, level vehicle)",
    ]
    if result.missing_directions:
        lines.append("directions not seen:  " + ", ".join(result.missing_directions))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from gcs_magcal.fit import fit

    path = Path(args.file)
    samples = read_samples(path, args.columns, args.scale)
    result = fit(samples, args.field_strength, args.model, method=args.method, noise_std=args.noise_std,
                 robust=not args.no_robust)
    if args.json:
        json.dump({"file": str(path), **result.to_dict()}, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(_report(result, path))
    return int(ExitCode.OK)

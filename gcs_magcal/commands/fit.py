"""``gcs-magcal fit FILE.csv``: fit a CSV of raw magnetometer samples and print the report.

One sample per row. With a header row the columns named x, y, z (or mx/my/mz, x_ut, mag_x …)
are used, else the ``--columns`` given; without a header a three-column file is x, y, z.

The unit comes from, in this order: ``--scale K`` (µT per file unit), ``--unit``, the header
(``x_gauss``, ``mx_mG``, ``x_uT``, ``x_nT``, ``mx [uT]`` …; raw counts ``x_counts`` need
``--lsb-per-gauss``). Without any, values are taken as µT, and a fitted field outside the
Earth's 20–70 µT is said, with the ``--scale`` that would make it Earth-like.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from gcs_magcal.errors import ExitCode, InputError

_AXIS_PATTERNS = {axis: re.compile(rf"^(m(ag)?_?)?{axis}(_.*)?$|^mag_?{axis}$", re.IGNORECASE) for axis in "xyz"}

#: a unit written after a column's name: "mx [uT]", "mag_x (mG)"
_BRACKETED = re.compile(r"\s*[\[(][^\])]*[\])]\s*$")
#: µT per unit (1 G = 100 µT, 1 mG = 0.1 µT); "counts" needs the sensor's LSB per gauss
UNITS_UT: dict[str, float | None] = {"gauss": 100.0, "mG": 0.1, "uT": 1.0, "nT": 1e-3, "T": 1e6, "counts": None}
#: how a column name spells a unit (lower case; "T" alone is only tesla when written upper case)
_UNIT_WORDS = {"gauss": "gauss", "g": "gauss", "ga": "gauss", "mg": "mG", "mgauss": "mG", "milligauss": "mG",
               "ut": "uT", "µt": "uT", "μt": "uT", "microtesla": "uT", "nt": "nT", "nanotesla": "nT",
               "tesla": "T", "counts": "counts", "count": "counts", "raw": "counts", "lsb": "counts",
               "adc": "counts"}
#: the Earth's field strength anywhere on the surface, µT (IGRF: about 22 to 67)
EARTH_FIELD_UT = (20.0, 70.0)


def unit_in_name(name: str) -> str | None:
    """The unit a column name states: ``x_gauss`` → gauss, ``mx_mG`` → mG, ``mag_x (uT)`` → uT."""
    bracket = re.search(r"[\[(]\s*([^\])]+?)\s*[\])]", name)
    word = bracket.group(1) if bracket else re.split(r"[_\s]+", name.strip())[-1]
    if word == "T":
        return "T"
    unit = _UNIT_WORDS.get(word.lower())
    # the last word of a bare axis name ("x", "mx") is the axis, not a unit
    return None if unit is None or (not bracket and word.lower() == name.strip().lower()) else unit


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
    units = parser.add_mutually_exclusive_group()
    units.add_argument("--unit", choices=tuple(UNITS_UT), default=None,
                       help="the file's unit when the header does not say (default: from the header, else µT)")
    units.add_argument("--scale", type=float, default=None, metavar="K",
                       help="multiply every value by K to get µT (100 for gauss, 0.1 for mG); overrides the header")
    parser.add_argument("--lsb-per-gauss", type=float, default=None, metavar="N",
                        help="raw counts: the sensor's sensitivity, e.g. 1090 (HMC5883L at ±1.3 Ga)")
    parser.add_argument("--json", action="store_true", help="print a machine-readable report")


def read_samples(path: Path, columns: str | None = None, scale: float = 1.0):
    """(N, 3) float array of a CSV's x, y, z columns times ``scale`` (µT per file unit)."""
    return read_columns(path, columns)[0] * scale


def read_columns(path: Path, columns: str | None = None):
    """The x, y, z columns of a CSV (comma, semicolon, tab or space separated) as an (N, 3)
    float array in the file's unit, and their header names (None without a header)."""
    import numpy as np

    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as err:
        raise InputError(f"cannot read {path}: {err.strerror or err}", "check the file name") from err
    except UnicodeDecodeError as err:  # a damaged or binary file: name where it stops being text
        raise InputError(f"{path} is not a text CSV (byte {err.start} is not UTF-8)",
                         "give the CSV as exported, or a .tlog / .bin to `gcs-magcal replay`") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path} holds no samples")
    delimiter = next((d for d in (",", ";", "\t") if d in lines[0]), None)
    try:
        rows = list(csv.reader(lines, delimiter=delimiter)) if delimiter else [ln.split() for ln in lines]
    except csv.Error as err:  # e.g. an unbalanced quote swallows the rest of the file into one cell
        raise InputError(f"{path} is not a readable CSV ({err})", "check for a stray quote character") from None
    rows = [[c.strip() for c in r] for r in rows]
    header = None if _numeric(rows[0]) else rows.pop(0)
    idx = _column_indices(header, len(rows[0]) if rows else 0, columns, path)
    try:
        data = np.array([[float(r[i]) for i in idx] for r in rows], dtype=float)
    except (ValueError, IndexError):
        raise InputError(_bad_row(path, rows, idx), "check the delimiter and --columns") from None
    return data.reshape(-1, 3), None if header is None else [header[i] for i in idx]


def _bad_row(path: Path, rows: list[list[str]], idx: list[int]) -> str:
    """Which data row (1-based, blank and comment lines not counted) and column is not a number."""
    for n, row in enumerate(rows, 1):
        if len(row) <= max(idx):
            return f"{path}: data row {n} has {len(row)} column(s); columns {idx} are read"
        for i in idx:
            try:
                float(row[i])
            except ValueError:
                cell = row[i] if len(row[i]) <= 24 else row[i][:24] + "…"
                return f"{path}: data row {n}, column {i}: {cell!r} is not a number"
    return f"{path}: every row needs numbers in columns {idx}"


@dataclass(frozen=True)
class Unit:
    """The file's unit: ``name`` (a key of :data:`UNITS_UT`, None when unknown), µT per file
    unit, and where it was learnt (said in the report)."""

    name: str | None
    scale_to_ut: float
    source: str

    def describe(self) -> str:
        if self.name is None and self.source == "--scale":
            return f"×{self.scale_to_ut:g} to µT (--scale)"
        if self.name is None:
            return "not stated; the values are taken as µT"
        per = "" if self.scale_to_ut == 1.0 else f", ×{self.scale_to_ut:g} to µT"
        return f"{self.name} ({self.source}){per}"


def file_unit(names: list[str] | None, *, unit: str | None = None, scale: float | None = None,
              lsb_per_gauss: float | None = None) -> Unit:
    """The unit of the samples: ``--scale``, else ``--unit``, else the header's column names,
    else unknown (taken as µT). Raw counts become µT as 100 µT/G ÷ (LSB per gauss)."""
    if scale is not None:
        return Unit(None, float(scale), "--scale")
    source = "--unit"
    if unit is None:
        stated = {n: unit_in_name(n) for n in names or []}
        found = set(stated.values()) - {None}
        if len(found) > 1:
            raise InputError("the x, y, z columns state different units: "
                             + ", ".join(f"{n} ({u or 'none'})" for n, u in stated.items()),
                             "give the unit with --unit, or the factor to µT with --scale")
        if found:
            unit, source = found.pop(), f"from the header: {', '.join(names or [])}"
        elif lsb_per_gauss is not None:
            unit, source = "counts", "--lsb-per-gauss"
    if unit is None:
        return Unit(None, 1.0, "")
    if unit == "counts":
        if lsb_per_gauss is None or not lsb_per_gauss > 0:
            raise InputError("the samples are raw sensor counts, so their size in µT depends on the sensor",
                             "give its sensitivity, e.g. --lsb-per-gauss 1090 (HMC5883L at ±1.3 Ga)")
        return Unit("counts", 100.0 / lsb_per_gauss, f"{source}, {lsb_per_gauss:g} LSB/G")
    return Unit(unit, float(UNITS_UT[unit] or 1.0), source)


def field_warning(field_ut: float, unit: Unit) -> str | None:
    """A fitted field outside the Earth's range, with what to do about it: a likely ``--scale``
    when the unit was not stated, a check of the stated one otherwise."""
    low, high = EARTH_FIELD_UT
    if low <= field_ut <= high or not field_ut > 0:
        return None
    said = f"the fitted field is {field_ut:.3g} µT, not an Earth-like {low:.0f}–{high:.0f} µT"
    if unit.name is not None or unit.source == "--scale":
        return f"{said}: check the unit ({unit.describe()}) or calibrate away from magnets"
    guesses = [(f"--scale {k:g}", name) for name, k in (("gauss", 100.0), ("mG", 0.1), ("nT", 1e-3), ("T", 1e6))
               if low <= field_ut * k <= high]
    if guesses:
        option, name = guesses[0]
        return f"{said}: if the file is in {name}, use {option} (or --unit {name})"
    return (f"{said}: give the unit with --unit, the factor to µT with --scale K "
            f"(about {50.0 / field_ut:.3g} for 50 µT), or --lsb-per-gauss for raw counts")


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
        bare = [_BRACKETED.sub("", h) for h in header]
        found = [next((i for i, h in enumerate(bare) if _AXIS_PATTERNS[a].match(h)), None) for a in "xyz"]
        if all(i is not None for i in found):
            return found  # type: ignore[return-value]
        raise InputError(f"{path}: cannot tell which columns are x, y, z ({', '.join(header)})",
                         "name them with --columns, e.g. --columns mx,my,mz")
    if width == 3:
        return [0, 1, 2]
    raise InputError(f"{path} has {width} columns and no header", "name the x, y, z columns with --columns 3,4,5")


def _report(result, path: Path, unit: Unit, warning: str | None) -> str:
    from gcs_magcal.report import fit_width, wrap

    cal = result.calibration
    held = " (raw radius held at the field strength)" if result.radius_held else ""
    outliers = len(result.inliers) - result.n_used - result.n_nonfinite
    dropped = f" ({outliers} outliers, {result.n_nonfinite} not finite)" if outliers or result.n_nonfinite else ""
    lines = [
        f"{path.name}: {len(result.inliers)} samples, {result.n_used} used" + dropped,
        f"unit: {unit.describe()}",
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
        lines += wrap("directions not seen:  " + ", ".join(result.missing_directions), "", " " * 22)
    lines.append("mount rotation:       not checked (a file of samples has no attitude)")
    if warning is not None:
        lines += wrap(f"warning: {warning}")
    return fit_width("\n".join(lines))


def run(args: argparse.Namespace) -> int:
    from gcs_magcal.fit import fit

    path = Path(args.file)
    values, names = read_columns(path, args.columns)
    unit = file_unit(names, unit=args.unit, scale=args.scale, lsb_per_gauss=args.lsb_per_gauss)
    result = fit(values * unit.scale_to_ut, args.field_strength, args.model, method=args.method,
                 noise_std=args.noise_std, robust=not args.no_robust)
    warning = field_warning(result.fitted_radius, unit)
    if args.json:
        report = {"file": str(path), "unit": unit.name, "scale_to_ut": unit.scale_to_ut, **result.to_dict(),
                  "warnings": [] if warning is None else [warning],
                  "rotation": {"checked": False, "status": "not_checked", "in_force": None, "found": None,
                               "changed": False, "reason": "a file of samples has no attitude"}}
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
        if warning is not None:
            print(f"warning: {warning}", file=sys.stderr)
    else:
        print(_report(result, path, unit, warning))
    return int(ExitCode.OK)

"""The calibration report: the ``--json`` document of DESIGN.md and the text a pilot reads.

One :class:`CompassOutcome` per compass carries what the session learnt (samples, coverage, the
fit, the gate's decision, the parameter plan); :func:`build_report` turns them into the public
JSON contract and :func:`format_report` into the human report: per compass the heading error
before → after, the residual before → after, the offset uncertainty, and the plan old → new.

"Before" numbers judge the calibration in force against the new fit on the same samples:

* heading error before — the worst heading error of a level vehicle if the current calibration is
  kept, taking the new fit as the truth: for every heading ψ the level body field
  h(ψ) = R_z(ψ)ᵀ B_ned is mapped to raw readings by the new fit (raw = A⁻¹ h + b) and corrected by
  the current one; the error is the change in atan2(−h_y, h_x). Its "after" counterpart is the
  fit's own predicted error from its covariance (``FitResult.heading_error_deg``).
* residual before — the spread of |corrected| around its median (gate.relative_spread) times H,
  so a calibration anchored to another field strength is compared fairly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration

#: a level vehicle's field when the position is unknown: 60° inclination, typical of mid latitudes
_DEFAULT_FIELD_NED_UT = np.array([25.0, 0.0, 43.3])


@dataclass
class CompassOutcome:
    """Everything the session knows about one compass at the end of a run."""

    instance: int  # stream index (ArduPilot priority, PX4 uORB instance)
    device_id: int | None
    raw_ut: NDArray[np.float64]  # (N, 3) samples in the fitting frame the fit used
    coverage: float  # fraction of the 80 geodesic sections lit
    received: int = 0  # samples accepted from the stream (``raw_ut`` is their thinned subset)
    fit: Any | None = None  # gcs_magcal.fit.FitResult, None when the fit failed
    fit_error: str | None = None  # the fit's refusal, one sentence
    current: Calibration | None = None  # calibration in force on the vehicle
    old_params: dict[str, float] = field(default_factory=dict)  # values the plan replaces
    params: dict[str, float] = field(default_factory=dict)  # the plan: firmware names → new values
    accepted: bool = False
    reasons: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    truth: Mapping[str, Any] | None = None  # demo only: the simulator's calibration + ideal params


def level_heading_error_deg(reference: Calibration, other: Calibration,
                            field_ned_ut: ArrayLike | None = None, step_deg: float = 2.0) -> float:
    """Worst heading error of a level vehicle corrected by ``other`` when ``reference`` is the truth."""
    ned = np.asarray(_DEFAULT_FIELD_NED_UT if field_ned_ut is None else field_ned_ut, dtype=float)
    ned = ned * (reference.field_strength / np.linalg.norm(ned))
    psi = np.radians(np.arange(0.0, 360.0, step_deg))
    c, s = np.cos(psi), np.sin(psi)
    # body = R_z(ψ)ᵀ · ned for a level vehicle
    body = np.stack([c * ned[0] + s * ned[1], -s * ned[0] + c * ned[1], np.full_like(psi, ned[2])], axis=1)
    seen = other.correct(reference.uncorrect(body))
    error = np.arctan2(-seen[:, 1], seen[:, 0]) - np.arctan2(-body[:, 1], body[:, 0])
    error = (error + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.max(np.abs(error))))


def _before(outcome: CompassOutcome, field_ned_ut: ArrayLike | None) -> dict[str, float | None]:
    from gcs_magcal.gate import relative_spread

    fit = outcome.fit
    if fit is None or outcome.current is None or len(outcome.raw_ut) == 0:
        return {"heading_error_deg": None, "residual_rms_ut": None}
    raw = outcome.raw_ut[np.asarray(fit.inliers, bool)] if len(fit.inliers) == len(outcome.raw_ut) else outcome.raw_ut
    strength = fit.calibration.field_strength
    return {
        "heading_error_deg": _finite(level_heading_error_deg(fit.calibration, outcome.current, field_ned_ut)),
        "residual_rms_ut": _finite(relative_spread(outcome.current, raw) * strength),
    }


def _finite(value: Any) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _floats(array: Any) -> list:
    return np.asarray(array, dtype=float).tolist()


def compass_entry(outcome: CompassOutcome, field_ned_ut: ArrayLike | None = None) -> dict[str, Any]:
    """One element of the report's ``compasses`` list (DESIGN.md keys first, then extras)."""
    fit = outcome.fit
    entry: dict[str, Any] = {
        "instance": outcome.instance,
        "device_id": outcome.device_id,
        "samples": len(outcome.raw_ut),
        "coverage": round(float(outcome.coverage), 4),
        "model": None, "offset_ut": None, "matrix": None, "field_strength_ut": None,
        "residual_rms_ut": None, "offset_std_ut": None, "heading_error_deg": None,
        "params": {k: float(v) for k, v in outcome.params.items()},
        "accepted": bool(outcome.accepted),
        "reasons": list(outcome.reasons) or ([outcome.fit_error] if outcome.fit_error else []),
    }
    if fit is not None:
        cal = fit.calibration
        entry.update({
            "model": fit.model,
            "offset_ut": _floats(cal.offset),
            "matrix": _floats(cal.matrix),
            "field_strength_ut": float(cal.field_strength),
            "residual_rms_ut": _finite(fit.residual_rms),
            "offset_std_ut": _floats(fit.offset_std),
            "heading_error_deg": _finite(fit.heading_error_deg),
        })
    entry["samples_received"] = int(outcome.received)
    entry["old_params"] = {k: float(v) for k, v in outcome.old_params.items()}
    entry["before"] = _before(outcome, field_ned_ut)
    entry["warnings"] = list(outcome.warnings)
    if outcome.truth is not None:
        truth = dict(outcome.truth)
        entry["truth"] = truth
        entry["offset_error_ut"] = (
            float(np.linalg.norm(np.asarray(entry["offset_ut"]) - np.asarray(truth["offset_ut"])))
            if fit is not None else None)
    return entry


def build_report(autopilot: str, outcomes: Sequence[CompassOutcome], *, field_ned_ut: ArrayLike | None = None,
                 uploaded: bool | None = None, verified: bool | None = None,
                 extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON report: ``{"autopilot", "compasses": [...]}`` plus ``uploaded``/``verified`` when known."""
    report: dict[str, Any] = {"autopilot": autopilot,
                              "compasses": [compass_entry(o, field_ned_ut) for o in outcomes]}
    if uploaded is not None:
        report["uploaded"] = bool(uploaded)
    if verified is not None:
        report["verified"] = bool(verified)
    if field_ned_ut is not None:
        report["field_ned_ut"] = _floats(field_ned_ut)
    report.update(extra or {})
    return report


def _num(value: float | None, fmt: str = ".2f", unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{fmt}}{unit}"


def format_report(report: Mapping[str, Any]) -> str:
    """The human report of a :func:`build_report` document (plain text, fits 80 columns)."""
    lines = [f"Compass calibration report ({report['autopilot']})"]
    for c in report["compasses"]:
        dev = f" (device {c['device_id']})" if c.get("device_id") is not None else ""
        verdict = "ACCEPTED" if c["accepted"] else "REFUSED"
        lines.append("")
        lines.append(f"Compass {c['instance']}{dev}: {verdict}")
        lines.append(f"  samples        {c['samples']} fitted (of {c.get('samples_received', c['samples'])} received), "
                     f"{c['coverage']:.0%} of directions covered")
        before = c.get("before") or {}
        if c["model"] is not None:
            lines.append(f"  heading error  {_num(before.get('heading_error_deg'), '.1f', '°')} now → "
                         f"{_num(c['heading_error_deg'], '.2f', '°')} predicted after")
            lines.append(f"  residual       {_num(before.get('residual_rms_ut'), '.2f', ' µT')} now → "
                         f"{_num(c['residual_rms_ut'], '.2f', ' µT')} after")
            std = c["offset_std_ut"]
            lines.append("  offset         " + ", ".join(f"{o:+.2f}" for o in c["offset_ut"])
                         + " µT  ± " + ", ".join(f"{s:.2f}" for s in std) + " µT (1σ)")
            lines.append(f"  field          {c['field_strength_ut']:.1f} µT, model {c['model']}")
        if "truth" in c and c.get("offset_error_ut") is not None:
            lines.append("  truth offset   " + ", ".join(f"{o:+.2f}" for o in c["truth"]["offset_ut"])
                         + f" µT  (error {c['offset_error_ut']:.2f} µT)")
        for reason in c["reasons"]:
            lines.append(f"  ✗ {reason}")
        for warning in c.get("warnings", []):
            lines.append(f"  ! {warning}")
        if c["params"]:
            lines.append("  parameter plan (old → new):")
            old = c.get("old_params", {})
            for name, value in c["params"].items():
                was = old.get(name)
                lines.append(f"    {name:<18} {_num(was, '.4g'):>10} → {value:.4g}")
    if "uploaded" in report:
        lines.append("")
        lines.append(f"uploaded: {'yes' if report['uploaded'] else 'no'}"
                     + (f", verified: {'yes' if report.get('verified') else 'no'}" if "verified" in report else ""))
    return "\n".join(lines)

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
import re
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.numbers import fmt, pct

#: the onboard result agrees with ours within our predicted heading error, but never finer than this
ONBOARD_AGREE_FLOOR_DEG = 0.1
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
    onboard: Mapping[str, Any] | None = None  # the autopilot's own result (OnboardLog.summary)
    rotation: Any = None  # gcs_magcal.checks.rotation.RotationCheck (None: no attitude was looked at)
    rotation_target: Any = None  # the rotation the plan writes (firmware.rotations.Rotation), if it changes
    rotation_calibration: Calibration | None = None  # the fit in the body frame of rotation_target
    silent: bool = False  # the parameters list it, but it sent no reading: left out, never planned
    mount: Mapping[str, Any] | None = None  # firmware.mounts.MountLog.summary: changes, external evidence


def level_heading_error_deg(reference: Calibration, other: Calibration,
                            field_ned_ut: ArrayLike | None = None, step_deg: float = 2.0,
                            reference_to_body: ArrayLike | None = None,
                            other_to_body: ArrayLike | None = None) -> float:
    """Worst heading error of a level vehicle corrected by ``other`` when ``reference`` is the truth.

    ``reference_to_body`` / ``other_to_body``: rotations from each calibration's output to the
    body frame when they differ (a mount rotation found: the truth is R_found's frame, the
    firmware now applies R_in_force); identity by default."""
    ned = np.asarray(_DEFAULT_FIELD_NED_UT if field_ned_ut is None else field_ned_ut, dtype=float)
    ned = ned * (reference.field_strength / np.linalg.norm(ned))
    psi = np.radians(np.arange(0.0, 360.0, step_deg))
    c, s = np.cos(psi), np.sin(psi)
    # body = R_z(ψ)ᵀ · ned for a level vehicle
    body = np.stack([c * ned[0] + s * ned[1], -s * ned[0] + c * ned[1], np.full_like(psi, ned[2])], axis=1)
    r_ref = np.eye(3) if reference_to_body is None else np.asarray(reference_to_body, dtype=float)
    r_other = np.eye(3) if other_to_body is None else np.asarray(other_to_body, dtype=float)
    seen = other.correct(reference.uncorrect(body @ np.linalg.inv(r_ref).T)) @ r_other.T
    error = np.arctan2(-seen[:, 1], seen[:, 0]) - np.arctan2(-body[:, 1], body[:, 0])
    error = (error + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.max(np.abs(error))))


def _before(outcome: CompassOutcome, field_ned_ut: ArrayLike | None) -> dict[str, Any]:
    from gcs_magcal.checks.gate import relative_spread

    fit = outcome.fit
    if fit is None or outcome.current is None or len(outcome.raw_ut) == 0:
        return {"heading_error_deg": None, "residual_rms_ut": None}
    raw = outcome.raw_ut[np.asarray(fit.inliers, bool)] if len(fit.inliers) == len(outcome.raw_ut) else outcome.raw_ut
    strength = fit.calibration.field_strength
    flight = hasattr(fit, "effective_calibration")
    out = {
        # a flight fit's truth at its mean current (its offset holds k·t̄); the in-force MOT is not counted
        "heading_error_deg": _finite(level_heading_error_deg(
            fit.effective_calibration() if flight else fit.calibration,
            outcome.current, field_ned_ut, **_mount_frames(outcome))),
        "residual_rms_ut": _finite(relative_spread(outcome.current, raw) * strength),
    }
    if flight:  # the same at zero current: the offsets' and matrix's share, without the motors'
        out["heading_error_zero_current_deg"] = _finite(level_heading_error_deg(
            fit.effective_calibration(0.0), outcome.current, field_ned_ut, **_mount_frames(outcome)))
        out["mean_motor_input"] = _finite(fit.mean_motor_input)
        out["motor_kind"] = fit.motor_kind
    return out


def now_line(compass: Mapping[str, Any]) -> str | None:
    """Why a flight's heading error "now" is large, from the ``before`` fields: the motors' field
    at the mean current (not compensated in force) against the offsets' share at zero current."""
    before = compass.get("before") or {}
    zero, mean = before.get("heading_error_zero_current_deg"), before.get("heading_error_deg")
    if zero is None or mean is None or not before.get("motor_kind"):
        return None
    t_mean = before.get("mean_motor_input") or 0.0
    at = f"{t_mean:.3g} A" if before["motor_kind"] == "current" else f"throttle {t_mean:.2f}"
    why = (": the motors' field there, not compensated now, outweighs the horizontal field"
           if mean >= 90.0 else " (the motors' field, not compensated now, included)")
    zero_at = "0 A" if before["motor_kind"] == "current" else "zero throttle"
    return f"{mean:.1f}° at the mean {at}{why}; {zero:.1f}° at {zero_at} (offsets and matrix alone)"


def _mount_frames(outcome: CompassOutcome) -> dict[str, Any]:
    """(fit → body, in force → body) when the rotation check found another mount: the heading
    "now" then includes the wrong rotation. ArduPilot fits in the in-force body frame
    (P = R_found R_in⁻¹ turns it into the true one); PX4 in the sensor frame."""
    check = outcome.rotation
    if check is None or getattr(check, "status", None) != "found" or check.in_force is None \
            or check.in_force.matrix is None:
        return {}
    found, in_force = check.found.matrix, check.in_force.matrix
    if check.found.firmware == "ardupilot":
        return {"reference_to_body": found @ np.linalg.inv(in_force)}
    return {"reference_to_body": found, "other_to_body": in_force}


def _finite(value: Any) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _floats(array: Any) -> list:
    return np.asarray(array, dtype=float).tolist()


def onboard_entry(outcome: CompassOutcome, field_ned_ut: ArrayLike | None = None) -> dict[str, Any] | None:
    """The ``onboard`` object of a compass: the autopilot's own result beside ours.

    ``offset_ut`` / ``matrix`` in our convention (corrected = A (raw − b)); ``fitness`` in mG as
    the firmware reports it; ``heading_error_deg`` = :func:`level_heading_error_deg` with our fit
    as the reference; ``difference_ut`` = |b_onboard − b_ours|; ``residual_rms_ut`` = the onboard
    calibration's spread of |corrected| on our samples (inliers), scaled to our field strength.
    """
    from gcs_magcal.checks.gate import relative_spread

    onboard = outcome.onboard
    if onboard is None:
        return None
    cal: Calibration | None = onboard.get("calibration")
    entry: dict[str, Any] = {
        "status": onboard.get("status"), "fitness": _finite_or_none(onboard.get("fitness_mg")),
        "offset_ut": None if cal is None else _floats(cal.offset),
        "matrix": None if cal is None else _floats(cal.matrix),
        "params": {k: float(v) for k, v in (onboard.get("params") or {}).items()},
        "orientation": onboard.get("orientation"), "heading_error_deg": None, "difference_ut": None,
        "residual_rms_ut": None, "accepted": bool(onboard.get("accepted")), "reason": onboard.get("reason"),
        "completion_pct": onboard.get("completion_pct"), "attempts": list(onboard.get("attempts") or []),
    }
    fit = outcome.fit
    if cal is not None and fit is not None:
        ours = fit.calibration
        entry["heading_error_deg"] = _finite(level_heading_error_deg(ours, cal, field_ned_ut))
        if fit.heading_error_deg is not None and math.isfinite(fit.heading_error_deg):
            # the two agree within our uncertainty, never finer than ONBOARD_AGREE_FLOOR_DEG
            entry["agree_within_deg"] = max(float(fit.heading_error_deg), ONBOARD_AGREE_FLOOR_DEG)
        entry["difference_ut"] = _finite(np.linalg.norm(cal.offset - ours.offset))
        raw = outcome.raw_ut
        if len(fit.inliers) == len(raw):
            raw = raw[np.asarray(fit.inliers, bool)]
        if len(raw):
            entry["residual_rms_ut"] = _finite(relative_spread(cal, raw) * ours.field_strength)
    return entry


def _finite_or_none(value: Any) -> float | None:
    return None if value is None else _finite(value)


def rotation_entry(outcome: CompassOutcome) -> dict[str, Any]:
    """The ``rotation`` object of a compass: ``in_force``, ``found``, ``changed``, ``checked`` (enum
    values with words, see rotation_check.to_json); when the plan changes the rotation, the
    offsets and matrix as written (``offset_ut`` / ``matrix``, in the new body frame)."""
    from gcs_magcal.checks.rotation import to_json

    if outcome.rotation is None:
        return {"checked": False, "status": "not_checked", "in_force": None, "found": None, "changed": False,
                "reason": "no fit" if outcome.fit is None else "no attitude with these samples"}
    entry = to_json(outcome.rotation)
    entry["changed"] = outcome.rotation_target is not None and bool(outcome.params)
    if outcome.mount is not None:
        entry["mount"] = dict(outcome.mount)
    if outcome.rotation_calibration is not None:
        entry["offset_ut"] = _floats(outcome.rotation_calibration.offset)
        entry["matrix"] = _floats(outcome.rotation_calibration.matrix)
    return entry


def rotation_line(rotation: Mapping[str, Any]) -> str:
    """``rotation       0 (none) in force → 6 (yaw 270°) found by the attitude: changed``."""
    def named(r: Mapping[str, Any] | None) -> str:
        return "?" if r is None else f"{r['value']} ({r['words']})"

    head = "rotation       "
    if not rotation.get("checked"):
        return head + f"not checked: {rotation.get('reason') or 'no attitude'}"
    status = rotation.get("status")
    if status == "found":
        tail = "changed" if rotation.get("changed") else "not changed"
        return head + f"{named(rotation['in_force'])} in force → {named(rotation['found'])} found: {tail}"
    if status == "confirmed":
        rms = fmt(rotation["best_rms_deg"], 1)
        return head + f"{named(rotation['in_force'])} confirmed by the attitude ({rms}° RMS)"
    if status == "ambiguous":
        alike = rotation.get("n_fitting", len(rotation["fitting"]))  # "fitting" holds at most 12
        return head + f"{named(rotation['in_force'])} in force; {alike} fit the attitude alike"
    return head + f"{named(rotation['in_force'])} in force; none fits the attitude"


def mount_lines(mount: Mapping[str, Any]) -> list[str]:
    """``mount          COMPASS_ORIENT 0 → 4 at 47.3 s: the onboard calibrator …`` per change,
    then ``external       yes: …`` when a change or evidence other than COMPASS_EXTERNn decided."""
    lines = []
    for change in mount.get("changes") or []:
        when = "" if change.get("time_s") is None else f" at {fmt(change['time_s'], 1)} s"
        lines.append(f"mount          {change['param']} {change['old']} → {change['new']}{when}: "
                     f"{change['words']}")
    if lines or mount.get("evidence_source") == "onboard":
        answer = {True: "yes", False: "no", None: "not known"}[mount.get("external")]
        lines.append(f"external       {answer}: {mount.get('external_evidence')}")
    return lines


_MOTOR_PARAM = re.compile(r"^(COMPASS\d?_MOT\d?_[XYZ]|COMPASS_MOTCT|CAL_MAG\d_[XYZ]COMP|CAL_MAG_COMP_TYP)$")


def motor_entry(outcome: CompassOutcome) -> dict[str, Any]:
    """The ``motor`` entry of a flight fit: ``type`` (current | throttle | None when not fitted),
    ``vector`` k (µT per A or per unit throttle, fitting frame: raw = A⁻¹h + b + k t), ``std``
    its 1σ, ``compensation_ut`` = −A k (what ArduPilot adds after its correction), ``params``
    the plan's motor parameters, ``note`` why it was not fitted."""
    fit = outcome.fit
    return {
        "type": fit.motor_kind,
        "vector": None if fit.motor_vector is None else _floats(fit.motor_vector),
        "std": None if fit.motor_std is None else _floats(fit.motor_std),
        "compensation_ut": None if fit.compensation is None else _floats(fit.compensation),
        "compensation_mg": None if fit.compensation is None else _floats(10.0 * np.asarray(fit.compensation)),
        "params": {k: float(v) for k, v in outcome.params.items() if _MOTOR_PARAM.match(k)},
        "note": fit.motor_note or None,
        "inclination_deg": _finite(fit.inclination_deg),
        "inclination_igrf_deg": _finite(fit.inclination_prior_deg),
        "excluded": dict(fit.excluded),
    }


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
        "silent": bool(outcome.silent),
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
            # the matrix's 1σ per entry, and why a σ is larger than the noise alone would give
            "matrix_std": _floats(fit.matrix_std),
            "sigma_notes": list(getattr(fit, "sigma_notes", ())),
        })
    entry["samples_received"] = int(outcome.received)
    entry["old_params"] = {k: float(v) for k, v in outcome.old_params.items()}
    entry["before"] = _before(outcome, field_ned_ut)
    entry["warnings"] = list(outcome.warnings)
    if outcome.onboard is not None:
        entry["onboard"] = onboard_entry(outcome, field_ned_ut)
    entry["rotation"] = rotation_entry(outcome)
    if fit is not None and hasattr(fit, "motor_vector"):  # a flight fit (gcs_magcal.fit.aided)
        entry["motor"] = motor_entry(outcome)
    if outcome.truth is not None:
        truth = dict(outcome.truth)
        entry["truth"] = truth
        entry["offset_error_ut"] = (
            float(np.linalg.norm(np.asarray(entry["offset_ut"]) - np.asarray(truth["offset_ut"])))
            if fit is not None else None)
    return entry


def build_report(autopilot: str, outcomes: Sequence[CompassOutcome], *, field_ned_ut: ArrayLike | None = None,
                 uploaded: bool | None = None, verified: bool | None = None,
                 extra: Mapping[str, Any] | None = None, firmware: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON report: ``{"autopilot", "compasses": [...]}`` plus ``uploaded``/``verified`` when known
    and ``firmware`` (``{"name", "version", "complete_param_list"}``, the session's ``firmware_info()``)."""
    report: dict[str, Any] = {"autopilot": autopilot,
                              "compasses": [compass_entry(o, field_ned_ut) for o in outcomes]}
    if firmware is not None:
        report["firmware"] = dict(firmware)
    if uploaded is not None:
        report["uploaded"] = bool(uploaded)
    if verified is not None:
        report["verified"] = bool(verified)
    if field_ned_ut is not None:
        report["field_ned_ut"] = _floats(field_ned_ut)
    report.update(extra or {})
    return report


#: the terminal width every human line fits (an 80×24 terminal, the coach screen's size)
WIDTH = 80


def wrap(text: str, indent: str = "", subsequent: str | None = None, width: int = WIDTH) -> list[str]:
    """``text`` as lines of at most ``width`` columns, the first starting with ``indent``, the
    rest with ``subsequent`` (default: ``indent`` and two spaces). Words are never split, so a
    file path longer than the width stays whole, on a line of its own (or after a lone leading
    label such as ``error:``), ready to copy."""
    rest = indent + "  " if subsequent is None else subsequent
    options = {"break_long_words": False, "break_on_hyphens": False}
    lines = textwrap.wrap(text, width, initial_indent=indent, subsequent_indent=rest, **options)
    if len(lines) > 1 and len(lines[0].split()) == 1:
        # a lone "error:" above a path too long to join it: keep the label with the path
        path, _, tail = " ".join(line.strip() for line in lines[1:]).partition(" ")
        lines = [f"{lines[0]} {path}", *textwrap.wrap(tail, width, initial_indent=rest, subsequent_indent=rest,
                                                       **options)]
    return lines or [indent.rstrip()]


def fit_width(text: str, width: int = WIDTH) -> str:
    """``text`` with every line longer than ``width`` wrapped under its own indentation (lines
    that fit are kept exactly, so tables stay aligned): the net under every message printed."""
    out: list[str] = []
    for line in text.split("\n"):
        if len(line) <= width:
            out.append(line)
            continue
        lead = line[: len(line) - len(line.lstrip())]
        out += wrap(line.strip(), lead, lead + "  ", width)
    return "\n".join(out)


def _grouped(warnings: Sequence[str]) -> list[str]:
    """Warnings that end in the same advice said once: "A: do X", "B: do X" → "A; B: do X"
    (PX4's "… changes by 0.0011 (≤ 0.005): PX4 applies it only after a reboot", per parameter)."""
    subjects: dict[str, list[str]] = {}
    for warning in warnings:
        subject, sep, advice = warning.rpartition(": ")
        subjects.setdefault(advice if sep else warning, []).append(subject if sep else "")
    return [f"{'; '.join(s for s in subject if s)}: {advice}" if any(subject) else advice
            for advice, subject in subjects.items()]


def _vec(values: Sequence[float], decimals: int = 2, sign: bool = True) -> str:
    return ", ".join(fmt(v, decimals, sign=sign) for v in values)


def format_report(report: Mapping[str, Any]) -> str:
    """The human report of a :func:`build_report` document (plain text, fits 80 columns)."""
    lines = [f"Compass calibration report ({report['autopilot']})"]
    summaries: dict[tuple[str, ...], int] = {}  # a compass's result lines → the first compass with them
    for c in report["compasses"]:
        dev = f" (device {c['device_id']})" if c.get("device_id") is not None else ""
        verdict = "SILENT" if c.get("silent") else "ACCEPTED" if c["accepted"] else "REFUSED"
        lines.append("")
        lines.append(f"Compass {c['instance']}{dev}: {verdict}")
        if not c.get("silent"):
            lines.append(f"  samples        {c['samples']} fitted (of {c.get('samples_received', c['samples'])} "
                         f"received), {pct(c['coverage'])} of directions covered")
        before = c.get("before") or {}
        if c["model"] is not None:
            std = c["offset_std_ut"]
            summary = (
                f"  heading error  {fmt(before.get('heading_error_deg'), 1, unit='°')} now → "
                f"{fmt(c['heading_error_deg'], 2, unit='°')} predicted after",
                f"  residual       {fmt(before.get('residual_rms_ut'), 2, unit=' µT')} now → "
                f"{fmt(c['residual_rms_ut'], 2, unit=' µT')} after",
                "  offset         " + _vec(c["offset_ut"]) + " µT  ± " + _vec(std, sign=False) + " µT (1σ)",
                f"  field          {fmt(c['field_strength_ut'], 1)} µT, model {c['model']}",
            )
            if summary in summaries:
                # two streams with the very same readings (SITL's identical compasses 2 and 3,
                # or one sensor reported twice): say so once instead of repeating the block
                lines.append(f"  fit            the same as compass {summaries[summary]}'s "
                             "(identical readings)")
            else:
                summaries[summary] = c["instance"]
                lines.extend(summary)
        if c.get("motor"):
            lines += wrap(motor_line(c["motor"]), "  ", " " * 17)
        if (now := now_line(c)) is not None:
            lines += wrap(now, "  now, why       ", " " * 17)
        for note in c.get("sigma_notes") or []:
            lines += wrap(f"σ is larger: {note}", "  ", " " * 17)
        if "truth" in c and c.get("offset_error_ut") is not None:
            lines.append("  truth offset   " + _vec(c["truth"]["offset_ut"])
                         + f" µT  (error {fmt(c['offset_error_ut'])} µT)")
        if c.get("onboard"):
            lines.extend(_onboard_lines(c, c["onboard"]))
        if c.get("rotation") and not c.get("silent"):
            lines += wrap(rotation_line(c["rotation"]), "  ", " " * 17)
            for line in mount_lines(c["rotation"].get("mount") or {}):
                lines += wrap(line, "  ", " " * 17)
        for reason in c["reasons"]:
            lines += wrap(f"✗ {reason}", "  ", "    ")
        for warning in _grouped(c.get("warnings", [])):
            lines += wrap(f"! {warning}", "  ", "    ")
        if c["params"]:
            lines.append("  parameter plan (old → new):")
            old = c.get("old_params", {})
            for name, value in c["params"].items():
                was = old.get(name)
                lines.append(f"    {name:<18} {fmt(was, significant=4):>10} → {fmt(value, significant=4)}")
    if "uploaded" in report:
        lines.append("")
        lines.append(f"uploaded: {'yes' if report['uploaded'] else 'no'}"
                     + (f", verified: {'yes' if report.get('verified') else 'no'}" if "verified" in report else ""))
    return fit_width("\n".join(lines))


def motor_line(m: Mapping[str, Any]) -> str:
    """One line on a flight fit's motor term and field (wrapped by the caller)."""
    unit = "A" if m.get("type") == "current" else "full throttle"
    if m.get("compensation_ut") is None:
        head = f"motor          not fitted: {m.get('note') or 'no motor input'}"
    else:
        comp = _vec(m["compensation_mg"])
        head = f"motor          compensation {comp} mG per {unit} (from the {m['type']})"
    inc, igrf = m.get("inclination_deg"), m.get("inclination_igrf_deg")
    if inc is not None and igrf is not None:
        head += f"; inclination {fmt(inc)}° (IGRF {fmt(igrf)}°)"
    left = ", ".join(f"{v} {k}" for k, v in (m.get("excluded") or {}).items() if v)
    return head + (f"; left out: {left}" if left else "")


def _onboard_lines(c: Mapping[str, Any], o: Mapping[str, Any]) -> list[str]:
    """The onboard result beside ours, and which is better and why (each line ≤ 78 columns)."""
    status = str(o.get("status") or "unknown").replace("_", " ")
    fitness = "" if o.get("fitness") is None else f", fitness {fmt(o['fitness'])} mG"
    saved = ", accepted" if o.get("accepted") else ""
    lines = [f"  onboard        {status}{fitness}{saved}"]
    for n, attempt in enumerate(o.get("attempts") or [], 1):
        why = f": {attempt['reason']}" if attempt.get("reason") else ""
        lines.append(f"  attempt {n:<6} {attempt['outcome']}{why}"[:78])
    if o.get("offset_ut") is None:
        return [*lines, "  verdict        no onboard result to compare with ours"]
    lines.append("  onboard offset " + _vec(o["offset_ut"])
                 + f" µT (ours {fmt(o.get('difference_ut'), unit=' µT')} away)")
    ours = c.get("heading_error_deg")
    theirs = o.get("heading_error_deg")
    lines.append(f"  heading        ours ±{fmt(ours, unit='°')} predicted; "
                 f"onboard {fmt(theirs, unit='°')} from ours")
    if o.get("residual_rms_ut") is not None and c.get("residual_rms_ut") is not None:
        lines.append(f"  residual       ours {fmt(c['residual_rms_ut'])} µT; "
                     f"onboard {fmt(o['residual_rms_ut'])} µT (same samples)")
    lines.append("  verdict        " + _onboard_verdict(c, o))
    return lines


def _onboard_verdict(c: Mapping[str, Any], o: Mapping[str, Any]) -> str:
    if o.get("status") != "success":
        return "the onboard run did not succeed: use ours"
    ours, theirs = c.get("heading_error_deg"), o.get("heading_error_deg")
    if ours is None or theirs is None:
        return "no fit of ours to compare with"
    within = o.get("agree_within_deg", max(ours, ONBOARD_AGREE_FLOOR_DEG))
    if theirs <= within:
        return f"they agree within our uncertainty (±{fmt(within)}°)"
    worse = (o.get("residual_rms_ut") or 0.0) > 1.05 * (c.get("residual_rms_ut") or 0.0)
    why = "; fits our samples worse" if worse else ""
    return f"{fmt(theirs)}° off ours, beyond our ±{fmt(ours)}°{why}"

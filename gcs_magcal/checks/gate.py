"""The upload gate: decide whether a fit may be written to the vehicle, and say why not.

Pure logic (no I/O). A fit is accepted only when every check passes:

1. **Residual vs noise** — the RMS of |A (x − b)| − H over the inliers must be at most
   ``k·σ`` (σ = the sensor's noise, from a still period when the caller has one, else the
   fit's own σ̂) and at most the firmware's own fitness limit (ArduPilot COMPASS_CAL_FIT, RMS mG,
   doubled for secondary/internal compasses — ardupilot.md §1.4). A residual far above the noise
   means the ellipsoid model does not describe the data (something magnetic moved, or a field
   disturbance during collection).
2. **Coverage** — enough of the 80 geodesic sections lit: the policy's fraction of all of them,
   or, when the session passes a :class:`~gcs_magcal.coach.coverage_need.CoverageNeed` and the mask,
   that need (a heavy vehicle: 75 % of the sections it can reach yawed and tilted — the same
   rule the coach follows).
3. **Field strength** — the fitted radius (before anchoring) must lie inside the firmware's
   radius window (ArduPilot 150–950 mG, PX4 0.2–0.7 G) and, when the vehicle's position is known,
   within a relative tolerance of the IGRF total intensity there.
4. **Offsets and matrix window** — the parameters as encoded for the firmware
   (``Firmware.encode``) must pass the firmware's own acceptance rules (``Firmware.check``,
   limits from its profile and the vehicle's parameters): ArduPilot |OFS_i| and the OFS vector
   length below COMPASS_OFFS_MAX (else "Compass offsets too high" at arming), 0.2 < DIA < 5,
   |ODI| < 1 (COMPASS_SCALE is written only inside its 1/1.5–1.5 window); PX4 SCALE 0.1–3 and a
   positive-definite S. Soft findings (``Firmware.notes``: PX4 warns above 1.3 G of offset) are
   warnings, never refusals.
5. **Not worse than now** — on the same raw samples, the relative spread of |corrected|
   (RMS of |c|/median|c| − 1) of the new calibration must not exceed the current one's by more
   than a small margin; a refit that degrades a good calibration is refused.

6. **Mount rotation** (:func:`judge_rotation`, on the session's
   :mod:`~gcs_magcal.checks.rotation` result): refused when no rotation of the enum makes the
   corrected field agree with the attitude and IGRF, when the one in force does not fit and
   several others do, or when an internal compass disagrees with the board rotation; a rotation
   found for an external compass is written instead of refused.

``force=True`` turns refusals into warnings (the decision says it was forced). The limits come
from the firmware profile (``Firmware.limits``) and the vehicle's parameters, never from here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage_need import COVERAGE_FRACTION, CoverageNeed
from gcs_magcal.firmware.base import UT_PER_UNIT
from gcs_magcal.numbers import fmt, pct

_MG_PER_UT = 1.0 / UT_PER_UNIT["mG"]


@dataclass(frozen=True)
class GatePolicy:
    """Tool-side tolerances (the firmware's hard windows come from its profile)."""

    residual_noise_factor: float = 3.0  # residual RMS may be at most this many σ
    residual_floor_ut: float = 0.3  # ... but never less than this (int16-mG quantisation, ~0.03 µT σ)
    coverage_min: float = COVERAGE_FRACTION  # fraction of the 80 sections lit (no CoverageNeed given)
    strength_tolerance: float = 0.25  # |fitted radius / IGRF − 1|
    worse_margin: float = 1.10  # new spread may exceed the current one by 10 % (noise)
    worse_floor: float = 0.002  # ... or by 0.2 % of H, whichever is larger


@dataclass(frozen=True)
class Check:
    """One gate check: its name, whether it passed, and the pilot-facing sentence."""

    name: str
    passed: bool
    message: str
    warning: bool = False  # True: reported but never blocks (e.g. PX4's large-offset warning)


@dataclass(frozen=True)
class GateDecision:
    """The gate's verdict for one compass."""

    stream_index: int
    accepted: bool
    forced: bool
    checks: tuple[Check, ...]
    reasons: list[str] = field(default_factory=list)  # every failed check, in words
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "forced": self.forced, "reasons": list(self.reasons),
                "warnings": list(self.warnings)}


@dataclass(frozen=True)
class FirmwareLimits:
    """The parts of the firmware's window the gate checks itself, in µT.

    The parameter windows (offsets vs COMPASS_OFFS_MAX, DIA/ODI, PX4 SCALE, positive definite)
    are the firmware module's own ``check``/``notes``; this adds what it cannot see: the fitted
    radius window and the fitness limit.
    """

    radius_min_ut: float
    radius_max_ut: float
    fit_rms_max_ut: float | None
    fit_param: str | None = None  # the parameter the fitness limit comes from (COMPASS_CAL_FIT)
    fit_param_value: float | None = None  # its value, in its own unit (RMS mG)
    fit_factor: float = 1.0  # the limit is this × the parameter (2: a secondary or internal compass)


_UNIT_SUFFIXES = (("_ut", "uT"), ("_mg", "mG"), ("_g", "G"))


def _limit_ut(limits: Mapping[str, float], base: str) -> float | None:
    """``limits[base + "_ut" | "_mg" | "_g"]`` in µT (the profile states the unit in the key)."""
    for suffix, unit in _UNIT_SUFFIXES:
        if base + suffix in limits:
            return float(limits[base + suffix]) * UT_PER_UNIT[unit]
    return None


def firmware_limits(firmware: Any, params: Mapping[str, float], stream_index: int) -> FirmwareLimits:
    """The radius window (profile ``[limits]`` radius_min/max) and, on ArduPilot, the vehicle's
    COMPASS_CAL_FIT (RMS mG), doubled for a secondary or internal compass as the onboard
    calibrator does (ardupilot.md §1.4)."""
    limits = firmware.limits
    fit_rms_max = None
    factor = 1.0
    cal_fit = firmware.profile.globals.get("cal_fit")
    if cal_fit in params:
        external = firmware.names(params, stream_index).get("external")
        if stream_index > 0 or (external in params and params[external] == 0):
            factor = 2.0
        fit_rms_max = factor * float(params[cal_fit]) * UT_PER_UNIT["mG"]
    radius_min = _limit_ut(limits, "radius_min")
    radius_max = _limit_ut(limits, "radius_max")
    return FirmwareLimits(radius_min if radius_min is not None else 0.0,
                          radius_max if radius_max is not None else float("inf"), fit_rms_max,
                          cal_fit if fit_rms_max is not None else None,
                          float(params[cal_fit]) if fit_rms_max is not None else None, factor)


def relative_spread(calibration: Calibration, raw_ut: ArrayLike) -> float:
    """RMS of |c|/median(|c|) − 1 for c = A (raw − b): how far the corrected field is from a sphere.

    Relative, so a calibration anchored to a different strength (ArduPilot with SCALE unset keeps
    the fitted radius) compares fairly with one anchored to IGRF.
    """
    magnitude = np.linalg.norm(calibration.correct(raw_ut), axis=1)
    centre = float(np.median(magnitude))
    if not centre > 0:
        return float("inf")
    return float(np.sqrt(np.mean((magnitude / centre - 1.0) ** 2)))


def evaluate(result: Any, raw_ut: ArrayLike, *, firmware: Any, params: Mapping[str, float], stream_index: int,
             coverage_fraction: float, expected_strength_ut: float | None = None,
             sensor_noise_ut: float | None = None, current: Calibration | None = None,
             policy: GatePolicy | None = None, force: bool = False,
             coverage_need: CoverageNeed | None = None, coverage_mask: ArrayLike | None = None) -> GateDecision:
    """Run every check on ``result`` (a :class:`gcs_magcal.fit.FitResult`) for one compass.

    ``raw_ut`` are the samples the fit used (fitting frame, µT); ``current`` is the calibration in
    force on the vehicle (default: ``firmware.current_calibration(params, stream_index)``). On
    PX4 pass a firmware bound to the vehicle's sensors (``with_device_ids``) so the right slot is judged.
    ``coverage_need`` with ``coverage_mask`` (80 bools, the sections lit) judges coverage by that
    need instead of ``coverage_fraction`` against ``policy.coverage_min``.
    """
    policy = policy or GatePolicy()
    limits = firmware_limits(firmware, params, stream_index)
    cal: Calibration = result.calibration
    raw = np.asarray(raw_ut, dtype=float)
    inliers = np.asarray(getattr(result, "inliers", np.ones(len(raw), bool)), dtype=bool)
    used = raw[inliers] if inliers.shape == (len(raw),) else raw[np.all(np.isfinite(raw), axis=1)]
    if current is None:
        current = _current_calibration(firmware, params, stream_index)

    checks = [
        _check_residual(result, limits, policy, sensor_noise_ut),
        _check_coverage(coverage_fraction, policy) if coverage_need is None
        else _check_coverage_need(coverage_need, coverage_mask),
        *_check_strength(result, limits, policy, expected_strength_ut),
        *_check_firmware_window(cal, firmware, params, stream_index),
        _check_not_worse(cal, current, used, policy),
    ]
    checks = [c for c in checks if c is not None]
    reasons = [c.message for c in checks if not c.passed and not c.warning]
    warnings = [c.message for c in checks if c.warning and not c.passed]
    accepted = not reasons
    if reasons and force:
        warnings = [f"FORCED past the gate: {r}" for r in reasons] + warnings
        accepted = True
    return GateDecision(stream_index, accepted, bool(reasons) and force, tuple(checks), reasons, warnings)


def _current_calibration(firmware: Any, params: Mapping[str, float], stream_index: int) -> Calibration | None:
    """The calibration in force, or None when the parameters do not tell (the comparison is then skipped)."""
    from gcs_magcal.firmware import FirmwareError

    try:
        return firmware.current_calibration(params, stream_index)
    except FirmwareError:
        return None


def _check_residual(result: Any, limits: FirmwareLimits, policy: GatePolicy,
                    sensor_noise_ut: float | None) -> Check:
    """Residual RMS against max(floor, k·σ) and the firmware's fitness limit. A limit below the
    noise floor of the readings (σ: the still period's noise, else the fit's σ̂; a residual
    RMS of |corrected| − H cannot fall below it) can be met by no fit: the refusal then names
    the parameter, its value, the floor and the value to set (the one our own bound needs)."""
    rms = float(result.residual_rms)
    sigma = sensor_noise_ut if sensor_noise_ut is not None else getattr(result, "noise_std", None)
    known = sigma is not None and bool(np.isfinite(sigma))
    bound = policy.residual_floor_ut
    why = ""
    if known:
        bound = max(bound, policy.residual_noise_factor * float(sigma))
        source = "sensor noise" if sensor_noise_ut is not None else "noise the fit shows"
        why = f" ({policy.residual_noise_factor:g}× the {source} of {fmt(float(sigma))} µT)"
    own_bound, own_why = bound, why
    firmware_bound = limits.fit_rms_max_ut is not None and limits.fit_rms_max_ut < bound
    if firmware_bound:
        bound, why = limits.fit_rms_max_ut, f" (the firmware's own fit limit, {_fit_param_words(limits)})"
    if np.isfinite(rms) and rms <= bound:
        return Check("residual", True, f"fit residual {fmt(rms)} µT is within {fmt(bound)} µT{why}")
    surroundings = ("something magnetic may have moved near the compass, or the field changed during the "
                    "rotation — move away from steel, cars and power cables and try again")
    if firmware_bound and known and limits.fit_rms_max_ut < float(sigma):
        # the parameter, not the surroundings: no fit of these readings can meet it
        to_set = _round_up(own_bound / UT_PER_UNIT["mG"] / limits.fit_factor)
        unmet = (f"the firmware's own fit limit, {_fit_param_words(limits)}, cannot be met: it allows a fit "
                 f"residual of {fmt(limits.fit_rms_max_ut)} µT, below the noise floor these readings show "
                 f"({fmt(float(sigma))} µT): set {limits.fit_param} to {fmt(to_set, significant=4)} or more "
                 f"(ArduPilot's default is 16) and calibrate again")
        if np.isfinite(rms) and rms <= own_bound:
            return Check("residual", False, f"{unmet}; this fit's residual, {fmt(rms)} µT, is within the "
                                            f"{fmt(own_bound)} µT the noise allows")
        return Check("residual", False, f"{unmet}; and the readings do not lie on one clean ellipsoid either: "
                                        f"fit residual {fmt(rms)} µT is above {fmt(own_bound)} µT{own_why}; "
                                        f"{surroundings}")
    return Check("residual", False,
                 f"the readings do not lie on one clean ellipsoid: fit residual {fmt(rms)} µT is above "
                 f"{fmt(bound)} µT{why}; {surroundings}")


def _fit_param_words(limits: FirmwareLimits) -> str:
    """``COMPASS_CAL_FIT = 0.001 (RMS mG, doubled for this compass)``."""
    doubled = ", doubled for this compass" if limits.fit_factor != 1.0 else ""
    return f"{limits.fit_param} = {fmt(limits.fit_param_value, significant=4)} (RMS mG{doubled})"


def _round_up(value: float) -> float:
    """``value`` rounded up to two significant digits (a setting a pilot can type)."""
    if not value > 0:
        return value
    step = 10.0 ** (math.floor(math.log10(value)) - 1)
    return math.ceil(value / step - 1e-9) * step


def _check_coverage(fraction: float, policy: GatePolicy) -> Check:
    if fraction >= policy.coverage_min:
        return Check("coverage", True, f"{pct(fraction)} of all directions covered")
    return Check("coverage", False,
                 f"only {pct(fraction)} of all directions were covered ({pct(policy.coverage_min)} needed): "
                 f"keep rotating the vehicle through every orientation, including upside down and on each side")


def _check_coverage_need(need: CoverageNeed, mask: ArrayLike | None) -> Check:
    if mask is None:
        raise ValueError("a coverage need is judged on the mask of sections lit: pass coverage_mask")
    lit, needed, reachable = need.n_lit(mask), need.n_needed, need.n_reachable
    if need.max_tilt_deg is None:
        where = f"of all {reachable} sections"
        advice = "keep rotating the vehicle through every orientation, including upside down and on each side"
    else:
        where = f"of the {reachable} sections a vehicle can reach by {need.describe()}"
        advice = (f"yaw it slowly through full turns, level and tilted up to {fmt(need.max_tilt_deg, 0)}° "
                  f"nose down, nose up and to each side")
    if lit >= needed:
        return Check("coverage", True, f"{lit} {where} covered ({needed} needed)")
    return Check("coverage", False, f"only {lit} {where} were covered ({needed} needed): {advice}")


def _check_strength(result: Any, limits: FirmwareLimits, policy: GatePolicy,
                    expected_ut: float | None) -> list[Check]:
    radius = float(getattr(result, "fitted_radius", None) or result.calibration.field_strength)
    checks = []
    if not (limits.radius_min_ut < radius < limits.radius_max_ut):
        checks.append(Check("radius", False,
                            f"the measured field strength {fmt(radius, 1)} µT is outside what the firmware accepts "
                            f"({fmt(limits.radius_min_ut, 0)}–{fmt(limits.radius_max_ut, 0)} µT): the compass is "
                            f"probably saturated or next to a magnet"))
    else:
        checks.append(Check("radius", True, f"measured field strength {fmt(radius, 1)} µT is plausible"))
    if expected_ut is not None and expected_ut > 0:
        error = radius / expected_ut - 1.0
        ok = abs(error) <= policy.strength_tolerance
        text = (f"the measured field strength {fmt(radius, 1)} µT is {pct(abs(error))} "
                f"{'above' if error > 0 else 'below'} the {fmt(expected_ut, 1)} µT expected here (IGRF)")
        if ok:
            checks.append(Check("strength", True, text))
        else:
            checks.append(Check("strength", False,
                                f"{text}, more than the {pct(policy.strength_tolerance)} allowed: calibrate "
                                f"away from buildings, vehicles and steel, or check the vehicle's GPS position"))
    return checks


def _check_firmware_window(cal: Calibration, firmware: Any, params: Mapping[str, float],
                           stream_index: int) -> list[Check]:
    """The encoded parameters against the firmware's own acceptance rules (``Firmware.check``:
    COMPASS_OFFS_MAX, 0.2 < DIA < 5, |ODI| < 1; PX4 SCALE 0.1–3, positive definite) and its soft
    findings (``Firmware.notes``: PX4's 1.3 G offset warning) as warnings."""
    from gcs_magcal.firmware import FirmwareError

    try:
        encoded = firmware.encode(cal, params, stream_index)
    except FirmwareError as err:
        return [Check("firmware_window", False, f"the calibration cannot be stored on this vehicle: {err}"
                      + (f" ({err.hint})" if err.hint else ""))]
    checks = []
    problems = firmware.check(encoded, params, stream_index)
    offset_mg = float(np.linalg.norm(cal.offset)) * _MG_PER_UT
    if problems:
        checks.append(Check("firmware_window", False,
                            "the firmware would reject this calibration: " + "; ".join(problems)
                            + f" — the compass sees a strong local distortion (offset {fmt(offset_mg, 0)} mG); "
                            "move it away from magnets, motors, steel and power wires"))
    else:
        checks.append(Check("firmware_window", True, "the parameters are inside the firmware's accepted window"))
    notes = getattr(firmware, "notes", None)
    if notes is not None:
        checks += [Check("firmware_note", False, note, warning=True)
                   for note in notes(encoded, params, stream_index)]
    return checks


def _check_not_worse(cal: Calibration, current: Calibration | None, raw: np.ndarray,
                     policy: GatePolicy) -> Check | None:
    if current is None or len(raw) == 0:
        return None
    new = relative_spread(cal, raw)
    old = relative_spread(current, raw)
    bound = max(old * policy.worse_margin, old + policy.worse_floor)
    if new <= bound:
        return Check("not_worse", True,
                     f"the field strength varies by {pct(new, 1)} with the new calibration, "
                     f"{pct(old, 1)} with the current one")
    return Check("not_worse", False,
                 f"the new calibration is worse than the one already on the vehicle: the field strength varies "
                 f"by {pct(new, 1)} with it but only {pct(old, 1)} with the current one — keep the current calibration")


@dataclass(frozen=True)
class RotationDecision:
    """What the mount-rotation check means for the upload (:func:`judge_rotation`).

    ``target``: the rotation to write (None: leave the one in force); ``calibration_frame``:
    the mount whose body frame the written offsets and matrix must be in (ArduPilot; PX4
    applies its rotation after them, so nothing moves)."""

    reasons: tuple[str, ...]
    warnings: tuple[str, ...]
    target: Any = None  # gcs_magcal.firmware.rotations.Rotation


def judge_rotation(check: Any, mount: Any, *, force: bool = False) -> RotationDecision:
    """Turn a :class:`~gcs_magcal.checks.rotation.RotationCheck` into refusals, warnings and the
    rotation to write.

    * not checked: a warning says so (a CSV fit, no attitude, no position, a custom rotation);
    * found, external compass: write the rotation found (COMPASS_ORIENTn / CAL_MAGn_ROT);
    * found, internal compass: refused — its rotation is the board's (AHRS_ORIENTATION /
      SENS_BOARD_ROT), which also turns the accelerometers; it is reported, not "fixed" here;
    * no rotation fits, or the one in force does not fit and several others do: refused.

    ``force`` turns the refusals into warnings but never writes a rotation the check does not
    support: a forced upload keeps the rotation in force.
    """
    if not check.checked:
        return RotationDecision((), (f"mount rotation not checked: {check.reason}",))
    if check.status == "confirmed":
        return RotationDecision((), ())
    if check.status == "ambiguous" and not check.contradicts_in_force:
        return RotationDecision((), (f"mount rotation: {check.reason}",))
    target = None
    if check.status == "found" and mount.external and mount.param:
        return RotationDecision((), (f"mount rotation: {mount.param} changes from {check.in_force.describe()} to "
                                     f"{check.found.describe()}: {check.reason}",), check.found)
    if check.status == "found" and mount.external is None:
        reason = (f"{check.reason}; whether this compass is external is not known (its COMPASS_EXTERNn was not "
                  f"read), so neither is which parameter sets its rotation: if it is external, set its "
                  f"orientation parameter to {check.found.value} and calibrate again")
    elif check.status == "found":
        reason = (f"internal compass mounted differently from the board: {check.reason}; its rotation is the "
                  f"board's ({mount.board_param}), so it is not changed here: check the board orientation and "
                  f"the compass driver")
    else:
        reason = f"mount rotation: {check.reason}"
    if force:
        return RotationDecision((), (reason + " (forced: the rotation in force is kept)",), target)
    return RotationDecision((reason,), (), target)

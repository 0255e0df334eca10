"""The upload gate: decide whether a fit may be written to the vehicle, and say why not.

Pure logic (no I/O). A fit is accepted only when every check passes:

1. **Residual vs noise** — the RMS of |A (x − b)| − H over the inliers must be at most
   ``k·σ`` (σ = the sensor's noise, from a still period when the caller has one, else the
   fit's own σ̂) and at most the firmware's own fitness limit (ArduPilot COMPASS_CAL_FIT, RMS mG,
   doubled for secondary/internal compasses — ardupilot.md §1.4). A residual far above the noise
   means the ellipsoid model does not describe the data (something magnetic moved, or a field
   disturbance during collection).
2. **Coverage** — the fraction of the 80 geodesic sections lit must reach the policy minimum.
3. **Field strength** — the fitted radius (before anchoring) must lie inside the firmware's
   radius window (ArduPilot 150–950 mG, PX4 0.2–0.7 G) and, when the vehicle's position is known,
   within a relative tolerance of the IGRF total intensity there.
4. **Offsets** — |b| below the firmware's limit: ArduPilot refuses to arm when the OFS vector
   length exceeds COMPASS_OFFS_MAX (the vehicle's value is used when known); PX4 only warns above
   1.3 G (``MAG_MAX_OFFSET_LEN``), so that is a warning here too.
5. **Matrix window** — the encoded parameters as the firmware will see them: ArduPilot
   0.2 < DIA < 5, |ODI| < 1, SCALE in [1/1.5, 1.5] (outside it the firmware silently ignores the
   scale); PX4 scales 0.1–3 and positive. The matrix must also be positive definite.
6. **Not worse than now** — on the same raw samples, the relative spread of |corrected|
   (RMS of |c|/median|c| − 1) of the new calibration must not exceed the current one's by more
   than a small margin; a refit that degrades a good calibration is refused.

``force=True`` turns refusals into warnings (the decision says it was forced). The limits come
from the firmware profile (``Firmware.limits``) and the vehicle's parameters, never from here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from gcs_magcal.calibration import Calibration
from gcs_magcal.upload.plan import param_role

_MG_PER_UT = 10.0


@dataclass(frozen=True)
class GatePolicy:
    """Tool-side tolerances (the firmware's hard windows come from its profile)."""

    residual_noise_factor: float = 3.0  # residual RMS may be at most this many σ
    residual_floor_ut: float = 0.3  # ... but never less than this (int16-mG quantisation, ~0.03 µT σ)
    coverage_min: float = 0.75  # fraction of the 80 sections lit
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
    """The firmware's acceptance window, in tool units (µT) where physical."""

    offset_max_ut: float | None  # refuse above (vector length)
    offset_warn_ut: float | None  # warn above (vector length)
    radius_min_ut: float
    radius_max_ut: float
    fit_rms_max_ut: float | None
    diag_min: float
    diag_max: float
    offdiag_abs_max: float | None
    scale_min: float | None
    scale_max: float | None


_UNIT_TO_UT = (("_ut", 1.0), ("_mg", 0.1), ("_g", 100.0))


def _limit_ut(limits: Mapping[str, float], base: str) -> float | None:
    """``limits[base + "_mg" | "_g" | "_ut"]`` converted to µT (the profile states its unit in the key)."""
    for suffix, factor in _UNIT_TO_UT:
        if base + suffix in limits:
            return float(limits[base + suffix]) * factor
    return None


def firmware_limits(firmware: Any, params: Mapping[str, float], stream_index: int) -> FirmwareLimits:
    """The window of ``firmware`` for one compass, from its profile's ``[limits]`` with the vehicle's
    own settings applied (ArduPilot COMPASS_OFFS_MAX and COMPASS_CAL_FIT, the latter doubled for a
    secondary or internal compass as the onboard calibrator does, ardupilot.md §1.4)."""
    from gcs_magcal.firmware.profile import load_profile

    limits = dict(firmware.limits)
    profile = load_profile(firmware.name)
    names = profile.globals
    offset_max = _limit_ut(limits, "offsets_max_default")
    if names.get("offsets_max") in params:
        offset_max = float(params[names["offsets_max"]]) * 0.1  # COMPASS_OFFS_MAX is in mG
    fit_rms_max = None
    if names.get("cal_fit") in params:
        fit_rms_max = float(params[names["cal_fit"]]) * 0.1
        instance = next((i for i in profile.instances if i["stream_index"] == stream_index), {})
        external = instance.get("params", {}).get("external")
        if stream_index > 0 or (external in params and params[external] == 0):
            fit_rms_max *= 2.0
    if "diagonal_min" in limits:  # ArduPilot: DIA window, plus a separate COMPASS_SCALE window
        diag = (limits["diagonal_min"], limits["diagonal_max"])
        scale = (limits.get("scale_min"), limits.get("scale_max"))
    else:  # PX4: the diagonal *is* CAL_MAGn_xSCALE
        diag = (limits["scale_min"], limits["scale_max"])
        scale = (None, None)
    radius_min = _limit_ut(limits, "radius_min")
    radius_max = _limit_ut(limits, "radius_max")
    return FirmwareLimits(
        offset_max_ut=offset_max,
        offset_warn_ut=_limit_ut(limits, "offset_warn"),
        radius_min_ut=radius_min if radius_min is not None else 0.0,
        radius_max_ut=radius_max if radius_max is not None else float("inf"),
        fit_rms_max_ut=fit_rms_max,
        diag_min=float(diag[0]), diag_max=float(diag[1]),
        offdiag_abs_max=limits.get("offdiagonal_abs_max"),
        scale_min=scale[0], scale_max=scale[1],
    )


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
             policy: GatePolicy | None = None, force: bool = False) -> GateDecision:
    """Run every check on ``result`` (a :class:`gcs_magcal.fit.FitResult`) for one compass.

    ``raw_ut`` are the samples the fit used (fitting frame, µT); ``current`` is the calibration in
    force on the vehicle (default: ``firmware.current_calibration(params, stream_index)``).
    """
    policy = policy or GatePolicy()
    limits = firmware_limits(firmware, params, stream_index)
    cal: Calibration = result.calibration
    raw = np.asarray(raw_ut, dtype=float)
    inliers = np.asarray(getattr(result, "inliers", np.ones(len(raw), bool)), dtype=bool)
    used = raw[inliers] if inliers.shape == (len(raw),) else raw[np.all(np.isfinite(raw), axis=1)]
    if current is None:
        current = firmware.current_calibration(params, stream_index)
    encoded = firmware.encode(cal, params, stream_index)

    checks = [
        _check_residual(result, limits, policy, sensor_noise_ut),
        _check_coverage(coverage_fraction, policy),
        *_check_strength(result, limits, policy, expected_strength_ut),
        *_check_offsets(cal, limits),
        *_check_matrix(cal, encoded, limits),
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


def _check_residual(result: Any, limits: FirmwareLimits, policy: GatePolicy,
                    sensor_noise_ut: float | None) -> Check:
    rms = float(result.residual_rms)
    sigma = sensor_noise_ut if sensor_noise_ut is not None else getattr(result, "noise_std", None)
    bound = policy.residual_floor_ut
    why = ""
    if sigma is not None and np.isfinite(sigma):
        bound = max(bound, policy.residual_noise_factor * float(sigma))
        why = f" ({policy.residual_noise_factor:g}× the sensor noise of {float(sigma):.2f} µT)"
    if limits.fit_rms_max_ut is not None and limits.fit_rms_max_ut < bound:
        bound, why = limits.fit_rms_max_ut, " (the firmware's own fit limit)"
    if np.isfinite(rms) and rms <= bound:
        return Check("residual", True, f"fit residual {rms:.2f} µT is within {bound:.2f} µT{why}")
    return Check("residual", False,
                 f"the readings do not lie on one clean ellipsoid: fit residual {rms:.2f} µT is above "
                 f"{bound:.2f} µT{why}; something magnetic may have moved near the compass, or the field "
                 f"changed during the rotation — move away from steel, cars and power cables and try again")


def _check_coverage(fraction: float, policy: GatePolicy) -> Check:
    if fraction >= policy.coverage_min:
        return Check("coverage", True, f"{fraction:.0%} of all directions covered")
    return Check("coverage", False,
                 f"only {fraction:.0%} of all directions were covered ({policy.coverage_min:.0%} needed): "
                 f"keep rotating the vehicle through every orientation, including upside down and on each side")


def _check_strength(result: Any, limits: FirmwareLimits, policy: GatePolicy,
                    expected_ut: float | None) -> list[Check]:
    radius = float(getattr(result, "fitted_radius", None) or result.calibration.field_strength)
    checks = []
    if not (limits.radius_min_ut < radius < limits.radius_max_ut):
        checks.append(Check("radius", False,
                            f"the measured field strength {radius:.1f} µT is outside what the firmware accepts "
                            f"({limits.radius_min_ut:.0f}–{limits.radius_max_ut:.0f} µT): the compass is "
                            f"probably saturated or next to a magnet"))
    else:
        checks.append(Check("radius", True, f"measured field strength {radius:.1f} µT is plausible"))
    if expected_ut is not None and expected_ut > 0:
        error = radius / expected_ut - 1.0
        ok = abs(error) <= policy.strength_tolerance
        text = (f"the measured field strength {radius:.1f} µT is {abs(error):.0%} "
                f"{'above' if error > 0 else 'below'} the {expected_ut:.1f} µT expected here (IGRF)")
        if ok:
            checks.append(Check("strength", True, text))
        else:
            checks.append(Check("strength", False,
                                f"{text}, more than the {policy.strength_tolerance:.0%} allowed: calibrate "
                                f"away from buildings, vehicles and steel, or check the vehicle's GPS position"))
    return checks


def _check_offsets(cal: Calibration, limits: FirmwareLimits) -> list[Check]:
    length = float(np.linalg.norm(cal.offset))
    checks = []
    if limits.offset_max_ut is not None:
        if length < limits.offset_max_ut:
            checks.append(Check("offsets", True, f"offset length {length:.1f} µT is within the firmware limit"))
        else:
            checks.append(Check("offsets", False,
                                f"the compass offsets are too large: {length:.1f} µT ({length * _MG_PER_UT:.0f} mG) "
                                f"against the limit of {limits.offset_max_ut:.0f} µT "
                                f"({limits.offset_max_ut * _MG_PER_UT:.0f} mG, COMPASS_OFFS_MAX) — the vehicle "
                                f"would refuse to arm; move the compass away from magnets, motors and power wires"))
    if limits.offset_warn_ut is not None and length > limits.offset_warn_ut:
        checks.append(Check("offsets_large", False,
                            f"the compass offsets are large ({length:.1f} µT, {length / 100:.2f} G; the firmware "
                            f"warns above {limits.offset_warn_ut / 100:.2f} G): consider moving the compass away "
                            f"from magnetic parts", warning=True))
    return checks


def _check_matrix(cal: Calibration, encoded: Mapping[str, float], limits: FirmwareLimits) -> list[Check]:
    problems = []
    if not np.all(np.linalg.eigvalsh(0.5 * (cal.matrix + cal.matrix.T)) > 0):
        problems.append("the soft-iron matrix is not positive definite (it would mirror the field)")
    for name, value in encoded.items():
        role = param_role(name)
        if role == "diag" and not (limits.diag_min < value < limits.diag_max):
            problems.append(f"{name} = {value:.3f} (allowed {limits.diag_min:g} to {limits.diag_max:g})")
        elif role == "offdiag" and limits.offdiag_abs_max is not None and not abs(value) < limits.offdiag_abs_max:
            problems.append(f"{name} = {value:.3f} (allowed −{limits.offdiag_abs_max:g} to {limits.offdiag_abs_max:g})")
        elif (role == "scale" and limits.scale_min is not None and limits.scale_max is not None
              and value != 0.0 and not (limits.scale_min <= value <= limits.scale_max)):
            problems.append(f"{name} = {value:.3f} (the firmware ignores scales outside "
                            f"{limits.scale_min:.3f} to {limits.scale_max:.3f})")
    if not problems:
        return [Check("matrix", True, "soft-iron correction is inside the firmware's accepted window")]
    return [Check("matrix", False,
                  "the soft-iron correction is outside what the firmware accepts: " + "; ".join(problems)
                  + " — the compass is badly distorted by nearby metal; mount it further from it")]


def _check_not_worse(cal: Calibration, current: Calibration | None, raw: np.ndarray,
                     policy: GatePolicy) -> Check | None:
    if current is None or len(raw) == 0:
        return None
    new = relative_spread(cal, raw)
    old = relative_spread(current, raw)
    bound = max(old * policy.worse_margin, old + policy.worse_floor)
    if new <= bound:
        return Check("not_worse", True,
                     f"the field spread improves from {old:.1%} with the current calibration to {new:.1%}")
    return Check("not_worse", False,
                 f"the new calibration is worse than the one already on the vehicle: the field strength varies "
                 f"by {new:.1%} with it but only {old:.1%} with the current one — keep the current calibration")

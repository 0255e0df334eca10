"""The upload gate on synthetic samples fitted by the real fitter, with the real firmware profiles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs_magcal.calibration import Calibration
from gcs_magcal.checks.gate import GatePolicy, evaluate, firmware_limits, relative_spread
from gcs_magcal.firmware import get_firmware
from gcs_magcal.fit import fit

H = 48.0
AP = get_firmware("ardupilot")
PX4 = get_firmware("px4")
AP_PARAMS = {"COMPASS_OFFS_MAX": 1800.0, "COMPASS_CAL_FIT": 16.0, "COMPASS_DEV_ID": 97539, "COMPASS_EXTERNAL": 1}
for _n in ("", "2", "3"):  # an uncalibrated vehicle: OFS 0, DIA 1, ODI 0, SCALE unset
    AP_PARAMS.update({f"COMPASS_OFS{_n}_{a}": 0.0 for a in "XYZ"} | {f"COMPASS_DIA{_n}_{a}": 1.0 for a in "XYZ"}
                     | {f"COMPASS_ODI{_n}_{a}": 0.0 for a in "XYZ"} | {f"COMPASS_SCALE{_n}": 0.0})
PX4_PARAMS = {"CAL_MAG0_ID": 197388, "CAL_MAG0_PRIO": 50, "CAL_MAG0_ROT": -1,
              **{f"CAL_MAG0_{a}OFF": 0.0 for a in "XYZ"}, **{f"CAL_MAG0_{a}SCALE": 1.0 for a in "XYZ"},
              **{f"CAL_MAG0_{a}ODIAG": 0.0 for a in "XYZ"}}


def samples(offset_ut, matrix=None, noise_ut=0.15, n=600, seed=1, hemisphere=False):
    """Raw readings of a compass whose true calibration is (offset, matrix) on a sphere of radius H."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    if hemisphere:
        u[:, 2] = np.abs(u[:, 2])
    truth = Calibration(np.asarray(offset_ut, float), np.eye(3) if matrix is None else np.asarray(matrix), H)
    return truth, truth.uncorrect(H * u) + rng.normal(scale=noise_ut, size=(n, 3))


def judge(raw, firmware=AP, params=AP_PARAMS, *, stream_index=0, coverage=0.95, expected=H, **kw):
    result = fit(raw, field_strength=expected)
    return result, evaluate(result, raw, firmware=firmware, params=params, stream_index=stream_index,
                            coverage_fraction=coverage, expected_strength_ut=expected, **kw)


SOFT = [[1.08, 0.03, -0.02], [0.03, 0.95, 0.04], [-0.02, 0.04, 1.01]]


@pytest.mark.parametrize(("firmware", "params"), [(AP, AP_PARAMS), (PX4, PX4_PARAMS)])
def test_a_good_calibration_passes_every_check(firmware, params):
    _, raw = samples([12.0, -30.0, 5.0], SOFT)
    _, decision = judge(raw, firmware, params)
    assert decision.accepted and not decision.forced, decision.reasons
    assert decision.reasons == [] and {c.name for c in decision.checks} >= {
        "residual", "coverage", "radius", "strength", "firmware_window", "not_worse"}


def test_low_coverage_is_refused_in_pilot_words():
    _, raw = samples([5.0, 5.0, 5.0])
    _, decision = judge(raw, coverage=0.4)
    assert not decision.accepted
    assert any("40%" in r and "keep rotating" in r for r in decision.reasons)


def test_a_field_far_from_igrf_is_refused_but_not_without_a_position():
    _, raw = samples([5.0, 5.0, 5.0])
    result = fit(raw)  # radius fitted: 48 µT
    common = dict(firmware=AP, params=AP_PARAMS, stream_index=0, coverage_fraction=0.9)
    far = evaluate(result, raw, expected_strength_ut=30.0, **common)
    assert not far.accepted and any("expected here (IGRF)" in r for r in far.reasons)
    unknown = evaluate(result, raw, expected_strength_ut=None, **common)
    assert unknown.accepted and "strength" not in {c.name for c in unknown.checks}


def test_offsets_beyond_the_vehicles_compass_offs_max_are_refused():
    _, raw = samples([80.0, 0.0, 0.0])  # OFS_X = −800 mG
    _, ok = judge(raw)
    assert ok.accepted, ok.reasons
    _, refused = judge(raw, params={**AP_PARAMS, "COMPASS_OFFS_MAX": 500.0})
    assert not refused.accepted
    assert any("COMPASS_OFFS_MAX" in r and "firmware would reject" in r for r in refused.reasons)


def test_px4_large_offsets_warn_but_do_not_refuse():
    _, raw = samples([140.0, 0.0, 0.0])  # 1.4 G > 1.3 G
    _, decision = judge(raw, PX4, PX4_PARAMS)
    assert decision.accepted, decision.reasons
    assert any("1.3" in w for w in decision.warnings)


def test_a_matrix_outside_the_ardupilot_window_is_refused():
    _, raw = samples([0.0, 3.0, 0.0], np.diag([14.0, 1.0, 1.0]), noise_ut=0.05)
    _, decision = judge(raw, expected=None)
    assert not decision.accepted
    assert any("COMPASS_DIA_X" in r for r in decision.reasons)


def test_residual_far_above_the_sensor_noise_is_refused():
    _, raw = samples([5.0, 5.0, 5.0], noise_ut=1.0)
    _, decision = judge(raw, sensor_noise_ut=0.1)
    assert not decision.accepted and any("one clean ellipsoid" in r for r in decision.reasons)
    _, fine = judge(raw, sensor_noise_ut=1.0)
    assert "residual" not in " ".join(fine.reasons)


def test_ardupilot_fit_limit_is_doubled_for_secondary_compasses():
    params = {**AP_PARAMS, "COMPASS_CAL_FIT": 4.0, "COMPASS_EXTERN2": 1}
    assert firmware_limits(AP, params, 0).fit_rms_max_ut == pytest.approx(0.4)
    assert firmware_limits(AP, params, 1).fit_rms_max_ut == pytest.approx(0.8)
    internal = {**params, "COMPASS_EXTERNAL": 0}
    assert firmware_limits(AP, internal, 0).fit_rms_max_ut == pytest.approx(0.8)
    _, raw = samples([5.0, 5.0, 5.0], noise_ut=0.6, n=1500)
    _, first = judge(raw, params=params, stream_index=0, sensor_noise_ut=0.6)
    _, second = judge(raw, params=params, stream_index=1, sensor_noise_ut=0.6)
    assert not first.accepted and any("firmware's own fit limit" in r for r in first.reasons)
    assert second.accepted, second.reasons


def test_a_calibration_worse_than_the_current_one_is_refused():
    truth, raw = samples([10.0, -20.0, 15.0], SOFT)
    result = fit(raw, field_strength=H)
    worse = dataclasses.replace(result, calibration=Calibration(result.calibration.offset + np.array([3.0, 0, 0]),
                                                                result.calibration.matrix, H))
    common = dict(firmware=AP, params=AP_PARAMS, stream_index=0, coverage_fraction=0.9, expected_strength_ut=H)
    refused = evaluate(worse, raw, current=truth, **common)
    assert not refused.accepted and any("worse than the one already on the vehicle" in r for r in refused.reasons)
    # Against the uncalibrated vehicle (the default: from the parameters) the same fit is an improvement.
    assert evaluate(result, raw, **common).accepted
    assert relative_spread(truth, raw) < relative_spread(Calibration.identity(H), raw)


def test_force_accepts_with_every_reason_as_a_warning():
    _, raw = samples([5.0, 5.0, 5.0])
    _, decision = judge(raw, coverage=0.3, expected=30.0, force=True)
    assert decision.accepted and decision.forced
    assert len(decision.reasons) >= 2
    assert all(any(r in w for w in decision.warnings) for r in decision.reasons)
    assert all(w.startswith("FORCED") for w in decision.warnings[: len(decision.reasons)])


def test_a_calibration_px4_cannot_store_is_refused_not_raised():
    _, raw = samples([5.0, 5.0, 5.0])
    _, decision = judge(raw, PX4, {"CAL_MAG0_ID": 0})
    assert not decision.accepted and any("cannot be stored" in r for r in decision.reasons)


def test_policy_tolerances_are_adjustable():
    _, raw = samples([5.0, 5.0, 5.0])
    _, strict = judge(raw, coverage=0.8, policy=GatePolicy(coverage_min=0.9))
    assert not strict.accepted

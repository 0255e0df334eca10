"""Limits that cannot be met are named, and every figure shows the digits that matter (issue 19,
deliver 4). With COMPASS_CAL_FIT = 0.001 a fit with a 0.03 µT residual was refused with "fit
residual 0.03 µT is above 0.00 µT … something magnetic may have moved near the compass": the
cause is the parameter, and "0.00 µT" hid the value compared."""

from __future__ import annotations

import re

import pytest
from test_gate_checks import AP_PARAMS, judge, samples

from gcs_magcal.numbers import fmt
from gcs_magcal.report import format_report


def test_a_fit_limit_below_the_noise_floor_names_the_parameter_and_the_value_to_set():
    _, raw = samples([12.0, -30.0, 5.0], noise_ut=0.03, n=1500)
    _, strict = judge(raw, params={**AP_PARAMS, "COMPASS_CAL_FIT": 0.001})
    _, default = judge(raw)
    assert default.accepted, default.reasons
    assert not strict.accepted
    (reason,) = strict.reasons  # only the residual check, none of the others
    assert "COMPASS_CAL_FIT = 0.001 (RMS mG)" in reason and "cannot be met" in reason
    assert "something magnetic" not in reason and "0.00 " not in reason
    floor = re.search(r"noise floor these readings show \(([\d.]+) µT", reason)
    assert floor and 0.02 <= float(floor.group(1)) <= 0.04  # the noise put in: 0.03 µT
    to_set = float(re.search(r"set COMPASS_CAL_FIT to ([\d.]+) or more", reason).group(1))
    # the value to set passes the same fit, and every other check is unchanged
    _, relaxed = judge(raw, params={**AP_PARAMS, "COMPASS_CAL_FIT": to_set})
    assert relaxed.accepted, relaxed.reasons
    assert [(c.name, c.passed) for c in strict.checks if c.name != "residual"] == \
        [(c.name, c.passed) for c in default.checks if c.name != "residual"]


def test_a_limit_below_the_noise_and_a_bad_fit_say_both():
    _, raw = samples([5.0, 5.0, 5.0], noise_ut=1.0)
    _, decision = judge(raw, params={**AP_PARAMS, "COMPASS_CAL_FIT": 0.5}, sensor_noise_ut=0.1)
    (reason,) = decision.reasons  # 0.05 µT allowed, below the 0.1 µT noise; the fit is 1 µT off besides
    assert "COMPASS_CAL_FIT = 0.5 (RMS mG)" in reason and "cannot be met" in reason
    assert "one clean ellipsoid" in reason and "something magnetic" in reason


def test_a_limit_above_the_noise_still_blames_the_surroundings():
    _, raw = samples([5.0, 5.0, 5.0], noise_ut=1.0)
    _, decision = judge(raw, params={**AP_PARAMS, "COMPASS_CAL_FIT": 2.0}, sensor_noise_ut=0.1)
    assert not decision.accepted  # 0.2 µT allowed, above the 0.1 µT noise: the data are at fault
    assert any("one clean ellipsoid" in r and "COMPASS_CAL_FIT = 2 (RMS mG)" in r for r in decision.reasons)


def test_a_doubled_limit_is_said_and_set_for_the_parameter():
    _, raw = samples([5.0, 5.0, 5.0], noise_ut=0.03, n=1500)
    _, decision = judge(raw, params={**AP_PARAMS, "COMPASS_CAL_FIT": 0.001, "COMPASS_EXTERN2": 1}, stream_index=1)
    (reason,) = decision.reasons
    assert "doubled for this compass" in reason
    to_set = float(re.search(r"set COMPASS_CAL_FIT to ([\d.]+)", reason).group(1))
    assert judge(raw, params={**AP_PARAMS, "COMPASS_CAL_FIT": to_set, "COMPASS_EXTERN2": 1},
                 stream_index=1)[1].accepted


@pytest.mark.parametrize(("value", "decimals", "text"), [
    (0.001, 2, "0.001"), (0.0123, 2, "0.01"), (0.0123, 1, "0.012"), (0.03, 2, "0.03"), (0.0, 2, "0.00"),
    (-0.0, 2, "0.00"), (1.234, 2, "1.23"), (-0.00012, 2, "-0.00012"), (0.04, 1, "0.04"), (0.4, 0, "0.4"),
    (None, 2, "n/a")])
def test_fmt_never_hides_a_value_that_is_not_zero(value, decimals, text):
    assert fmt(value, decimals) == text


def _tiny_report() -> dict:
    """A real fit's report with its figures made small (a quiet sensor, a tight fit)."""
    from gcs_magcal.report import CompassOutcome, build_report

    _, raw = samples([12.0, -30.0, 5.0], noise_ut=0.002, n=1500)
    result, decision = judge(raw)
    outcome = CompassOutcome(0, 97539, raw, 0.996, received=1500, fit=result, accepted=decision.accepted)
    return build_report("ardupilot", [outcome])


def test_the_text_report_shows_no_zero_for_a_small_value():
    report = _tiny_report()
    entry = report["compasses"][0]
    assert 0 < entry["residual_rms_ut"] < 0.005 and 0 < max(entry["offset_std_ut"]) < 0.005
    text = format_report(report)
    assert " 0.00 " not in text and "±0.00" not in text and "0.00°" not in text, text
    assert fmt(entry["residual_rms_ut"]) + " µT after" in text

"""Warnings from the sample and attitude streams (vehicle timestamps only)."""

import math

import numpy as np

from gcs_magcal.attitude import q_from_euler, q_to_matrix
from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage import CoverageMap
from gcs_magcal.coach.tumble import Coach

F = np.array([21.5, 1.5, 43.0])
H = float(np.linalg.norm(F))
CAL = Calibration(np.array([5.0, -3.0, 8.0]), np.eye(3), H)
DT_US = 20_000  # 50 Hz


def feed(coach: Coach, cov: CoverageMap, rate_deg_s: float, seconds: float, *, t0_us: int = 0, attitude=True):
    """A roll at a constant rate about the nose (the field's 89 % across it moves)."""
    n = int(seconds * 1e6 / DT_US)
    for k in range(n):
        t = t0_us + k * DT_US
        q = q_from_euler(math.radians(rate_deg_s) * t * 1e-6, 0.0, 0.3)
        raw = CAL.uncorrect(q_to_matrix(q).T @ F)
        cov.add(raw)
        coach.observe_sample(t, raw, cov)
        if attitude:
            coach.observe_attitude(t, q)
    return t0_us + n * DT_US


def test_a_steady_turn_raises_no_warning():
    coach, cov = Coach(), CoverageMap(CAL)
    end = feed(coach, cov, 60.0, 6.0)
    assert coach.warnings(end) == []


def test_turning_too_fast_from_the_attitude():
    coach, cov = Coach(), CoverageMap(CAL)
    end = feed(coach, cov, 400.0, 2.0)
    assert any("Turning too fast (" in w for w in coach.warnings(end))


def test_turning_too_fast_for_the_sample_rate_without_attitude():
    coach, cov = Coach(), CoverageMap(CAL)
    end = feed(coach, cov, 1200.0, 1.0, attitude=False)
    assert any("too fast for a 50 Hz compass" in w for w in coach.warnings(end))


def test_not_turning():
    coach, cov = Coach(), CoverageMap(CAL)
    end = feed(coach, cov, 0.0, 5.0)
    assert any("Not turning for" in w for w in coach.warnings(end))
    # Moving again clears it.
    end = feed(coach, cov, 60.0, 2.0, t0_us=end)
    assert not any("Not turning" in w for w in coach.warnings(end))


def test_field_strength_jump_is_a_disturbance():
    coach, cov = Coach(), CoverageMap(CAL)
    t = feed(coach, cov, 60.0, 2.0)
    jump = CAL.uncorrect(F) + np.array([25.0, 0.0, 0.0])  # a steel tool next to the compass
    for k in range(5):
        coach.observe_sample(t + k * DT_US, jump, cov)
    # Few sections seen: the estimate is not trusted to judge the field strength yet.
    assert cov.n_lit < 24 and not any("disturbance" in w for w in coach.warnings(t + 5 * DT_US))
    v = np.random.default_rng(1).normal(size=(3000, 3))
    cov.extend(CAL.uncorrect(H * v / np.linalg.norm(v, axis=1, keepdims=True)))
    t = feed(coach, cov, 60.0, 2.0, t0_us=t + 5 * DT_US)
    assert not any("disturbance" in w for w in coach.warnings(t))
    for k in range(5):
        coach.observe_sample(t + k * DT_US, jump, cov)
    assert any("magnetic disturbance" in w for w in coach.warnings(t + 5 * DT_US))


def test_int16_limit_is_saturation():
    coach, cov = Coach(), CoverageMap(CAL)
    coach.observe_sample(0, [10.0, 20.0, 30.0], cov, streamed_ut=[3276.7, 20.0, 30.0])
    assert any("X axis at the int16 limit" in w for w in coach.warnings(0))


def test_flat_topped_axis_is_saturation():
    coach, cov = Coach(), CoverageMap(CAL)
    rng = np.random.default_rng(0)
    t = 0
    for _ in range(400):  # Y clipped at 30 µT while the others swing widely
        v = rng.normal(size=3)
        raw = 50.0 * v / np.linalg.norm(v)
        raw[1] = min(raw[1], 30.0)
        coach.observe_sample(t, raw, cov)
        t += DT_US
    warns = coach.warnings(t)
    assert any("Y axis flat-topped at 30.0 µT" in w for w in warns), warns
    assert not any(w.startswith(("X", "Z")) for w in warns)


def test_a_compass_that_stops_sending():
    coach, cov = Coach(), CoverageMap(CAL)
    end = feed(coach, cov, 60.0, 1.0)
    assert not any("stopped sending" in w for w in coach.warnings(end))
    assert any("stopped sending: no sample for 3 s" in w for w in coach.warnings(end + 3_000_000))
    # The attitude stream alone moves "now" on.
    coach.observe_attitude(end + 4_000_000, q_from_euler(0, 0, 0))
    assert any("stopped sending" in w for w in coach.warnings())


def test_warnings_reach_the_advice():
    coach, cov = Coach(), CoverageMap(CAL)
    end = feed(coach, cov, 0.0, 5.0)
    advice = coach.advise(cov, None, q_from_euler(0, 0, 0), F, now_us=end)
    assert any("Not turning" in w for w in advice.warnings)


def test_a_noisy_sensor_on_a_covered_sphere_gets_finer_thinning():
    from gcs_magcal import fit

    rng = np.random.default_rng(5)
    v = rng.normal(size=(6000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    raw = CAL.uncorrect(H * v) + rng.normal(0.0, 4.0, v.shape)  # a 4 µT-noise sensor
    cov, coach = CoverageMap(CAL), Coach()
    cov.extend(raw)
    fr = fit(cov.kept_ut, field_strength=H)
    cov.recentre(fr.calibration)
    before = cov.min_angle_deg
    for _ in range(3):  # three fits agree: steady residual; only the heading is short
        advice = coach.advise(cov, fit(cov.kept_ut, field_strength=H), q_from_euler(0, 0, 0), F)
    assert fr.heading_error_deg > 0.5 and not advice.done
    assert cov.min_angle_deg < before
    assert any("noisy sensor" in r for r in advice.reasons_not_done)
    n = cov.n_kept
    cov.extend(raw)  # the same stream again now adds samples between the kept ones
    assert cov.n_kept > n

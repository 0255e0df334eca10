"""Closed loop, pure Python: a simulated pilot turns toward ``Advice.target_q`` at 60 °/s.

50 Hz samples from a distorted compass (the tumble helpers' truth), the fit re-run every 0.5 s
on the kept samples, the coach asked every 0.2 s. A full-sphere vehicle must reach ``done``
within 90 s of simulated time with an accurate fit; the yaw-and-tilt mode must finish without
ever asking for more than its tilt.
"""

import math

import numpy as np
from test_coverage_tumbles import FIELD_NED_UT, TRUE_MATRIX, TRUE_OFFSET_UT, TRUTH, distort, slerp_toward

from gcs_magcal import fit
from gcs_magcal.attitude import q_from_euler, q_to_euler
from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage import CoverageMap
from gcs_magcal.coach.tumble import Coach
from gcs_magcal.fit import FitError

RATE_HZ = 50
DT_US = 1_000_000 // RATE_HZ


def coach_step(coach: Coach, cov: CoverageMap, fr, q, t_us: int, k: int, rate_hz: int, rng, noise_ut: float,
               truth: Calibration, model: str):
    """One reading of the loop a session runs: the sample and the attitude to the coach, and the
    live fit twice a second (kept while the directions are too few to fit). Returns the fit."""
    raw = distort(q[None, :], rng, noise_ut, truth)[0]
    cov.add(raw)
    coach.observe_sample(t_us, raw, cov)
    coach.observe_attitude(t_us, q)
    if k % (rate_hz // 2) == 0 and cov.n_kept >= 30:
        try:
            fr = fit(cov.kept_ut, field_strength=truth.field_strength, model=model)
            cov.recentre(fr.calibration)
        except FitError:
            pass  # not enough directions yet: keep turning
    return fr


def fly(
    coach: Coach,
    truth: Calibration,
    *,
    model: str = "auto",
    limit_s: float = 90.0,
    seed: int = 0,
    noise_ut: float = 0.1,
):
    """Run the loop; returns (done_at_s | None, last fit, targets asked for)."""
    rng = np.random.default_rng(seed)
    cov, fr, advice, targets = CoverageMap(), None, None, []
    q = q_from_euler(0.0, 0.0, 0.4)
    for k in range(int(limit_s * RATE_HZ)):
        t_us = k * DT_US
        fr = coach_step(coach, cov, fr, q, t_us, k, RATE_HZ, rng, noise_ut, truth, model)
        if k % (RATE_HZ // 5) == 0:
            advice = coach.advise(cov, fr, q, FIELD_NED_UT, now_us=t_us)
            if advice.done:
                return t_us * 1e-6, fr, targets
            if advice.target_q is not None:
                targets.append(advice.target_q)
        if advice is not None and advice.target_q is not None:
            q = slerp_toward(q, advice.target_q, 60.0 / RATE_HZ)  # the pilot's hands: 60 °/s
    return None, fr, targets


def test_a_pilot_following_the_coach_finishes_a_full_sphere_vehicle_in_90_s():
    done_at, fr, targets = fly(Coach(), TRUTH)
    assert done_at is not None and done_at < 90.0
    assert fr.heading_error_deg < 0.5
    assert np.linalg.norm(fr.calibration.offset - TRUE_OFFSET_UT) < 0.5  # µT, vs ~40 µT of hard iron
    assert np.abs(fr.calibration.matrix - TRUE_MATRIX).max() < 0.02
    assert len(targets) > 10


def test_yaw_and_tilt_mode_finishes_without_turning_over():
    # Only the hard iron is new; the soft iron is already right (identity here), as the mode assumes.
    truth = Calibration(TRUE_OFFSET_UT, np.eye(3), TRUTH.field_strength)
    done_at, fr, targets = fly(Coach("tilt", max_tilt_deg=30), truth, model="offset")
    assert done_at is not None and done_at < 90.0
    assert np.linalg.norm(fr.calibration.offset - TRUE_OFFSET_UT) < 1.0
    tilts = [max(abs(a) for a in q_to_euler(q)[:2]) for q in targets]
    assert math.degrees(max(tilts)) <= 30.5

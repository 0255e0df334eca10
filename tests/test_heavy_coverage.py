"""One coverage rule for the coach and the gate; the yaw-and-tilt mode and the heavy simulated vehicle.

The gate and the coach read the coverage a calibration needs from the same CoverageNeed: 60 of
80 sections for a vehicle turned every way (the coach asks two more for section-edge margin),
75 % of the sections a vehicle tilted at most 30° can reach for a heavy one. The simulated heavy
vehicle never tilts past its limit, whatever its pilot is asked.
"""

import math

import numpy as np
import pytest

from gcs_magcal.attitude import q_from_euler, q_to_matrix
from gcs_magcal.calibration import Calibration
from gcs_magcal.checks.gate import evaluate
from gcs_magcal.coach.coverage import NUM_SECTIONS, SECTION_CENTRES, CoverageMap
from gcs_magcal.coach.coverage_need import full_sphere, tilted_attitudes, yaw_and_tilt
from gcs_magcal.coach.tumble import Coach
from gcs_magcal.firmware import get_firmware
from gcs_magcal.fit import fit_from_current
from gcs_magcal.sim.frames import quat_to_dcm
from gcs_magcal.sim.motion import HEAVY_MAX_TILT_DEG, Follow, limit_tilt, make_motion

FIELD_NED_UT = np.array([21.5, 1.4, 43.3])
H_UT = float(np.linalg.norm(FIELD_NED_UT))


def tilt_deg(q) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, quat_to_dcm(q)[2, 2]))))


def heavy_coverage(max_tilt_deg: float, yaw_step_deg: float = 3.0) -> CoverageMap:
    """Samples of an ideal compass on a vehicle yawed round at tilts up to ``max_tilt_deg``."""
    cov = CoverageMap(Calibration(np.zeros(3), np.eye(3), H_UT))
    for q in tilted_attitudes(max_tilt_deg, yaw_step_deg=yaw_step_deg, n_tilts=4, n_azimuths=8):
        cov.add(q_to_matrix(q).T @ FIELD_NED_UT)
    return cov


def test_the_full_sphere_needs_60_of_80_and_the_coach_two_more():
    need = full_sphere()
    assert (need.n_reachable, need.n_needed) == (NUM_SECTIONS, 60)
    advice = Coach().advise(CoverageMap(), None, None, FIELD_NED_UT)
    assert advice.sections_needed == 62  # no workaround in the session any more: the default


def test_a_tilted_vehicle_reaches_only_the_sections_around_the_field():
    need = yaw_and_tilt(FIELD_NED_UT, 30.0)
    assert 10 < need.n_reachable < 40 and need.n_needed == math.ceil(0.75 * need.n_reachable)
    assert not need.reachable[SECTION_CENTRES @ (FIELD_NED_UT / H_UT) < 0].any()  # never the far side
    assert need.reachable.sum() < yaw_and_tilt(FIELD_NED_UT, 45.0).reachable.sum()
    # what such a vehicle really covers is inside the need's reachable set, and enough of it
    cov = heavy_coverage(30.0)
    assert not (cov.mask & ~need.reachable).any()
    assert need.met(cov.mask)
    assert Coach("tilt", max_tilt_deg=30.0).coverage_need(FIELD_NED_UT).n_needed == need.n_needed


def test_every_candidate_target_of_the_tilt_mode_is_within_the_tilt():
    coach = Coach("tilt", max_tilt_deg=20.0)
    cov = heavy_coverage(5.0, yaw_step_deg=30.0)
    advice = coach.advise(cov, None, q_from_euler(0, 0, 0), FIELD_NED_UT)
    assert advice.target_q is not None and tilt_deg(advice.target_q) <= 20.0 + 1e-6
    assert tilt_deg(advice.target_q) > 5.0  # it asks for more tilt than was covered


def heavy_fit(cov: CoverageMap):
    return fit_from_current(cov.kept_ut + np.array([10.0, -5.0, 3.0]), Calibration(np.zeros(3), np.eye(3), H_UT),
                            H_UT, inclination_deg=63.6)


def test_the_gate_judges_a_heavy_vehicle_by_what_it_can_reach():
    ap = get_firmware("ardupilot")
    params = {"COMPASS_DEV_ID": 97539.0, "COMPASS_USE": 1.0, "COMPASS_EXTERNAL": 1.0}
    cov = heavy_coverage(30.0)
    shifted = cov.kept_ut + np.array([10.0, -5.0, 3.0])
    result = heavy_fit(cov)
    common = dict(firmware=ap, params=params, stream_index=0, coverage_fraction=cov.fraction,
                  expected_strength_ut=H_UT)
    full = evaluate(result, shifted, **common)  # the full-sphere rule: far too little
    assert not full.accepted and any("covered" in r for r in full.reasons)
    heavy = evaluate(result, shifted, coverage_need=yaw_and_tilt(FIELD_NED_UT, 30.0), coverage_mask=cov.mask,
                     **common)
    coverage = next(c for c in heavy.checks if c.name == "coverage")
    assert coverage.passed and "tilts up to 30°" in coverage.message
    # too little even of what is reachable: refused, in the heavy vehicle's own terms
    thin = heavy_coverage(5.0, yaw_step_deg=30.0)
    refused = evaluate(result, shifted, coverage_need=yaw_and_tilt(FIELD_NED_UT, 30.0), coverage_mask=thin.mask,
                       **common)
    text = " ".join(refused.reasons)
    assert not refused.accepted and "tilted up to 30°" in text and "upside down" not in text
    with pytest.raises(ValueError, match="coverage_mask"):
        evaluate(result, shifted, coverage_need=full_sphere(), **common)


def test_the_tilt_mode_repeats_what_the_fit_keeps():
    cov = heavy_coverage(30.0)
    result = fit_from_current(cov.kept_ut, Calibration(np.zeros(3), np.eye(3), H_UT), H_UT, model="offset")
    advice = Coach("tilt").advise(cov, result, q_from_euler(0, 0, 0), FIELD_NED_UT)
    assert advice.fit_model == "offset" and "whole matrix" in advice.kept_parameters[0]


@pytest.mark.parametrize("target", [q_from_euler(math.pi, 0, 0), q_from_euler(0, math.radians(80), 1.0),
                                    q_from_euler(math.radians(40), math.radians(40), -2.0)])
def test_the_heavy_sim_vehicle_never_tilts_past_its_limit(target):
    assert tilt_deg(limit_tilt(target, 30.0)) == pytest.approx(30.0, abs=1e-6)
    motion = make_motion("heavy")
    assert isinstance(motion, Follow)
    motion.set_target(target)
    tilts = [tilt_deg(motion.attitude(0.05 * k)) for k in range(200)]  # 10 s of turning toward it
    assert max(tilts) <= HEAVY_MAX_TILT_DEG + 1e-6
    assert max(tilts) > HEAVY_MAX_TILT_DEG - 2.0  # it does lean as far as it can


def test_the_tilt_limit_keeps_the_heading():
    q = q_from_euler(0.0, math.radians(60), math.radians(70))  # nose up 60°, heading 70°
    limited = quat_to_dcm(limit_tilt(q, 30.0))
    assert math.degrees(math.atan2(limited[1, 0], limited[0, 0])) == pytest.approx(70.0, abs=0.5)
    assert limit_tilt(q_from_euler(0.1, 0.1, 0.3), 30.0) == pytest.approx(q_from_euler(0.1, 0.1, 0.3))

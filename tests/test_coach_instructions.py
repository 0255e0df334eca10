"""The coach's instruction and target for chosen attitudes and coverage gaps.

Conventions under test (MAVLink ATTITUDE, NED, body front-right-down): roll > 0 puts the right
side down, pitch > 0 the nose up. A flip here would send the pilot the wrong way.
"""

import math

import numpy as np
import pytest

from gcs_magcal.attitude import q_angle_deg, q_from_euler, q_to_euler, q_to_matrix
from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage import SECTION_CENTRES, CoverageMap
from gcs_magcal.coach.tumble import Coach, describe_attitude

F = np.array([21.5, 1.5, 43.0])
H = float(np.linalg.norm(F))
CAL = Calibration(np.zeros(3), np.eye(3), H)
D = math.radians


@pytest.mark.parametrize(
    "roll, pitch, text",
    [
        (0, 0, "level"),
        (180, 0, "upside down"),
        (0, -45, "nose down 45°"),
        (0, 45, "nose up 45°"),
        (90, 0, "roll onto the right side"),
        (-90, 0, "roll onto the left side"),
        (30, 0, "right side down 30°"),
        (-30, 0, "left side down 30°"),
        (0, -89, "nose straight down"),
        (180, -30, "upside down, nose down 30°"),
    ],
)
def test_attitudes_in_the_pilots_words(roll, pitch, text):
    assert describe_attitude(q_from_euler(D(roll), D(pitch), D(10))) == text


def test_euler_round_trip():
    e = (D(20), D(-35), D(120))
    assert np.allclose(q_to_euler(q_from_euler(*e)), e)


def coverage_without(gap_attitude: np.ndarray, cap_deg: float = 40.0) -> tuple[CoverageMap, np.ndarray]:
    """Everything covered except a cap around the field direction seen at ``gap_attitude``."""
    u_gap = q_to_matrix(gap_attitude).T @ F / H
    v = np.random.default_rng(0).normal(size=(6000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    cov = CoverageMap(CAL)
    cov.extend(H * v[v @ u_gap < math.cos(D(cap_deg))])
    return cov, u_gap


def advise_level(cov: CoverageMap, coach: Coach | None = None, *, attitude=True):
    coach = coach or Coach()
    q = q_from_euler(0, 0, 0)
    x = q_to_matrix(q).T @ F
    cov.add(x)
    coach.observe_sample(0, x, cov)
    return coach.advise(cov, None, q if attitude else None, F), q


@pytest.mark.parametrize(
    "gap, words",
    [
        # What shows upside down is nearer by pitching past vertical (≈126°) than by a 180° roll
        # when the field dips 63°: the coach takes the nearer way.
        (q_from_euler(D(180), 0, 0), "nose straight down"),
        (q_from_euler(D(180), D(30), 0), "upside down"),
        (q_from_euler(0, D(-60), 0), "Nose down"),
        (q_from_euler(D(-90), 0, 0), "left side"),
        (q_from_euler(D(90), 0, D(90)), "right side"),
    ],
)
def test_the_target_lands_in_the_gap_and_the_words_name_it(gap, words):
    cov, u_gap = coverage_without(gap)
    advice, q_now = advise_level(cov)
    assert words.lower() in advice.instruction.lower(), advice.instruction
    assert not advice.done
    # The target attitude brings the field into the gap, along the advertised direction...
    u_t = q_to_matrix(advice.target_q).T @ F / H
    assert np.allclose(u_t, advice.target_direction, atol=1e-9)
    assert math.degrees(math.acos(u_t @ u_gap)) < 40
    # ...and "to go" is the rotation from here to there.
    assert advice.remaining_deg == pytest.approx(q_angle_deg(q_now, advice.target_q), abs=1e-6)
    assert f"{advice.remaining_deg:.0f}° to go" in advice.instruction


def test_the_nearest_way_is_chosen():
    # Gap around nose-down 60°: reaching it from level is a ~50° pitch, not a long way round.
    cov, _ = coverage_without(q_from_euler(0, D(-60), 0))
    advice, _ = advise_level(cov)
    assert advice.remaining_deg < 70


def test_without_attitude_the_instruction_is_approximate():
    cov, _ = coverage_without(q_from_euler(D(180), 0, 0))
    advice, _ = advise_level(cov, attitude=False)
    assert advice.target_q is None
    assert "approximate" in advice.instruction
    # Without attitude the target direction is taken to face down: the gap is belly-up.
    assert advice.target_direction[2] < 0


def test_nothing_known_yet():
    advice = Coach().advise(CoverageMap(), None, None, None)
    assert advice.instruction.startswith("Turn the vehicle slowly")
    assert advice.target_q is None and not advice.done


def test_a_slow_yaw_is_asked_for_when_it_sweeps_empty_sections():
    # Only level-ish directions covered: the upside-down band is empty all round.
    cov = CoverageMap(CAL)
    for yaw in range(0, 360, 5):
        for tilt in (-30, 0, 30):
            cov.add(q_to_matrix(q_from_euler(D(tilt), 0, D(yaw))).T @ F)
    advice, _ = advise_level(cov)
    assert "then yaw slowly" in advice.instruction
    g = q_to_matrix(advice.target_q).T @ [0, 0, 1]  # gravity in the target body frame
    assert g[2] < 0  # belly up: beyond vertical


def test_tilt_mode_asks_only_for_small_tilts_and_says_what_it_keeps():
    coach = Coach("tilt", max_tilt_deg=30)
    reach = coach.reachable_sections(F)
    assert 10 < reach.sum() < 60
    assert not reach[SECTION_CENTRES[:, 2] < -0.5].any()  # upside-down directions are out of reach
    cov, _ = coverage_without(q_from_euler(D(180), 0, 0), cap_deg=120)  # only a level-ish band covered
    advice, _ = advise_level(cov, coach)
    roll, pitch, _ = q_to_euler(advice.target_q)
    assert abs(math.degrees(roll)) <= 30.5 and abs(math.degrees(pitch)) <= 30.5
    assert "upside" not in advice.instruction.lower()
    # before any fit nothing is decided; the live fit then says what it keeps (fit_from_current)
    assert advice.fit_model == "auto" and advice.kept_parameters == ()
    assert advice.sections_needed <= reach.sum()


def test_bad_modes_are_refused():
    with pytest.raises(ValueError, match="mode"):
        Coach("sideways")
    with pytest.raises(ValueError, match="max_tilt_deg"):
        Coach("tilt", max_tilt_deg=120)


def test_south_of_the_magnetic_equator_level_flight_lights_the_top_half():
    # Canberra: the field points up (negative down component).
    f_south = np.array([23.0, 5.2, -53.1])
    h = float(np.linalg.norm(f_south))
    cov = CoverageMap(Calibration(np.zeros(3), np.eye(3), h))
    for yaw in range(0, 360, 5):  # only near-level attitudes
        for tilt in (-30, 0, 30):
            cov.add(q_to_matrix(q_from_euler(D(tilt), D(tilt / 2), D(yaw))).T @ f_south)
    advice = Coach().advise(cov, None, q_from_euler(0, 0, 0), f_south)
    assert "the belly half of the sphere is thin" in advice.reasons_not_done
    assert "the top half of the sphere is thin" not in advice.reasons_not_done
    u_t = q_to_matrix(advice.target_q).T @ f_south / h
    assert np.allclose(u_t, advice.target_direction, atol=1e-9)
    assert u_t[2] > 0  # the missing directions: field into the belly, i.e. belly up


def test_a_rotated_sensor_frame_is_turned_into_body_terms():
    # A PX4 external compass mounted yaw 90° (CAL_MAGn_ROT = 2): body = R · sensor.
    R = q_to_matrix(q_from_euler(0, 0, D(90)))
    v = np.random.default_rng(0).normal(size=(6000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    u_gap_body = q_to_matrix(q_from_euler(0, D(-60), 0)).T @ F / H  # the field seen nose down 60°
    u_gap = R.T @ u_gap_body  # ...in the sensor frame
    cov = CoverageMap(CAL)
    cov.extend(H * v[v @ u_gap < math.cos(D(40))])
    coach = Coach(frame_to_body=R)
    q = q_from_euler(0, 0, 0)
    x = R.T @ (q_to_matrix(q).T @ F)
    cov.add(x)
    coach.observe_sample(0, x, cov)
    advice = coach.advise(cov, None, q, F)
    # At the target attitude the sensor sees the field along the target direction (sensor frame).
    u_t = R.T @ (q_to_matrix(advice.target_q).T @ F) / H
    assert np.allclose(u_t, advice.target_direction, atol=1e-9)
    assert math.degrees(math.acos(u_t @ u_gap)) < 40
    assert "nose down" in advice.instruction.lower()

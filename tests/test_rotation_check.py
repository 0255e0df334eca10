"""The mount-rotation check on synthetic tumbles: every rotation of both enums is found, a right
one in force stays, the calibration moves to the new body frame exactly, and the gate's rules.

Samples: attitudes q_i (body → NED), the true body field Q_iᵀ f, the sensor's axes
R_true⁻¹ · that, then the fitting frame of the firmware (ArduPilot: rotated by the
COMPASS_ORIENT in force; PX4: the sensor frame), with noise as on real parts (0.3 µT, and a
0.5° attitude error).
"""

from __future__ import annotations

import numpy as np
import pytest

from gcs_magcal.attitude import q_from_axis_angle, q_to_matrices
from gcs_magcal.calibration import Calibration
from gcs_magcal.checks.gate import judge_rotation
from gcs_magcal.checks.rotation import (
    Mount,
    check_rotation,
    check_rotation_timed,
    check_with_reference,
    pair_attitudes,
    reexpress,
    triad_attitudes,
)
from gcs_magcal.firmware import rotations as rot
from gcs_magcal.fit.synthetic import random_attitudes

FIELD_NED_UT = np.array([21.5, 1.4, 43.3])


def _noisy(rng: np.random.Generator, q: np.ndarray, deg: float) -> np.ndarray:
    """q ⊗ δq, δq a rotation by N(0, deg²) about a random axis (an AHRS's attitude error)."""
    axis = rng.normal(size=(len(q), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    half = np.radians(deg) * rng.normal(size=len(q)) / 2
    dq = np.column_stack([np.cos(half), np.sin(half)[:, None] * axis])
    w1, x1, y1, z1 = q.T
    w2, x2, y2, z2 = dq.T
    return np.column_stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def tumble(firmware: str, true: int, in_force: int, *, n: int = 300, tilt: float | None = None,
           seed: int = 0, noise_ut: float = 0.3, attitude_deg: float = 0.5):
    """(corrected samples in the fitting frame, attitudes as the AHRS reports them, frame rotation)."""
    rng = np.random.default_rng(seed)
    q = random_attitudes(rng, n, tilt)
    body = np.einsum("nji,j->ni", q_to_matrices(q), FIELD_NED_UT)
    sensor = body @ np.linalg.inv(rot.lookup(firmware, true).matrix).T
    frame = rot.lookup(firmware, in_force).matrix if firmware == "ardupilot" else np.eye(3)
    corrected = sensor @ frame.T + rng.normal(0, noise_ut, (n, 3))
    return corrected, _noisy(rng, q, attitude_deg), frame


@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_every_rotation_is_found_from_a_tumble(firmware: str) -> None:
    for n, true in enumerate(rot.candidates(firmware)):
        in_force = rot.lookup(firmware, 0 if true.value else 2)
        c, q, frame = tumble(firmware, true.value, in_force.value, seed=n)
        check = check_rotation(c, q, FIELD_NED_UT, firmware=firmware, in_force=in_force, frame_rotation=frame)
        assert check.status == "found", (true.value, check.reason)
        assert check.found.value == true.value, (true.value, check.reason)
        assert check.fitting == [true]


@pytest.mark.parametrize(("firmware", "value"), [("ardupilot", 6), ("ardupilot", 38), ("ardupilot", 41),
                                                 ("px4", 6), ("px4", 45), ("ardupilot", 26)])
def test_a_right_rotation_in_force_stays(firmware: str, value: int) -> None:
    c, q, frame = tumble(firmware, value, value, seed=value)
    check = check_rotation(c, q, FIELD_NED_UT, firmware=firmware, in_force=rot.lookup(firmware, value),
                           frame_rotation=frame)
    assert check.status == "confirmed", check.reason
    assert not check.contradicts_in_force and check.allows(rot.lookup(firmware, value))


def test_heavy_session_without_heading_reference_keeps_the_one_in_force_or_refuses() -> None:
    """Level (tilt ≤ 3°) data cannot tell yaw rotations apart; the in-force one stays
    when it fits, and a wrong one is not replaced by a guess."""
    c, q, frame = tumble("ardupilot", 0, 0, tilt=3.0, n=400)
    check = check_rotation(c, q, FIELD_NED_UT, firmware="ardupilot", in_force=rot.lookup("ardupilot", 0),
                           frame_rotation=frame)
    assert check.status == "ambiguous" and not check.contradicts_in_force
    assert {r.value for r in check.fitting} >= {0, 1, 7}
    c, q, frame = tumble("ardupilot", 2, 0, tilt=3.0, n=400)
    check = check_rotation(c, q, FIELD_NED_UT, firmware="ardupilot", in_force=rot.lookup("ardupilot", 4),
                           frame_rotation=rot.lookup("ardupilot", 4).matrix)
    assert check.status in ("ambiguous", "found")
    if check.status == "ambiguous":
        assert check.contradicts_in_force and check.found is None


def test_a_heading_reference_resolves_the_yaw_family() -> None:
    rng = np.random.default_rng(4)
    q = random_attitudes(rng, 300, 10.0)
    body = np.einsum("nji,j->ni", q_to_matrices(q), FIELD_NED_UT)
    c = body @ np.linalg.inv(rot.lookup("ardupilot", 2).matrix).T + rng.normal(0, 0.3, (300, 3))
    check = check_rotation(c, q, FIELD_NED_UT, firmware="ardupilot", in_force=rot.lookup("ardupilot", 0),
                           heading_attitude=q)
    assert check.status == "found" and check.found.value == 2 and check.heading_reference


def test_a_bad_attitude_fits_no_rotation() -> None:
    c, q, _ = tumble("ardupilot", 0, 0, attitude_deg=20.0)
    check = check_rotation(c, q, FIELD_NED_UT, firmware="ardupilot", in_force=rot.lookup("ardupilot", 0))
    assert check.status == "no_fit" and check.fitting == [] and check.contradicts_in_force
    assert not check.allows(rot.lookup("ardupilot", 0))


@pytest.mark.parametrize(("firmware", "value"), [("ardupilot", 101), ("ardupilot", 102), ("px4", 100)])
def test_a_custom_rotation_in_force_is_not_checked(firmware: str, value: int) -> None:
    c, q, _ = tumble(firmware, 0, 0)
    check = check_rotation(c, q, FIELD_NED_UT, firmware=firmware, in_force=rot.lookup(firmware, value))
    assert not check.checked and "custom" in check.reason


def test_reexpress_moves_offsets_and_matrix_into_the_new_body_frame() -> None:
    """ArduPilot adds OFS after COMPASS_ORIENT: the fit in the old body frame, re-expressed,
    corrects the new body-frame raw field to the same vector turned by P = R_new R_old⁻¹."""
    rng = np.random.default_rng(2)
    a = np.eye(3) + 0.05 * rng.normal(size=(3, 3))
    cal = Calibration(np.array([30.0, -12.0, 7.0]), a @ a.T, 48.0)
    old, new = rot.lookup("ardupilot", 0).matrix, rot.lookup("ardupilot", 6).matrix
    raw_sensor = rng.normal(0, 50, (20, 3))
    moved = reexpress(cal, old, new)
    p = new @ old.T
    np.testing.assert_allclose(moved.correct(raw_sensor @ new.T), cal.correct(raw_sensor @ old.T) @ p.T, atol=1e-9)
    # yaw 270: x' = y, y' = −x, so the offset (30, −12, 7) becomes (−12, −30, 7)
    np.testing.assert_allclose(moved.offset, [-12.0, -30.0, 7.0], atol=1e-12)
    np.testing.assert_allclose(moved.matrix, p @ cal.matrix @ p.T, atol=1e-12)


def test_pairing_interpolates_and_counts_stale() -> None:
    q0 = np.array([1.0, 0, 0, 0])
    q1 = q_from_axis_angle([0, 0, 1], np.radians(20))
    q, ok = pair_attitudes([50_000, 500_000], [0, 100_000], [q0, q1])
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(q[0], q_from_axis_angle([0, 0, 1], np.radians(10)), atol=2e-3)


def test_skewed_clocks_are_taken_out() -> None:
    """The magnetometer's timestamps 80 ms behind the attitude's (as ArduPilot SITL's RAW_IMU):
    the right mount still fits within a degree once paired at t + τ."""
    rng = np.random.default_rng(3)
    t_att = np.arange(0, 60e6, 100e3)
    axis = np.array([1.0, 0.6, 0.3])
    q_att = np.array([q_from_axis_angle(axis, np.radians(60) * t * 1e-6) for t in t_att])
    t_mag = np.arange(1e6, 59e6, 50e3)
    q_true, _ = pair_attitudes(t_mag, t_att, q_att)
    body = np.einsum("nji,j->ni", q_to_matrices(q_true), FIELD_NED_UT) + rng.normal(0, 0.3, (len(t_mag), 3))
    check = check_rotation_timed(t_mag - 80e3, body, t_att, q_att, FIELD_NED_UT, firmware="ardupilot",
                                 in_force=rot.lookup("ardupilot", 0))
    assert check.attitude_lag_ms == pytest.approx(80.0, abs=20.0)
    assert check.best_rms_deg() < 1.5


def _mount(external: bool, firmware: str = "ardupilot") -> Mount:
    param = ("COMPASS_ORIENT" if firmware == "ardupilot" else "CAL_MAG0_ROT") if external else None
    board = "AHRS_ORIENTATION" if firmware == "ardupilot" else "SENS_BOARD_ROT"
    return Mount(firmware, rot.lookup(firmware, 0), external, param, board, np.eye(3))


def test_gate_writes_a_found_rotation_only_on_an_external_compass() -> None:
    c, q, _ = tumble("ardupilot", 6, 0)
    check = check_rotation(c, q, FIELD_NED_UT, firmware="ardupilot", in_force=rot.lookup("ardupilot", 0))
    verdict = judge_rotation(check, _mount(True))
    assert verdict.reasons == () and verdict.target.value == 6
    assert "0 (none) to 6 (yaw 270°)" in verdict.warnings[0]
    internal = judge_rotation(check, _mount(False))
    assert internal.target is None and "AHRS_ORIENTATION" in internal.reasons[0]
    forced = judge_rotation(check, _mount(False), force=True)
    assert forced.target is None and forced.reasons == ()
    unknown = Mount("ardupilot", rot.lookup("ardupilot", 0), None, None, "AHRS_ORIENTATION", np.eye(3))
    verdict = judge_rotation(check, unknown)
    assert verdict.target is None and "whether this compass is external is not known" in verdict.reasons[0]


def test_force_never_writes_a_rotation_the_check_contradicts() -> None:
    c, q, _ = tumble("px4", 0, 0, attitude_deg=20.0)
    check = check_rotation(c, q, FIELD_NED_UT, firmware="px4", in_force=rot.lookup("px4", 0))
    assert judge_rotation(check, _mount(True, "px4")).reasons
    forced = judge_rotation(check, _mount(True, "px4"), force=True)
    assert forced.target is None and forced.reasons == () and "kept" in forced.warnings[0]


def test_an_internal_compass_gives_the_heading_a_yawed_vehicle_lacks() -> None:
    """Yaw only: the inclination cannot single out a GPS puck turned by 90° (several yaws fit
    alike), the internal compass's heading can."""
    rng = np.random.default_rng(7)
    n = 400
    q = random_attitudes(rng, n, 3.0)
    body = np.einsum("nji,j->ni", q_to_matrices(q), FIELD_NED_UT)
    external = body @ np.linalg.inv(rot.lookup("ardupilot", 2).matrix).T + rng.normal(0, 0.3, (n, 3))
    internal = body + rng.normal(0, 0.45, (n, 3))
    times = np.arange(n) * 50_000.0
    q_seen = _noisy(rng, q, 0.5)
    alone = check_rotation(external, q_seen, FIELD_NED_UT, firmware="ardupilot", in_force=rot.lookup("ardupilot", 0))
    assert alone.status == "ambiguous" and alone.found is None and len(alone.fitting) > 1
    check = check_with_reference(times, external, times, q_seen, FIELD_NED_UT, lag_us=0.0, reference_time_us=times,
                                 reference_body_ut=internal, reference_lag_us=0.0, reference_name="compass 1",
                                 firmware="ardupilot", in_force=rot.lookup("ardupilot", 0))
    assert check.status == "found" and check.found.value == 2 and check.heading_source == "compass 1"
    assert "heading from compass 1" in check.reason


def test_triad_rebuilds_the_attitude() -> None:
    rng = np.random.default_rng(8)
    q = random_attitudes(rng, 50)
    m = q_to_matrices(q)
    down = m[:, 2, :]
    field_body = np.einsum("nji,j->ni", m, FIELD_NED_UT)
    np.testing.assert_allclose(triad_attitudes(down, field_body, FIELD_NED_UT), m, atol=1e-9)

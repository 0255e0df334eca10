"""The simulated vehicle's pure parts: truth generation, the eq. 3.6 magnetometer, motions, frames."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest

from gcs_magcal.calibration import Calibration
from gcs_magcal.sim.frames import body_rate, quat_from_euler, quat_to_dcm, quat_to_euler, sensor_rotation
from gcs_magcal.sim.magnetometer import Magnetometer
from gcs_magcal.sim.motion import Follow, make_motion
from gcs_magcal.sim.truth import complete_truth, dump_truth, generate_truth, load_truth

DAY = dt.date(2026, 6, 1)


def _unit_sphere(n: int, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_frames_follow_the_brief_conventions():
    # yaw 90°: the nose (body x) points east; roll 90°: the right wing (body y) points down
    assert np.allclose(quat_to_dcm(quat_from_euler(0, 0, math.pi / 2)) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(quat_to_dcm(quat_from_euler(math.pi / 2, 0, 0)) @ [0, 1, 0], [0, 0, 1])
    angles = (0.3, -0.4, 2.0)
    assert np.allclose(quat_to_euler(quat_from_euler(*angles)), angles)
    q0, q1 = quat_from_euler(0, 0, 0), quat_from_euler(0, 0, 0.1)
    assert np.allclose(body_rate(q0, q1, 0.5), [0, 0, 0.2])
    # ROTATION_YAW_90 maps sensor x onto body y
    assert np.allclose(sensor_rotation(2) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(sensor_rotation(-1), np.eye(3))


def test_generated_truth_is_seeded_json_and_realistic(tmp_path):
    a = generate_truth("ardupilot", seed=4, date=DAY)
    assert a == generate_truth("ardupilot", seed=4, date=DAY)
    assert a != generate_truth("ardupilot", seed=5, date=DAY)
    path = tmp_path / "t.json"
    dump_truth(a, path)
    assert load_truth(path) == a
    field = a["field_strength_ut"]
    assert 40.0 < field < 55.0  # central Europe
    hard = [np.linalg.norm(c["hard_iron_ut"]) / field for c in a["compasses"]]
    assert max(hard) == pytest.approx(1.5) and min(hard) > 0.2
    for c in a["compasses"]:
        soft = np.asarray(c["soft_iron"])
        assert np.allclose(soft, soft.T) and np.abs(soft - np.eye(3)).max() <= 0.2
        assert c["current_params"], "ArduPilot boots with an old calibration to un-apply"
    assert [c["instance"] for c in a["compasses"]] == [0, 1, 2]


def test_px4_default_truth_has_a_non_trivial_slot_order():
    t = generate_truth("px4", seed=0, date=DAY)
    assert [(c["instance"], c["slot"]) for c in t["compasses"]] == [(0, 1), (1, 0)]
    assert set(t["compasses"][0]["ideal_params"]) >= {"CAL_MAG1_XOFF", "CAL_MAG1_XODIAG"}


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_truth_calibration_maps_raw_readings_onto_the_true_sphere(autopilot):
    truth = generate_truth(autopilot, seed=2, date=DAY)
    for spec in truth["compasses"]:
        spec = {**spec, "orientation": 6 if spec["external"] else spec["orientation"], "noise_std_ut": 0.0}
        spec = complete_truth({**truth, "compasses": [spec]})["compasses"][0]
        mag = Magnetometer(spec, np.random.default_rng(0))
        h_body = _unit_sphere(200) * truth["field_strength_ut"]
        raw = np.array([mag.read(h) for h in h_body])
        if spec["fitting_frame"] == "body":  # ArduPilot fits after COMPASS_ORIENT
            raw = raw @ mag.r_mount.T
        cal = Calibration.from_dict(spec["calibration"])
        assert np.allclose(np.linalg.norm(cal.correct(raw), axis=1), truth["field_strength_ut"], atol=1e-9)
        assert np.allclose(cal.matrix, cal.matrix.T)
        assert spec["residual_rotation_deg"] < 2.0


def test_ideal_params_follow_each_firmware_sign_and_units():
    ap = generate_truth("ardupilot", seed=1, date=DAY)["compasses"][1]
    b = ap["calibration"]["offset_ut"]
    assert ap["ideal_params"]["COMPASS_OFS2_X"] == pytest.approx(-10.0 * b[0])  # mG, added
    assert ap["ideal_params"]["COMPASS_ODI2_Y"] == pytest.approx(ap["calibration"]["matrix"][0][2])
    px4 = generate_truth("px4", seed=1, date=DAY)["compasses"][1]
    slot = px4["slot"]
    assert px4["ideal_params"][f"CAL_MAG{slot}_ZOFF"] == pytest.approx(px4["calibration"]["offset_ut"][2] / 100.0)
    assert px4["ideal_params"][f"CAL_MAG{slot}_ZODIAG"] == pytest.approx(px4["calibration"]["matrix"][1][2])


def test_magnetometer_noise_and_saturation():
    spec = complete_truth({"autopilot": "px4", "field_ned_ut": [20, 0, 45],
                           "compasses": [{"device_id": 1, "noise_std_ut": 0.5, "range_ut": 100.0,
                                          "hard_iron_ut": [90.0, 0.0, 0.0]}]})["compasses"][0]
    mag = Magnetometer(spec, np.random.default_rng(1))
    readings = np.array([mag.read([0.0, 0.0, 45.0]) for _ in range(2000)])
    assert np.std(readings[:, 1]) == pytest.approx(0.5, rel=0.1)
    assert np.allclose(readings[:, 0], 90.0, atol=3.0)
    assert mag.read([30.0, 0.0, 0.0])[0] == 100.0  # 120 µT clips at the range
    mag.saturate(2)
    assert mag.read([0.0, 0.0, 0.0])[2] == 100.0


def _body_directions(motion: str, seconds: float, step_s: float = 0.1) -> np.ndarray:
    m = make_motion(motion)
    down = np.array([0.0, 0.0, 1.0])
    return np.array([quat_to_dcm(m.attitude(t)).T @ down for t in np.arange(0.0, seconds, step_s)])


def test_tumble_covers_the_whole_sphere_and_yaw_only_stays_nearly_level():
    seen = _body_directions("tumble", 60.0)
    targets = _unit_sphere(200, seed=9)
    worst = np.degrees(np.arccos(np.clip((targets @ seen.T).max(axis=1), -1, 1))).max()
    assert worst < 22.0
    tilt = np.degrees(np.arccos(np.clip(_body_directions("yaw", 60.0)[:, 2], -1, 1)))
    assert tilt.max() < 12.0


def test_sides_visit_the_six_px4_orientations():
    gravity = _body_directions("sides", 60.0)
    for axis in np.vstack([np.eye(3), -np.eye(3)]):
        assert (gravity @ axis).max() > 0.99


def test_follow_turns_toward_the_target_at_a_human_pace():
    follow = Follow(seed=0)
    start = follow.attitude(0.0)
    target = quat_from_euler(math.radians(90.0), 0.0, 0.0)
    follow.set_target(target)
    times = np.arange(0.02, 8.0, 0.02)
    angles = []
    for t in times:
        q = follow.attitude(t)
        angles.append(math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q, target)))))))
    assert angles[-1] < 4.0  # there, give or take the hand jitter
    reached = times[int(np.argmax(np.array(angles) < 5.0))]
    initial = math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(start, target))))))
    assert 30.0 <= (initial - 5.0) / reached <= 95.0

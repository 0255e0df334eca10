"""The motor compensation a flight fit plans, checked through each firmware's own forward
model: with the planned parameters the firmware's corrected field is the true field again at
any current (a sign or frame error would double the interference instead)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_magcal import Calibration
from gcs_magcal.firmware import get_firmware
from gcs_magcal.firmware.base import MotorState
from gcs_magcal.upload.plan import make_plan, motor_values
from tests.test_generations_firmware import ap_params, px4_params

A = np.array([[1.03, 0.01, -0.005], [0.01, 0.98, 0.0], [-0.005, 0.0, 1.0]])
B_UT = np.array([12.0, -6.0, 9.0])
K_UT_PER_A = np.array([0.8, -0.5, 1.2])  # raw frame: raw = A⁻¹ h + b + k·I
FIELD = np.array([[23.0, 5.0, -53.0], [-10.0, 20.0, -50.0], [0.0, -24.0, -52.0]])


def _raw(current_a: float) -> np.ndarray:
    return np.linalg.solve(A, FIELD.T).T + B_UT + K_UT_PER_A * current_a


@pytest.mark.parametrize("current_a", [0.0, 13.0, 46.0])
def test_ardupilot_compass_mot_removes_the_interference(current_a: float):
    fw = get_firmware("ardupilot")
    params = ap_params("4.5") | {"COMPASS_MOTCT": 0.0}
    plan = make_plan(fw, params, {0: Calibration(B_UT, A, 58.0)}, motors={0: ("current", K_UT_PER_A, A)})
    new = params | plan.new_values
    assert new["COMPASS_MOTCT"] == 2
    mot = np.array([new[f"COMPASS_MOT_{a}"] for a in "XYZ"])
    np.testing.assert_allclose(mot, -A @ K_UT_PER_A * 10, rtol=1e-6)  # mG per A, after the correction
    seen = fw.apply(_raw(current_a), new, 0, motor=MotorState(current_a=current_a, armed=True))
    np.testing.assert_allclose(seen, FIELD, atol=1e-3)


@pytest.mark.parametrize("current_a", [0.0, 30.0])
def test_px4_power_compensation_removes_the_interference(current_a: float):
    fw = get_firmware("px4")
    params = px4_params("1.14")
    plan = make_plan(fw.with_device_ids({0: 396825}), params, {0: Calibration(B_UT, A, 58.0)},
                     motors={0: ("current", K_UT_PER_A, A)})
    new = params | plan.new_values
    assert new["CAL_MAG_COMP_TYP"] == 2
    seen = fw.correct(_raw(current_a), new, 0, motor=MotorState(current_a=current_a, armed=True))
    np.testing.assert_allclose(seen, FIELD, atol=1e-3)


def test_throttle_compensation_type():
    fw = get_firmware("ardupilot")
    values = motor_values(fw, ap_params("4.5"), 0, ("throttle", K_UT_PER_A, A))
    assert values["COMPASS_MOTCT"] == 1
    seen = fw.apply(_raw(0.6), ap_params("4.5") | values | {
        f"COMPASS_OFS_{a}": -10 * b for a, b in zip("XYZ", B_UT, strict=True)} | {
        f"COMPASS_DIA_{a}": A[i, i] for i, a in enumerate("XYZ")} | {
        "COMPASS_ODI_X": A[0, 1], "COMPASS_ODI_Y": A[0, 2], "COMPASS_ODI_Z": A[1, 2], "COMPASS_SCALE": 1.0},
        0, motor=MotorState(throttle=0.6, armed=True))
    np.testing.assert_allclose(seen, FIELD, atol=1e-3)

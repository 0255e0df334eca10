"""ArduPilot mapping: forward model written here from AP_Compass_Backend::correct_field."""

from __future__ import annotations

import numpy as np
import pytest
from test_firmware_wire import raw_imu, scaled_imu

from gcs_magcal import Calibration
from gcs_magcal.firmware import CalibrationUnknownError, MotorState, firmware_from_heartbeat, get_firmware
from gcs_magcal.firmware.base import decode_device_id

AP = get_firmware("ardupilot")

SETS = {  # stream index → (OFS, DIA, ODI, SCALE, MOT) names, spelled out independently of the profile
    0: ("COMPASS_OFS", "COMPASS_DIA", "COMPASS_ODI", "COMPASS_SCALE", "COMPASS_MOT"),
    1: ("COMPASS_OFS2", "COMPASS_DIA2", "COMPASS_ODI2", "COMPASS_SCALE2", "COMPASS_MOT2"),
    2: ("COMPASS_OFS3", "COMPASS_DIA3", "COMPASS_ODI3", "COMPASS_SCALE3", "COMPASS_MOT3"),
}


def vehicle_params(index, ofs=(0, 0, 0), dia=(1, 1, 1), odi=(0, 0, 0), scale=0.0, mot=(0, 0, 0), motct=0):
    o, d, od, s, m = SETS[index]
    p = {"COMPASS_MOTCT": motct, s: scale}
    for prefix, values in ((o, ofs), (d, dia), (od, odi), (m, mot)):
        for axis, v in zip("XYZ", values, strict=True):
            p[f"{prefix}_{axis}"] = float(v)
    return p


def forward_mg(raw_mg, params, index, mot_factor=0.0):
    """ArduPilot correct_field, step by step: += OFS; *= SCALE (if in window); M·; += MOT·factor."""
    o, d, od, s, m = SETS[index]
    get = lambda prefix: np.array([params[f"{prefix}_{a}"] for a in "XYZ"])  # noqa: E731
    dia = get(d)
    if not dia.any():
        dia = np.ones(3)
    odi = get(od)
    M = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
    v = np.asarray(raw_mg, float) + get(o)
    scale = params.get(s, 0.0)
    if 1 / 1.5 <= scale <= 1.5:
        v = v * scale
    v = v @ M.T
    if params.get("COMPASS_MOTCT", 0) in (1, 2):
        v = v + get(m) * mot_factor
    return v


def random_calibration(rng, strength=50.0):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    A = q @ np.diag(rng.uniform(0.8, 1.25, 3)) @ q.T
    return Calibration(rng.uniform(-40, 40, 3), A, strength)


def test_hand_computed_vector():
    p = vehicle_params(0, ofs=(100, 200, 300), dia=(1.0, 1.1, 1.2), odi=(0.004, 0.005, 0.005))
    raw_ut = np.array([20.0, -10.0, 40.0])  # (200, -100, 400) mG; + OFS = (300, 100, 700)
    expected_mg = np.array([300 + 0.4 + 3.5, 1.2 + 110 + 3.5, 1.5 + 0.5 + 840])
    assert np.allclose(AP.apply(raw_ut, p, 0) * 10, expected_mg)
    assert np.allclose(AP.unapply(expected_mg / 10, p, 0), raw_ut)
    p["COMPASS_SCALE"] = 1.2  # inside the window: multiplies after OFS, before M
    assert np.allclose(AP.apply(raw_ut, p, 0) * 10, [360 + 0.48 + 4.2, 1.44 + 132 + 4.2, 1.8 + 0.6 + 1008])
    for ignored in (2.0, 0.5, 0.0):
        p["COMPASS_SCALE"] = ignored
        assert np.allclose(AP.apply(raw_ut, p, 0) * 10, expected_mg), ignored


def test_all_zero_dia_means_identity():
    p = vehicle_params(1, ofs=(10, 0, 0), dia=(0, 0, 0))
    assert np.allclose(AP.apply([1.0, 2.0, 3.0], p, 1), [2.0, 2.0, 3.0])


@pytest.mark.parametrize("index", [0, 1, 2])
def test_encode_forward_unapply_round_trip(index):
    rng = np.random.default_rng(10 + index)
    current = vehicle_params(index, ofs=(-120, 35, 410), dia=(0.97, 1.04, 1.01), odi=(0.02, -0.015, 0.01),
                             scale=1.08)
    raw_ut = rng.normal(size=(200, 3)) * 30 + rng.uniform(-20, 20, 3)
    # The vehicle streams raw corrected by its current calibration; un-applying recovers raw.
    streamed_ut = forward_mg(raw_ut * 10, current, index) / 10
    assert np.allclose(AP.unapply(streamed_ut, current, index), raw_ut, atol=1e-9)
    # A new fit, encoded, makes the firmware stream exactly what the calibration predicts.
    cal = random_calibration(rng)
    new = {**current, **AP.encode(cal, current, index)}
    assert set(new) == set(current)  # only existing names for this instance
    streamed_new_mg = forward_mg(raw_ut * 10, new, index)
    assert np.allclose(streamed_new_mg, cal.correct(raw_ut) * 10, rtol=1e-5, atol=1e-3)
    assert np.allclose(AP.unapply(streamed_new_mg / 10, new, index), raw_ut, atol=1e-3)
    back = AP.current_calibration(new, index)
    assert np.allclose(back.offset, cal.offset, atol=1e-4) and np.allclose(back.matrix, cal.matrix, atol=1e-5)


def test_offset_sign_and_unit():
    cal = Calibration(np.array([10.0, -20.0, 5.0]), np.eye(3), 50.0)  # b in µT
    enc = AP.encode(cal, vehicle_params(0), 0)
    # corrected = raw − b  ⇔  raw + OFS with OFS = −b, in mG
    assert (enc["COMPASS_OFS_X"], enc["COMPASS_OFS_Y"], enc["COMPASS_OFS_Z"]) == (-100.0, 200.0, -50.0)


def test_offdiagonal_placement():
    A = np.array([[1.0, 0.01, 0.02], [0.01, 1.0, 0.03], [0.02, 0.03, 1.0]])
    enc = AP.encode(Calibration(np.ones(3), A, 50.0), vehicle_params(2), 2)
    s = enc["COMPASS_SCALE3"]
    assert enc["COMPASS_ODI3_X"] * s == pytest.approx(0.01, rel=1e-5)
    assert enc["COMPASS_ODI3_Y"] * s == pytest.approx(0.02, rel=1e-5)
    assert enc["COMPASS_ODI3_Z"] * s == pytest.approx(0.03, rel=1e-5)


def test_scale_split_follows_the_window():
    p = vehicle_params(0)
    enc = AP.encode(Calibration(np.ones(3), 1.2 * np.eye(3), 50.0), p, 0)
    assert enc["COMPASS_SCALE"] == pytest.approx(1.2) and enc["COMPASS_DIA_X"] == pytest.approx(1.0)
    enc = AP.encode(Calibration(np.ones(3), 2.0 * np.eye(3), 50.0), p, 0)  # outside: SCALE would be ignored
    assert enc["COMPASS_SCALE"] == 0.0 and enc["COMPASS_DIA_Y"] == pytest.approx(2.0)
    assert np.allclose(forward_mg([100.0, 0, 0], {**p, **enc}, 0), [2 * (100 - 10), 0 - 20, 0 - 20])


def test_never_an_exactly_zero_offset_vector():
    enc = AP.encode(Calibration.identity(), vehicle_params(0), 0)
    ofs = [enc[f"COMPASS_OFS_{a}"] for a in "XYZ"]
    assert any(v != 0 for v in ofs) and max(abs(v) for v in ofs) < 1.0  # below the 1 mG quantum


def test_values_are_float32_exact():
    enc = AP.encode(random_calibration(np.random.default_rng(3)), vehicle_params(0), 0)
    assert all(float(np.float32(v)) == v for v in enc.values())


def test_quantized_stream_unapplies_within_a_quantum():
    rng = np.random.default_rng(4)
    p = vehicle_params(0, ofs=(300, -200, 50), dia=(1.1, 0.9, 1.0), scale=1.3)
    raw = rng.normal(size=(500, 3)) * 35
    wire = np.trunc(forward_mg(raw * 10, p, 0))  # int16 mG, truncated toward zero
    err = AP.unapply(wire / 10, p, 0) - raw
    assert np.abs(err).max() < 0.1 / (1.3 * 0.9) + 1e-9  # one 0.1 µT quantum through (sM)⁻¹
    assert np.allclose(AP.apply(raw, p, 0, quantize=True), wire / 10)


def test_motor_compensation():
    p = vehicle_params(0, ofs=(10, 20, 30), mot=(5.0, -2.0, 1.0), motct=2)
    raw = np.array([10.0, 20.0, 30.0])
    with pytest.raises(CalibrationUnknownError, match="current"):
        AP.unapply(raw, p, 0)
    streamed = forward_mg(raw * 10, p, 0, mot_factor=12.0) / 10
    assert np.allclose(AP.unapply(streamed, p, 0, motor=MotorState(current_a=12.0)), raw)
    p["COMPASS_MOTCT"] = 1  # throttle: disarmed means throttle 0
    assert np.allclose(AP.unapply(forward_mg(raw * 10, p, 0) / 10, p, 0, motor=MotorState(armed=False)), raw)
    with pytest.raises(CalibrationUnknownError):
        AP.unapply(raw, p, 0, motor=MotorState(armed=True))


def test_missing_parameters_are_unknown_not_guessed():
    p = vehicle_params(1)
    del p["COMPASS_DIA2_Y"]
    with pytest.raises(CalibrationUnknownError, match="COMPASS_DIA2_Y"):
        AP.unapply([1.0, 2.0, 3.0], p, 1)


@pytest.mark.parametrize("bad", [{"dia": (0.0, 1.0, 1.0), "odi": (0.0, 0.0, 0.0)},  # singular M
                                 {"dia": (1.0, 1.0, 1.0), "odi": (1.0, 0.0, 0.0)},  # singular M
                                 {"ofs": (float("nan"), 0.0, 0.0)}, {"odi": (float("inf"), 0.0, 0.0)}])
def test_a_calibration_that_cannot_be_undone_is_unknown_not_a_crash(bad):
    """Values a damaged log can hold (found by benchmarks/fuzz_replay.py: LinAlgError in unapply)."""
    p = vehicle_params(0, **bad)
    with pytest.raises(CalibrationUnknownError, match="cannot be undone"):
        AP.unapply([1.0, 2.0, 3.0], p, 0)


def test_non_finite_integer_parameters_are_unset_not_a_crash():
    """A damaged log's NaN / inf in an integer parameter (found by the fuzz benchmark: ValueError
    in compass_slots) reads as not set; a NaN COMPASS_MOTCT leaves the un-apply unknown."""
    p = vehicle_params(0) | {"COMPASS_DEV_ID": float("nan"), "COMPASS_PRIO1_ID": float("inf"),
                             "COMPASS_ORIENT": float("nan")}
    slot = next(s for s in AP.compass_slots(p) if s.stream_index == 0)
    assert slot.device_id == 0 and slot.orientation is None
    with pytest.raises(CalibrationUnknownError, match="COMPASS_MOTCT"):
        AP.unapply([1.0, 2.0, 3.0], vehicle_params(0) | {"COMPASS_MOTCT": float("nan")}, 0)


def test_compass1_spelling():
    p = {f"COMPASS1_{k}_{a}": v for k, v in (("OFS", 50.0), ("DIA", 1.0), ("ODI", 0.0)) for a in "XYZ"}
    p["COMPASS1_DEV_ID"] = 97539
    assert np.allclose(AP.apply([0.0, 0.0, 0.0], p, 0), [5.0, 5.0, 5.0])
    enc = AP.encode(Calibration(np.array([1.0, 2.0, 3.0]), np.eye(3), 50.0), p, 0)
    assert enc["COMPASS1_OFS_Z"] == -30.0 and "COMPASS_OFS_Z" not in enc
    assert AP.compass_slots(p)[0].device_id == 97539


def test_device_ids_decode_by_hand():
    # 97539 = 0x017D03: low byte 0x03 → bus_type 3 (DroneCAN), bus 0; address 0x7D = node 125; devtype 1.
    d = decode_device_id(97539)
    assert (d.bus_type, d.bus, d.address, d.devtype) == (3, 0, 125, 1)
    # 131874 = 0x020322: 0x22 → bus_type 2 (SPI), bus 4; address 3; devtype 2 (LSM303D).
    d = AP.decode_device_id(131874)
    assert (d.bus_type_name, d.bus, d.address, d.devtype_name) == ("SPI", 4, 3, "LSM303D")
    # 197388 = 0x03030C: 0x0C → bus_type 4, bus 1; address 3; devtype 3.
    d = decode_device_id(197388)
    assert (d.bus_type, d.bus, d.address, d.devtype) == (4, 1, 3, 3)
    # 263178 = 0x04040A: 0x0A → bus_type 2, bus 1; address 4; devtype 4 (AK8963).
    d = AP.decode_device_id(263178)
    assert (d.bus_type, d.bus, d.address, d.devtype_name) == (2, 1, 4, "AK8963")


def test_compass_slots_inventory():
    p = {**vehicle_params(0), **vehicle_params(1), **vehicle_params(2),
         "COMPASS_DEV_ID": 97539, "COMPASS_DEV_ID2": 131874, "COMPASS_DEV_ID3": 0,
         "COMPASS_USE": 1, "COMPASS_USE2": 0, "COMPASS_EXTERNAL": 1, "COMPASS_EXTERN2": 0,
         "COMPASS_PRIO1_ID": 97539, "COMPASS_PRIO2_ID": 263178}
    slots = AP.compass_slots(p)
    assert [s.message for s in slots] == ["RAW_IMU", "SCALED_IMU2", "SCALED_IMU3"]
    assert [s.present for s in slots] == [True, True, False]
    assert [s.enabled for s in slots] == [True, False, False]
    assert slots[0].external is True and slots[1].external is False
    assert slots[0].device.bus_type_name == "DRONECAN" and slots[1].device.devtype_name == "LSM303D"
    assert not slots[0].notes and "reboot" in slots[1].notes[0]  # PRIO2_ID ≠ DEV_ID2: stale mapping


def test_decode_messages_units_and_instances():
    # int16 counts truncated toward zero: n + ½·sign(n) mG
    assert AP.decode(raw_imu(123, (2500, -1200, 4000))) == (0, pytest.approx([250.05, -120.05, 400.05]))
    idx, field = AP.decode(scaled_imu(3, 42, (1, 2, 3)))
    assert idx == 2 and np.allclose(field, [0.15, 0.25, 0.35])
    assert AP.decode(scaled_imu(1, 42, (1, 2, 3))) is None  # SCALED_IMU is not an ArduPilot compass stream
    assert AP.decode(raw_imu(5, (0, 0, 0))) is None  # no compass
    assert AP.message_time_us(scaled_imu(2, 42, (1, 2, 3))) == 42_000


def test_check_mirrors_firmware_limits():
    p = vehicle_params(0)
    assert AP.check({"COMPASS_OFS_X": -1850.0}, p, 0) and not AP.check({"COMPASS_OFS_X": -1700.0}, p, 0)
    assert AP.check({"COMPASS_OFS_X": -1700.0}, {**p, "COMPASS_OFFS_MAX": 1000}, 0)
    assert AP.check({"COMPASS_DIA_Y": 5.5}, p, 0) and AP.check({"COMPASS_ODI_Z": -1.0}, p, 0)


def test_param_types_and_heartbeat():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    assert AP.param_type("COMPASS_OFS2_X") == mavlink.MAV_PARAM_TYPE_REAL32
    assert AP.param_type("COMPASS_DEV_ID3") == mavlink.MAV_PARAM_TYPE_INT32
    assert AP.param_type("COMPASS_ORIENT") == mavlink.MAV_PARAM_TYPE_INT8
    assert AP.param_type("COMPASS_OFFS_MAX") == mavlink.MAV_PARAM_TYPE_INT16
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3)
    assert firmware_from_heartbeat(hb).name == "ardupilot"
    hb.autopilot = mavlink.MAV_AUTOPILOT_PX4
    assert firmware_from_heartbeat(hb).name == "px4"
    hb.autopilot = mavlink.MAV_AUTOPILOT_INVALID
    with pytest.raises(Exception, match="GCS"):
        firmware_from_heartbeat(hb)


def test_old_builds_add_the_motor_term_before_the_matrix():
    # Before COMPASS_SCALE existed, correct_field did: += OFS; += MOT·thr_or_curr; M·.
    p = vehicle_params(0, ofs=(10, 20, 30), dia=(1.1, 0.9, 1.0), mot=(5.0, -2.0, 1.0), motct=2)
    del p["COMPASS_SCALE"]
    raw_mg = np.array([100.0, -50.0, 300.0])
    M = np.diag([1.1, 0.9, 1.0])
    streamed_mg = M @ (raw_mg + [10, 20, 30] + 10.0 * np.array([5.0, -2.0, 1.0]))
    motor = MotorState(current_a=10.0)
    assert np.allclose(AP.apply(raw_mg / 10, p, 0, motor=motor) * 10, streamed_mg)
    assert np.allclose(AP.unapply(streamed_mg / 10, p, 0, motor=motor), raw_mg / 10)


def test_slot_description_for_the_pilot():
    p = {**vehicle_params(1), "COMPASS_DEV_ID2": 131874, "COMPASS_USE2": 1, "COMPASS_EXTERN2": 0}
    slots = AP.compass_slots(p)
    assert slots[1].describe() == ("compass 1 (SCALED_IMU2): LSM303D on SPI bus 4 address 0x03 (id 131874), "
                                   "internal, enabled, parameters set 1")
    assert slots[2].describe() == "compass 2 (SCALED_IMU3): not present"

"""MagDecoder: the calibration in force at each sample, followed through PARAM_VALUE changes."""

from __future__ import annotations

import numpy as np
from test_firmware_ardupilot import forward_mg, vehicle_params
from test_firmware_wire import over_the_wire, param_set, param_value, raw_imu, scaled_imu

from gcs_magcal.firmware import MagDecoder, get_firmware


def wire_field(raw_ut, params, index=0, mot_factor=0.0):
    return np.trunc(forward_mg(np.asarray(raw_ut) * 10, params, index, mot_factor))


def test_mid_stream_calibration_change_is_followed():
    fw = get_firmware("ardupilot")
    before = vehicle_params(0, ofs=(100, 200, 300), dia=(1.0, 1.1, 1.2), odi=(0.004, 0.005, 0.005))
    after = {**before, "COMPASS_OFS_X": -400.0, "COMPASS_OFS_Y": 50.0, "COMPASS_OFS_Z": 120.0}
    dec = MagDecoder(fw, before)
    rng = np.random.default_rng(7)
    truth = rng.normal(size=(40, 3)) * 30
    out = []
    for k, raw in enumerate(truth[:20]):
        out.append(dec.decode(raw_imu(k * 20_000, wire_field(raw, before))))
    # ArduPilot answers a write of one element with PARAM_VALUE for all three.
    for name in ("COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z"):
        assert dec.decode(param_value(name, after[name])) is None
    for k, raw in enumerate(truth[20:], start=20):
        out.append(dec.decode(raw_imu(k * 20_000, wire_field(raw, after))))
    assert all(s.calibration_known for s in out)
    got = np.array([s.raw_ut for s in out])
    assert np.abs(got - truth).max() < 0.1  # one int16 mG quantum
    # Un-applying the second half with the old calibration would be off by the OFS change.
    stale = fw.unapply(np.array([s.streamed_ut for s in out[20:]]), before, 0)
    assert np.abs(stale - truth[20:]).max() > 40
    assert [s.time_us for s in out[:2]] == [0, 20_000]


def test_parameters_outside_the_calibration_keep_the_un_apply_and_calibration_ones_change_it():
    # ArduPilot echoes STAT_RUNTIME & co. all through a flight: they must not void the cached
    # un-apply (a replay recomputed it for every stretch), while a COMPASS_* value still must
    fw = get_firmware("ardupilot")
    params = vehicle_params(0, ofs=(100, 200, 300))
    dec = MagDecoder(fw, params)
    kept = dec.affine_at(0, dec.motor)
    dec.decode(param_value("STAT_RUNTIME", 1234.0))
    assert dec.affine_at(0, dec.motor) is kept
    dec.decode(param_value("COMPASS_OFS_X", -400.0))
    moved = dec.affine_at(0, dec.motor)
    assert moved is not kept and abs((moved[1] - kept[1])[0]) > 40  # µT: the 500 mG change of OFS_X
    raw = np.array([10.0, 20.0, 30.0])
    s = dec.decode(raw_imu(1, wire_field(raw, {**params, "COMPASS_OFS_X": -400.0})))
    assert np.abs(s.raw_ut - raw).max() < 0.1


def test_samples_between_a_write_and_its_echo_are_flagged():
    fw = get_firmware("ardupilot")
    p = {**vehicle_params(0), **vehicle_params(1)}
    dec = MagDecoder(fw, p)
    assert dec.decode(scaled_imu(2, 10, (100, 200, 300))).calibration_known
    dec.decode(param_set("COMPASS_OFS2_X", 50.0))
    s = dec.decode(scaled_imu(2, 30, (150, 200, 300)))
    assert not s.calibration_known and "COMPASS_OFS2_X" in s.reason
    assert dec.decode(raw_imu(40, (100, 200, 300))).calibration_known  # another compass is unaffected
    dec.decode(param_value("COMPASS_OFS2_X", 50.0))
    s = dec.decode(scaled_imu(2, 50, (150, 200, 300)))
    assert s.calibration_known and np.allclose(s.raw_ut, [10.05, 20.05, 30.05])  # counts truncated: n + ½


def test_unknown_before_parameters_are_read():
    dec = MagDecoder(get_firmware("ardupilot"))
    s = dec.decode(raw_imu(1, (100, 0, 0)))
    assert not s.calibration_known and np.allclose(s.raw_ut, s.streamed_ut)


def test_current_compensation_needs_the_current():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    fw = get_firmware("ardupilot")
    p = vehicle_params(0, ofs=(10, 20, 30), mot=(4.0, -2.0, 1.0), motct=2)
    dec = MagDecoder(fw, p)
    raw = np.array([20.0, -10.0, 40.0])
    assert not dec.decode(raw_imu(1, wire_field(raw, p, mot_factor=15.0))).calibration_known
    sys_status = mavlink.MAVLink_sys_status_message(0, 0, 0, 500, 12000, 1500, 80, 0, 0, 0, 0, 0, 0)
    assert dec.decode(over_the_wire(sys_status)) is None
    s = dec.decode(raw_imu(2, wire_field(raw, p, mot_factor=15.0)))
    assert s.calibration_known and np.abs(s.raw_ut - raw).max() < 0.1
    sys_status.current_battery = 3000  # 30 A now: the cached un-apply must follow
    dec.decode(over_the_wire(sys_status))
    s = dec.decode(raw_imu(3, wire_field(raw, p, mot_factor=30.0)))
    assert np.abs(s.raw_ut - raw).max() < 0.1


def test_px4_samples_are_raw_and_known():
    fw = get_firmware("px4")
    dec = MagDecoder(fw, {})
    s = dec.decode(scaled_imu(1, 250, (2197, -1000, 4000)))
    assert s.calibration_known and s.instance == 0 and s.time_us == 250_000
    assert np.allclose(s.raw_ut, [219.75, -100.05, 400.05])  # n + ½·sign(n) mG
    import struct

    wire = struct.unpack("<f", struct.pack("<i", 197388))[0]
    dec.decode(param_value("CAL_MAG0_ID", wire, 6))
    assert dec.params["CAL_MAG0_ID"] == 197388.0

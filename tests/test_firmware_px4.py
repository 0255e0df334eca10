"""PX4 mapping: forward model written here from Magnetometer.hpp Correct (sensor frame, gauss)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from test_firmware_wire import scaled_imu

from gcs_magcal import Calibration
from gcs_magcal.firmware import SlotError, get_firmware

PX4 = get_firmware("px4")


def slot_params(k, dev, off=(0, 0, 0), scale=(1, 1, 1), odiag=(0, 0, 0), prio=50, rot=-1):
    p = {f"CAL_MAG{k}_ID": dev, f"CAL_MAG{k}_PRIO": prio, f"CAL_MAG{k}_ROT": rot}
    for axis, o, s, od in zip("XYZ", off, scale, odiag, strict=True):
        p[f"CAL_MAG{k}_{axis}OFF"] = float(o)
        p[f"CAL_MAG{k}_{axis}SCALE"] = float(s)
        p[f"CAL_MAG{k}_{axis}ODIAG"] = float(od)
    return p


def forward_gauss(raw_g, params, k):
    """PX4 Correct without R: S · (raw − off), S01 = XODIAG, S02 = YODIAG, S12 = ZODIAG."""
    g = lambda suffix: params[f"CAL_MAG{k}_{suffix}"]  # noqa: E731
    S = np.array([[g("XSCALE"), g("XODIAG"), g("YODIAG")],
                  [g("XODIAG"), g("YSCALE"), g("ZODIAG")],
                  [g("YODIAG"), g("ZODIAG"), g("ZSCALE")]])
    off = np.array([g("XOFF"), g("YOFF"), g("ZOFF")])
    return (np.asarray(raw_g, float) - off) @ S.T


def test_observed_xoff_xscale_case():
    # Observed on PX4 SITL: XOFF 0.1 G, XSCALE 1.2 → S·(raw − off) predicted 143.6 mG (144 seen);
    # the wrong order S·raw − off would give 163.6 mG.
    p = slot_params(0, 197388, off=(0.1, 0, 0), scale=(1.2, 1, 1))
    raw_x_mg = 143.6 / 1.2 + 100.0
    corrected_mg = PX4.correct([raw_x_mg / 10, 0.0, 0.0], p, 0)[0] * 10
    assert corrected_mg == pytest.approx(143.6)
    assert abs(corrected_mg - (1.2 * raw_x_mg - 100.0)) > 10


@pytest.mark.parametrize("index", [0, 1, 2])
def test_encode_forward_round_trip(index):
    rng = np.random.default_rng(20 + index)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    A = q @ np.diag(rng.uniform(0.8, 1.25, 3)) @ q.T
    cal = Calibration(rng.uniform(-40, 40, 3), A, 50.0)
    current = {}
    for k, dev in enumerate((197388, 197644, 197900)):
        current.update(slot_params(k, dev, off=(0.05 * k, -0.02, 0.1), scale=(1.1, 0.95, 1.0), odiag=(0.02, 0, -0.01)))
    raw_ut = rng.normal(size=(100, 3)) * 30
    # The stream is raw: un-apply is the identity whatever the current calibration.
    streamed = PX4.apply(raw_ut, current, index)
    assert np.array_equal(PX4.unapply(streamed, current, index), raw_ut)
    enc = PX4.encode(cal, current, index)
    assert set(enc) <= set(current) and all(name.startswith(f"CAL_MAG{index}_") for name in enc)
    new = {**current, **enc}
    assert np.allclose(forward_gauss(raw_ut / 100, new, index) * 100, cal.correct(raw_ut), atol=1e-4)
    assert np.allclose(PX4.correct(raw_ut, new, index), cal.correct(raw_ut), atol=1e-4)
    back = PX4.current_calibration(new, index)
    assert np.allclose(back.offset, cal.offset, atol=1e-4) and np.allclose(back.matrix, A, atol=1e-6)


def test_encode_units_signs_and_offdiagonal_names():
    A = np.array([[1.1, 0.01, 0.02], [0.01, 0.9, 0.03], [0.02, 0.03, 1.0]])
    enc = PX4.encode(Calibration(np.array([10.0, -20.0, 5.0]), A, 50.0), slot_params(0, 197388), 0)
    assert enc["CAL_MAG0_XOFF"] == pytest.approx(0.1) and enc["CAL_MAG0_YOFF"] == pytest.approx(-0.2)
    assert enc["CAL_MAG0_ZOFF"] == pytest.approx(0.05)  # µT / 100 = gauss, subtracted like b
    assert enc["CAL_MAG0_XSCALE"] == pytest.approx(1.1) and enc["CAL_MAG0_YSCALE"] == pytest.approx(0.9)
    assert enc["CAL_MAG0_XODIAG"] == pytest.approx(0.01)  # S01
    assert enc["CAL_MAG0_YODIAG"] == pytest.approx(0.02)  # S02
    assert enc["CAL_MAG0_ZODIAG"] == pytest.approx(0.03)  # S12
    assert "CAL_MAG0_ID" not in enc and "CAL_MAG0_ROT" not in enc and "CAL_MAG0_PRIO" not in enc


def test_slot_matched_by_device_id_not_stream_index():
    # CAL_MAG0 belongs to the second sensor (uORB instance 1), CAL_MAG1 to the first.
    p = {**slot_params(0, 197644, off=(0.3, 0, 0)), **slot_params(1, 197388, off=(-0.2, 0, 0), prio=75, rot=0)}
    ids = {0: 197388, 1: 197644}
    slots = PX4.compass_slots(p, device_ids=ids)
    assert [(s.stream_index, s.param_slot) for s in slots[:2]] == [(0, 1), (1, 0)]
    assert not slots[0].slot_assumed and slots[0].external is True and slots[0].priority == 75
    assert slots[0].device.bus_type_name == "SIMULATION" and slots[0].device.devtype_name == "MAGSIM"
    assert PX4.current_calibration(p, 0, device_ids=ids).offset[0] == pytest.approx(-20.0)
    enc = PX4.encode(Calibration(np.ones(3), np.eye(3), 50.0), p, 0, device_ids=ids)
    assert all(name.startswith("CAL_MAG1_") for name in enc)
    # A sensor whose id no slot holds runs uncalibrated on PX4, and there is nothing to write.
    ids_unknown = {0: 263178}
    assert np.allclose(PX4.current_calibration(p, 0, device_ids=ids_unknown).matrix, np.eye(3))
    with pytest.raises(SlotError):
        PX4.encode(Calibration.identity(), p, 0, device_ids=ids_unknown)


def test_without_device_ids_the_slot_is_assumed():
    p = slot_params(0, 197388)
    slots = PX4.compass_slots(p)
    assert slots[0].param_slot == 0 and slots[0].slot_assumed and slots[0].present
    assert not slots[1].present and not slots[1].enabled
    with pytest.raises(SlotError):
        PX4.encode(Calibration.identity(), p, 1)  # CAL_MAG1_ID unknown/0: no slot yet


def test_decode_scaled_imu_is_raw_in_ut():
    idx, field = PX4.decode(scaled_imu(2, 1500, (2197, -1000, 4000)))
    assert idx == 1 and np.allclose(field, [219.75, -100.05, 400.05])  # truncated counts: n + ½·sign(n) mG
    assert PX4.decode(scaled_imu(1, 1, (1, 2, 3)))[0] == 0
    assert PX4.message_time_us(scaled_imu(3, 1500, (1, 2, 3))) == 1_500_000


def test_int32_parameters_travel_bytewise():
    wire = struct.unpack("<f", struct.pack("<i", 197388))[0]
    assert PX4.param_from_wire(wire, 6) == 197388.0
    assert PX4.param_to_wire(197388, 6) == wire
    assert PX4.param_from_wire(0.25, 9) == 0.25
    assert PX4.param_type("CAL_MAG2_ID") == 6 and PX4.param_type("CAL_MAG3_ZODIAG") == 9
    assert get_firmware("ardupilot").param_from_wire(97539.0, 6) == 97539.0  # C cast


def test_check_and_notes():
    p = slot_params(0, 197388, off=(0.1, 0, 0))
    assert PX4.check({"CAL_MAG0_XSCALE": 3.5}, p, 0)
    assert PX4.check({"CAL_MAG0_XODIAG": 1.5}, p, 0)  # not positive definite
    assert not PX4.check({"CAL_MAG0_XSCALE": 1.2}, p, 0)
    notes = PX4.notes({"CAL_MAG0_XOFF": 0.104}, p, 0)
    assert len(notes) == 1 and "reboot" in notes[0]
    assert not PX4.notes({"CAL_MAG0_XOFF": 0.2}, p, 0)
    two = {**p, **slot_params(1, 197644)}
    assert any("assumed" in n for n in PX4.notes({"CAL_MAG0_XOFF": 0.2}, two, 0))
    assert not PX4.notes({"CAL_MAG0_XOFF": 0.2}, two, 0, device_ids={0: 197388})


def test_device_ids_learned_from_mag_cal_report():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    from test_firmware_wire import over_the_wire

    from gcs_magcal.firmware import MagDecoder

    p = {**slot_params(0, 197644, off=(0.3, 0.01, 0), scale=(1.1, 1, 1)),
         **slot_params(1, 197388, off=(-0.2, 0, 0.05), odiag=(0.01, 0, 0))}
    dec = MagDecoder(PX4, p)
    # uORB instance 0 reports the values held in CAL_MAG1, instance 1 those of CAL_MAG0.
    for compass_id, (ofs, diag, odiag) in enumerate((((-0.2, 0, 0.05), (1, 1, 1), (0.01, 0, 0)),
                                                     ((0.3, 0.01, 0), (1.1, 1, 1), (0, 0, 0)))):
        rep = mavlink.MAVLink_mag_cal_report_message(compass_id, 0, 4, 1, 0.0, *ofs, *diag, *odiag)
        assert dec.decode(over_the_wire(rep)) is None
    assert dec.device_ids == {0: 197388, 1: 197644}
    assert [s.param_slot for s in PX4.compass_slots(p, dec.device_ids)][:2] == [1, 0]
    assert PX4.names(p, 0, dec.device_ids)["offset"][0] == "CAL_MAG1_XOFF"


def _sphere(rng, n=300, strength=50.0):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True) * strength


def test_match_slots_by_which_calibration_makes_a_sphere():
    rng = np.random.default_rng(5)
    cal_a = Calibration(np.array([30.0, -12.0, 8.0]), np.diag([1.05, 0.97, 1.0]), 50.0)  # sensor 197388
    cal_b = Calibration(np.array([-5.0, 22.0, -40.0]), np.eye(3), 50.0)  # sensor 197644
    p = {**slot_params(0, 197644), **slot_params(1, 197388)}
    p.update(PX4.encode(cal_b, p, 0))  # slot 0 holds sensor B's calibration (assumed mapping: stream 0 → slot 0)
    p.update(PX4.encode(cal_a, p, 1))  # slot 1 holds sensor A's
    raw = {0: cal_a.uncorrect(_sphere(rng)) + rng.normal(size=(300, 3)) * 0.3,  # stream 0 is sensor A
           1: cal_b.uncorrect(_sphere(rng)) + rng.normal(size=(300, 3)) * 0.3}
    ids = PX4.match_slots(raw, p)
    assert ids == {0: 197388, 1: 197644}
    bound = PX4.with_device_ids(ids)
    assert [s.param_slot for s in bound.compass_slots(p)][:2] == [1, 0]
    assert not bound.compass_slots(p)[0].slot_assumed and PX4.compass_slots(p)[0].slot_assumed  # shared one untouched
    enc = bound.encode(Calibration.identity(), p, 0)
    assert all(name.startswith("CAL_MAG1_") for name in enc)
    assert np.allclose(bound.current_calibration(p, 0).offset, cal_a.offset, atol=1e-4)
    # Two slots still at the default calibration tell nothing: no guess.
    blank = {**slot_params(0, 197644), **slot_params(1, 197388)}
    assert PX4.match_slots(raw, blank) == {}

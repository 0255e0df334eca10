"""Every firmware generation through the mapping: a calibration parameter missing from a
*complete* parameter list is absent from that firmware and takes its identity default; missing
from an incomplete list it stays unknown. Encoding writes only what the vehicle has.

The parameter lists are written here from the firmware histories (docs/firmware-parameters.md),
independently of the profiles: ArduPilot before soft iron (3.2: offsets only), before
COMPASS_SCALE (3.6), before COMPASS_PRIOn_ID (4.0), before per-compass device ids (one
COMPASS_DEV_ID, or none); PX4 1.10 (no CAL_MAGn_xODIAG, no CAL_MAGn_PRIO) and 1.14 / 1.16.
"""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_firmware_wire import over_the_wire, param_value, raw_imu, scaled_imu

from gcs_magcal import Calibration
from gcs_magcal.firmware import (
    CalibrationUnknownError,
    FirmwareError,
    MagDecoder,
    firmware_from_heartbeat,
    get_firmware,
)
from gcs_magcal.upload.plan import make_plan

AP = get_firmware("ardupilot")
PX4 = get_firmware("px4")
AX = "XYZ"
AP_SFX = ("", "2", "3")


def ap_params(generation: str, n_sets: int = 3) -> dict[str, float]:
    """The compass parameters of an ArduPilot generation (plus a few others), default values."""
    p: dict[str, float] = {"SYSID_THISMAV": 1, "AHRS_ORIENTATION": 0, "COMPASS_MOTCT": 0, "COMPASS_LEARN": 0,
                           "COMPASS_DEC": 0.0, "COMPASS_AUTODEC": 1, "COMPASS_EXTERNAL": 1}
    for k in range(n_sets):
        sfx = AP_SFX[k]
        p |= {f"COMPASS_OFS{sfx}_{a}": 0.0 for a in AX} | {f"COMPASS_MOT{sfx}_{a}": 0.0 for a in AX}
        p |= {f"COMPASS_ORIENT{sfx}": 0, f"COMPASS_USE{sfx}": 1}
        if k:
            p[f"COMPASS_EXTERN{sfx}"] = 0
        if generation != "3.0-none" and (generation != "3.0-devid" or k == 0):
            p[f"COMPASS_DEV_ID{sfx}"] = 97539 + 256 * k
        if generation in ("3.6", "4.0", "4.5"):
            p |= {f"COMPASS_DIA{sfx}_{a}": 1.0 for a in AX} | {f"COMPASS_ODI{sfx}_{a}": 0.0 for a in AX}
        if generation in ("4.0", "4.5"):
            p[f"COMPASS_SCALE{sfx}"] = 0.0
        if generation == "4.5":
            p[f"COMPASS_PRIO{k + 1}_ID"] = 97539 + 256 * k
    if generation in ("3.6", "4.0", "4.5"):
        p |= {"COMPASS_CAL_FIT": 16.0, "COMPASS_OFFS_MAX": 1800}
    return p


def px4_params(generation: str) -> dict[str, float]:
    """The magnetometer calibration parameters of a PX4 generation; two sensors in slots 0/1."""
    p: dict[str, float] = {"SYS_AUTOSTART": 4001, "CAL_MAG_SIDES": 63, "CAL_MAG_COMP_TYP": 0}
    if generation == "1.10":
        p["CAL_MAG_PRIME"] = 396825
    for k, dev in enumerate((396825, 396809)):
        c = f"CAL_MAG{k}_"
        p |= {c + "ID": dev, c + "ROT": -1}
        p |= {c + f"{a}OFF": 0.0 for a in AX} | {c + f"{a}SCALE": 1.0 for a in AX}
        p |= {c + f"{a}COMP": 0.0 for a in AX}
        if generation != "1.10":
            p |= {c + f"{a}ODIAG": 0.0 for a in AX} | {c + "PRIO": 50}
    for k in (2, 3):  # unused slots: only ID and ROT are listed
        p |= {f"CAL_MAG{k}_ID": 0, f"CAL_MAG{k}_ROT": -1}
    return p


AP_GENERATIONS = {  # generation → (parameter sets, model the vehicle can hold)
    "3.0-none": (1, "offset"), "3.0-devid": (3, "offset"), "3.2": (3, "offset"),
    "3.6": (3, "full"), "4.0": (3, "full"), "4.5": (3, "full"),
}
PX4_GENERATIONS = {"1.10": "diagonal", "1.14": "full", "1.16": "full"}


def calibration_for(capacity: str, rng: np.random.Generator) -> Calibration:
    """A calibration of the size the firmware can hold (µT): offset only carries a uniform scale."""
    offset = rng.uniform(-40.0, 40.0, 3)
    if capacity == "offset":
        return Calibration(offset, 1.04 * np.eye(3), 50.0)
    if capacity == "diagonal":
        return Calibration(offset, np.diag(rng.uniform(0.9, 1.1, 3)), 50.0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return Calibration(offset, q @ np.diag(rng.uniform(0.85, 1.15, 3)) @ q.T, 50.0)


# ---------------------------------------------------------------------------------------------
# ArduPilot


@pytest.mark.parametrize("generation", list(AP_GENERATIONS))
def test_ardupilot_generation_capacity_and_presence(generation):
    n_sets, capacity = AP_GENERATIONS[generation]
    p = ap_params(generation, n_sets)
    fw = AP.for_vehicle(p, complete=True)
    slots = fw.compass_slots(p)
    assert [s.present for s in slots] == [k < n_sets for k in range(3)]
    for k in range(n_sets):
        assert fw.model_capacity(p, k) == capacity
        note = fw.capacity_note(p, k)
        assert (note is None) == (capacity == "full")
        if note is not None:
            assert "offsets only" in note and f"COMPASS_DIA{AP_SFX[k]}_X" in note and len(note) <= 78


@pytest.mark.parametrize("generation", ["3.0-none", "3.0-devid", "3.2"])
def test_ardupilot_without_soft_iron_unapplies_offsets_only_and_is_unknown_unbound(generation):
    """Sign and units: OFS is *added* in mG, so raw = streamed − OFS/10 µT (a flip gives 40)."""
    n_sets, _ = AP_GENERATIONS[generation]
    p = ap_params(generation, n_sets) | {"COMPASS_OFS_X": 100.0, "COMPASS_OFS_Y": -50.0}
    fw = AP.for_vehicle(p, complete=True)
    raw = fw.unapply(np.array([30.0, 0.0, -20.0]), p, 0)
    assert np.allclose(raw, [20.0, 5.0, -20.0])
    current = fw.current_calibration(p, 0)
    assert np.allclose(current.offset, [-10.0, 5.0, 0.0]) and np.allclose(current.matrix, np.eye(3))
    with pytest.raises(CalibrationUnknownError, match="COMPASS_DIA_X"):  # not complete: unknown, as before
        AP.unapply(np.array([30.0, 0.0, -20.0]), p, 0)
    with pytest.raises(CalibrationUnknownError):
        AP.for_vehicle(p, complete=False).current_calibration(p, 0)


@pytest.mark.parametrize("generation", list(AP_GENERATIONS))
def test_ardupilot_encode_round_trip_writes_only_what_the_vehicle_has(generation):
    n_sets, capacity = AP_GENERATIONS[generation]
    p = ap_params(generation, n_sets)
    fw = AP.for_vehicle(p, complete=True)
    rng = np.random.default_rng(7)
    raw = rng.normal(size=(50, 3)) * 40.0
    for k in range(n_sets):
        cal = calibration_for(capacity, rng)
        encoded = fw.encode(cal, p, k)
        assert set(encoded) <= set(p), set(encoded) - set(p)
        assert any(n.startswith(f"COMPASS_OFS{AP_SFX[k]}_") for n in encoded)
        merged = p | encoded
        # the offset as the firmware will hold it: b = −OFS/10 (µT)
        assert np.allclose(fw.current_calibration(merged, k).offset, cal.offset, atol=1e-4)
        corrected = fw.correct(raw, merged, k)
        ratio = np.linalg.norm(corrected, axis=1) / np.linalg.norm(cal.correct(raw), axis=1)
        assert np.allclose(corrected / ratio[:, None], cal.correct(raw), atol=1e-3)  # same up to a scale
        assert np.allclose(ratio, ratio[0], rtol=1e-6)
        assert np.allclose(fw.unapply(fw.apply(raw, merged, k), merged, k), raw, atol=1e-4)


def test_ardupilot_offset_only_firmware_refuses_a_matrix():
    p = ap_params("3.2")
    fw = AP.for_vehicle(p, complete=True)
    with pytest.raises(FirmwareError, match="offsets only"):
        fw.encode(calibration_for("full", np.random.default_rng(1)), p, 0)


def test_ardupilot_before_scale_adds_the_motor_term_before_the_matrix():
    """3.6 (no COMPASS_SCALE): streamed = M·(raw + OFS + MOT·thr), known from the list itself."""
    p = ap_params("3.6") | {"COMPASS_MOTCT": 1, "COMPASS_MOT_X": 100.0, "COMPASS_DIA_X": 2.0}
    fw = AP.for_vehicle(p, complete=True)
    from gcs_magcal.firmware import MotorState

    out = fw.apply(np.zeros(3), p, 0, motor=MotorState(throttle=0.5, armed=True))
    assert np.allclose(out, [10.0, 0.0, 0.0])  # 2 · (0 + 0 + 50 mG) = 100 mG; after M it would be 5 µT


def test_ardupilot_a_vehicle_without_device_ids_has_the_parameter_sets_it_lists():
    p = ap_params("3.0-none", 1)
    slots = AP.for_vehicle(p, complete=True).compass_slots(p)
    assert slots[0].present and slots[0].device_id == 0 and not slots[1].present
    assert not AP.compass_slots(p)[0].present  # unbound: nothing says the set exists


@pytest.mark.parametrize("mav_type", [mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_FIXED_WING,
                                      mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_TYPE_SUBMARINE])
def test_copter_plane_rover_sub_share_the_compass_mapping(mav_type):
    hb = over_the_wire(mavlink.MAVLink_heartbeat_message(mav_type, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3, 3))
    fw = firmware_from_heartbeat(hb)
    assert fw.name == "ardupilot" and fw.mag_messages == AP.mag_messages


def test_decoder_takes_the_identity_only_for_parameters_the_vehicle_lacks():
    """Replay order: samples before the COMPASS_OFS values arrive stay unknown (the vehicle has
    them); afterwards DIA/ODI/SCALE, which it does not have, take the identity."""
    p = ap_params("3.2") | {"COMPASS_OFS_X": 100.0}
    dec = MagDecoder(AP.for_vehicle(p, complete=True), {})
    assert not dec.decode(raw_imu(1000, (300, 0, 0))).calibration_known
    for name in ("COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z"):
        dec.decode(param_value(name, p[name]))
    waiting = dec.decode(raw_imu(1500, (300, 0, 0)))  # listed, not read yet: unknown, not 0
    assert not waiting.calibration_known and "COMPASS_MOTCT" in waiting.reason
    dec.decode(param_value("COMPASS_MOTCT", 0, mavlink.MAV_PARAM_TYPE_INT8))
    s = dec.decode(raw_imu(2000, (300, 0, 0)))
    assert s.calibration_known and np.allclose(s.raw_ut, [20.05, 0.0, 0.0])  # count 300 → 300.5 mG (truncated)
    unbound = MagDecoder(AP, dict(p))
    assert not unbound.decode(raw_imu(3000, (300, 0, 0))).calibration_known


def test_a_listed_scale_not_yet_read_is_unknown_not_unset():
    """A download sends COMPASS_SCALE after the offsets: in between, s is not known to be 1."""
    p = ap_params("4.5") | {"COMPASS_SCALE": 1.02}
    fw = AP.for_vehicle(p, complete=True)
    with pytest.raises(CalibrationUnknownError, match="COMPASS_SCALE"):
        fw.unapply(np.ones(3), {k: v for k, v in p.items() if k != "COMPASS_SCALE"}, 0)
    assert np.allclose(fw.unapply(np.full(3, 1.02), p, 0), np.ones(3))  # raw = streamed / s


def test_plan_never_writes_a_parameter_the_vehicle_lacks():
    p = ap_params("3.2")
    fw = AP.for_vehicle(p, complete=True)
    cals = {k: calibration_for("offset", np.random.default_rng(k)) for k in range(3)}
    plan = make_plan(fw, p, cals)
    assert plan.names and set(plan.names) <= set(p)
    assert not [n for n in plan.names if "DIA" in n or "ODI" in n or "SCALE" in n]
    thin = {k: v for k, v in p.items() if k != "COMPASS_OFS_Z"}  # a list without one offset
    with pytest.raises(FirmwareError, match="COMPASS_OFS_Z"):
        make_plan(AP.for_vehicle(thin, complete=True), thin, {0: cals[0]})


# ---------------------------------------------------------------------------------------------
# PX4


@pytest.mark.parametrize("generation", list(PX4_GENERATIONS))
def test_px4_generation_capacity_slots_and_encoding(generation):
    capacity = PX4_GENERATIONS[generation]
    p = px4_params(generation)
    fw = PX4.for_vehicle(p, complete=True)
    slots = fw.compass_slots(p)
    assert [s.present and s.enabled for s in slots] == [True, True, False]  # no PRIO: enabled
    assert slots[1].label() == "compass 1 (CAL_MAG1, id 396809)"
    rng = np.random.default_rng(3)
    raw = rng.normal(size=(40, 3)) * 40.0
    for k in range(2):
        assert fw.model_capacity(p, k) == capacity
        assert np.allclose(fw.current_calibration(p, k).matrix, np.eye(3))
        cal = calibration_for(capacity, rng)
        encoded = fw.encode(cal, p, k)
        assert set(encoded) <= set(p), set(encoded) - set(p)
        merged = p | encoded
        assert np.allclose(fw.correct(raw, merged, k), cal.correct(raw), atol=1e-4)


def test_px4_1_10_signs_units_and_no_offdiagonals():
    """OFF = b / 100 G (subtracted), SCALE = A's diagonal; a flip or a ×10 would show."""
    p = px4_params("1.10")
    fw = PX4.for_vehicle(p, complete=True)
    cal = Calibration(np.array([20.0, -10.0, 5.0]), np.diag([1.1, 0.9, 1.0]), 50.0)
    encoded = fw.encode(cal, p, 0)
    assert encoded == pytest.approx({"CAL_MAG0_XSCALE": 1.1, "CAL_MAG0_YSCALE": 0.9, "CAL_MAG0_ZSCALE": 1.0,
                                     "CAL_MAG0_XOFF": 0.2, "CAL_MAG0_YOFF": -0.1, "CAL_MAG0_ZOFF": 0.05})
    assert "ODIAG" in fw.capacity_note(p, 0) and len(fw.capacity_note(p, 0)) <= 78
    with pytest.raises(FirmwareError, match="off-diagonal"):
        fw.encode(calibration_for("full", np.random.default_rng(2)), p, 0)
    with pytest.raises(CalibrationUnknownError, match="CAL_MAG0_XODIAG"):
        PX4.current_calibration(p, 0)  # not complete: unknown, as before
    streamed = MagDecoder(fw, p).decode(scaled_imu(1, 100, (216, 12, 429)))
    assert streamed.calibration_known and np.allclose(streamed.raw_ut, [21.65, 1.25, 42.95])  # n + ½ mG


def test_px4_1_10_plan_and_match_slots_use_the_identity_for_missing_offdiagonals():
    p = px4_params("1.10") | {"CAL_MAG0_XOFF": 0.3, "CAL_MAG1_XOFF": -0.3}
    fw = PX4.for_vehicle(p, complete=True)
    rng = np.random.default_rng(5)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    raw = {0: 50.0 * d + [-30.0, 0, 0], 1: 50.0 * d + [30.0, 0, 0]}  # stream 0 is CAL_MAG1's sensor
    assert fw.match_slots(raw, p) == {0: 396809, 1: 396825}
    plan = make_plan(fw, p, {0: calibration_for("diagonal", rng)})
    assert plan.names and not [n for n in plan.names if "ODIAG" in n] and set(plan.names) <= set(p)


def test_the_gate_refuses_a_matrix_an_offsets_only_firmware_cannot_hold():
    """The session fits the model the vehicle can hold; a full fit reaching the gate anyway is
    refused in words (it would be stored without its matrix), even with force."""
    from gcs_magcal.checks.gate import evaluate
    from gcs_magcal.fit import fit

    rng = np.random.default_rng(4)
    d = rng.normal(size=(600, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    raw = (50.0 * d) @ np.linalg.inv(np.diag([1.1, 0.95, 1.0])).T + [10.0, -5.0, 3.0]
    p = ap_params("3.2")
    fw = AP.for_vehicle(p, complete=True)
    for force in (False, True):
        decision = evaluate(fit(raw, model="full"), raw, firmware=fw, params=p, stream_index=0,
                            coverage_fraction=1.0, force=force)
        text = " ".join(decision.reasons + decision.warnings)
        assert "holds offsets only" in text
    offsets = fit(raw, model="offset")
    assert not [r for r in evaluate(offsets, raw, firmware=fw, params=p, stream_index=0,
                                    coverage_fraction=1.0).reasons if "stored" in r]

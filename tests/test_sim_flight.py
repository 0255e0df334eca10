"""The simulated vehicle's "flight" motion (issue 12): a quadcopter flight with current that follows
thrust, and compass interference proportional to current that COMPASS_MOT / CAL_MAGn_xCOMP cancel."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink import mavutil
from sim_support import collect, connected, set_interval

from gcs_magcal.cli import main
from gcs_magcal.sim import SimVehicle
from gcs_magcal.sim.frames import quat_to_dcm, quat_to_euler
from gcs_magcal.sim.motion import Flight
from gcs_magcal.sim.truth import generate_truth

M = mavutil.mavlink


def test_the_flight_plan_takes_off_flies_a_box_banks_both_ways_climbs_and_lands():
    f = Flight()
    alt = -f.position_ned_m[:, 2]
    assert alt[0] == 0.0 and abs(alt[-1]) < 0.05 and 66.0 < alt.max() < 68.0
    assert not f.armed[0] and f.armed.any() and not f.armed[-1]
    north, east = f.position_ned_m[:, 0], f.position_ned_m[:, 1]
    assert north.max() == pytest.approx(100.0, abs=2.0) and east.max() == pytest.approx(100.0, abs=2.0)
    speed = np.hypot(f.velocity_ned_m_s[:, 0], f.velocity_ned_m_s[:, 1])
    assert speed.max() == pytest.approx(12.0, abs=0.2)
    rolls = np.degrees([quat_to_euler(q)[0] for q in f.q])
    assert rolls.max() > 8.0 and rolls.min() < -8.0  # the figure eight banks right, then left
    yaws = {round(math.degrees(quat_to_euler(q)[2])) % 360 for q in f.q}
    assert {0, 90, 180, 270} <= yaws
    flying = f.armed & (alt > 1.0)
    # current follows thrust: more in the climb, less in the descent, none of it disarmed but the avionics
    assert f.current_a[~f.armed].max() == pytest.approx(0.5)
    climb, descent = f.velocity_ned_m_s[:, 2] < -7.0, f.velocity_ned_m_s[:, 2] > 4.5
    assert f.current_a[climb].mean() > f.current_a[flying].mean() > f.current_a[descent].mean() + 5.0
    assert np.corrcoef(f.throttle[flying], f.current_a[flying])[0, 1] > 0.95


def _streamed_error_mg(vehicle: SimVehicle, times: np.ndarray) -> np.ndarray:
    """|RAW_IMU field − true body field| (mG) over the flight, as the firmware streams it."""
    errors = []
    mag = vehicle.compasses.by_priority[0]
    d_body, _ = mag._frame("body")
    # the ideal symmetric calibration leaves the residual rotation U = A · D (non-orthogonality)
    u = mag.calibration("body", float(np.linalg.norm(vehicle.field_ned_ut))).matrix @ d_body
    for t in times:
        vehicle._advance_motion(float(t))
        s = vehicle._state(float(t))
        msg = vehicle._build(M.MAVLINK_MSG_ID_RAW_IMU, s)
        truth_body_mg = u @ quat_to_dcm(vehicle._q).T @ vehicle.field_ned_ut * 10.0
        errors.append(np.linalg.norm(np.array([msg.xmag, msg.ymag, msg.zmag]) - truth_body_mg))
    return np.array(errors)


def test_ardupilot_compass_mot_with_motct_2_cancels_the_interference_the_truth_gives():
    truth = generate_truth("ardupilot", 2, motor_interference=True)
    vehicle = SimVehicle("ardupilot", truth=truth, motion="flight", mag_noise_mg=0.0)
    ideal = vehicle.truth["compasses"][0]["ideal_params"]
    for name, value in ideal.items():
        if name in vehicle.store:
            vehicle.store.store(name, value)
    times = np.arange(10.0, 170.0, 2.0)
    without = _streamed_error_mg(vehicle, times)  # MOTCT 0: the interference stays in
    vehicle.store.store("COMPASS_MOTCT", 2)
    with_mot = _streamed_error_mg(vehicle, times)
    k = np.linalg.norm(vehicle.truth["compasses"][0]["motor_mg_per_a"])
    assert without.max() > 20.0 * k  # tens of amps times k mG/A
    assert with_mot.max() < 2.0  # int16 truncation, nothing else
    vehicle.store.store("COMPASS_MOT_X", -ideal["COMPASS_MOT_X"])  # a sign flip shows
    assert _streamed_error_mg(vehicle, times).max() > 10.0 * abs(ideal["COMPASS_MOT_X"])


def test_px4_cal_mag_comp_with_comp_typ_2_cancels_the_interference_on_highres_imu():
    truth = generate_truth("px4", 2, motor_interference=True)
    vehicle = SimVehicle("px4", truth=truth, motion="flight", mag_noise_mg=0.0)
    for spec in vehicle.truth["compasses"]:
        for name, value in spec["ideal_params"].items():
            vehicle.store.store(name, value)
    vehicle.store.store("CAL_MAG_COMP_TYP", 2)
    vehicle.compasses.boot()
    primary = vehicle.compasses.primary()
    spec = next(c for c in vehicle.truth["compasses"] if c["instance"] == primary)
    assert np.linalg.norm(spec["motor_mg_per_a"]) > 0.5
    for t in np.arange(20.0, 160.0, 10.0):
        vehicle._advance_motion(float(t))
        msg = vehicle._build(M.MAVLINK_MSG_ID_HIGHRES_IMU, vehicle._state(float(t)))
        body_g = quat_to_dcm(vehicle._q).T @ vehicle.field_ned_ut / 100.0
        # the ideal PX4 calibration maps onto a sphere of the true strength, up to the residual rotation
        got = np.array([msg.xmag, msg.ymag, msg.zmag])
        assert np.linalg.norm(got) == pytest.approx(np.linalg.norm(body_g), abs=0.002)


def test_flight_telemetry_over_a_link_armed_moving_with_current():
    with connected("ardupilot", motion="flight", speed=25.0) as (vehicle, conn):
        for msg_id, rate in ((M.MAVLINK_MSG_ID_SYS_STATUS, 2.0), (M.MAVLINK_MSG_ID_BATTERY_STATUS, 2.0),
                             (M.MAVLINK_MSG_ID_VFR_HUD, 2.0), (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2.0)):
            assert set_interval(conn, msg_id, rate) == M.MAV_RESULT_ACCEPTED
        msgs = collect(conn, ["SYS_STATUS", "BATTERY_STATUS", "VFR_HUD", "GLOBAL_POSITION_INT", "HEARTBEAT"], 5.0)
        assert "motor_mg_per_a" in vehicle.truth["compasses"][0]  # a generated flight truth has interference
    kinds = {m.get_type(): [x for x in msgs if x.get_type() == m.get_type()] for m in msgs}
    currents = [m.current_battery / 100.0 for m in kinds["SYS_STATUS"]]
    assert min(currents) == pytest.approx(0.5) and max(currents) > 25.0
    assert max(m.current_battery for m in kinds["BATTERY_STATUS"]) > 2500
    assert max(m.throttle for m in kinds["VFR_HUD"]) >= 40 and max(m.groundspeed for m in kinds["VFR_HUD"]) > 5.0
    assert max(m.relative_alt for m in kinds["GLOBAL_POSITION_INT"]) > 19_000  # mm
    assert len({m.lat for m in kinds["GLOBAL_POSITION_INT"]}) > 3
    assert any(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED for m in kinds["HEARTBEAT"])


def test_sim_command_writes_a_flight_truth_with_motor_interference(tmp_path):
    path = tmp_path / "truth.json"
    assert main(["sim", "--motion", "flight", "--truth", str(path), "--listen", "tcp:127.0.0.1:0",
                 "--duration", "0.2", "--speed", "4"]) == 0
    truth = path.read_text()
    assert '"motor_mg_per_a"' in truth and '"COMPASS_MOT_X"' in truth

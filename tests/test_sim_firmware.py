"""Streams and the firmware correction, checked against the reference formulas worked by hand.

ArduPilot (ardupilot.md §2.1): corrected = M · (s · (raw_body + OFS)), M symmetric from
DIA/ODI, s = COMPASS_SCALE only inside [1/1.5, 1.5], int16 mG (truncated) on RAW_IMU.
PX4 (px4-gcs-peers.md §2.1, §8): SCALED_IMU is raw; corrected = R · S · (raw − OFF), gauss.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav
from sim_support import STILL_BODY_FIELD_NED_UT, collect, connected, int32_bytewise, param_set, recv, set_interval

from gcs_magcal.sim.truth import generate_truth

# One ideal compass; level, yaw 30°, it reads (200, 0, 450) mG in body axes.
AP_TRUTH = {"autopilot": "ardupilot", "field_ned_ut": STILL_BODY_FIELD_NED_UT,
            "compasses": [{"device_id": 658953, "external": True}]}
# Boot values, so PX4's small-change thresholds (a 0.008 off-diagonal step is below 0.01) don't apply.
PX4_CAL = {"CAL_MAG0_XOFF": 0.1, "CAL_MAG0_YOFF": 0.2, "CAL_MAG0_ZOFF": 0.3,
           "CAL_MAG0_XSCALE": 1.0, "CAL_MAG0_YSCALE": 1.1, "CAL_MAG0_ZSCALE": 1.2,
           "CAL_MAG0_XODIAG": 0.004, "CAL_MAG0_YODIAG": 0.005, "CAL_MAG0_ZODIAG": 0.005}
PX4_TRUTH = {"autopilot": "px4", "field_ned_ut": STILL_BODY_FIELD_NED_UT,
             "compasses": [{"device_id": 658953, "external": True, "orientation": 0, "current_params": PX4_CAL}]}


def _set_all(conn, values: dict[str, float], ptype: int = mav.MAV_PARAM_TYPE_REAL32) -> None:
    for name, value in values.items():
        param_set(conn, name, value, ptype)
        assert recv(conn, "PARAM_VALUE", cond=lambda m, n=name: m.param_id == n) is not None


def _latest(conn, kind: str, wall_s: float = 0.4):
    msgs = collect(conn, kind, wall_s)
    assert msgs, f"no {kind}"
    return msgs[-1]


def test_streams_are_off_until_requested_and_run_at_the_asked_rate_in_sim_time():
    with connected("ardupilot", speed=4.0) as (_, conn):
        assert collect(conn, ["RAW_IMU", "SCALED_IMU2", "ATTITUDE"], 0.5) == []
        assert set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 20.0) == mav.MAV_RESULT_ACCEPTED
        msgs = collect(conn, "RAW_IMU", 1.5)
        span_s = (msgs[-1].time_usec - msgs[0].time_usec) / 1e6
        assert span_s > 3.0  # sim time runs 4× wall time
        assert abs((len(msgs) - 1) / span_s - 20.0) < 1.0
        assert set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 0) == mav.MAV_RESULT_ACCEPTED
        collect(conn, "RAW_IMU", 0.2)
        assert collect(conn, "RAW_IMU", 0.5) == []


def test_request_data_stream_raw_sensors_and_attitude_streams():
    with connected("ardupilot", speed=4.0) as (_, conn):
        conn.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_RAW_SENSORS, 10, 1)
        conn.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_EXTRA1, 5, 1)
        kinds = {m.get_type() for m in collect(conn, ["RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE"], 1.0)}
        assert kinds == {"RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE"}
        for msg_id in (mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                       mav.MAVLINK_MSG_ID_GPS_RAW_INT, mav.MAVLINK_MSG_ID_SYS_STATUS):
            assert set_interval(conn, msg_id, 5.0) == mav.MAV_RESULT_ACCEPTED
        got = {m.get_type(): m for m in collect(conn, ["ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT",
                                                        "GPS_RAW_INT", "SYS_STATUS"], 1.0)}
        assert set(got) == {"ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYS_STATUS"}
        assert abs(got["GLOBAL_POSITION_INT"].lat / 1e7 - 47.397742) < 1e-6
        q = np.array([got["ATTITUDE_QUATERNION"].q1, got["ATTITUDE_QUATERNION"].q2,
                      got["ATTITUDE_QUATERNION"].q3, got["ATTITUDE_QUATERNION"].q4])
        assert abs(np.linalg.norm(q) - 1.0) < 1e-5 and abs(q[3] - np.sin(np.radians(15.0))) < 1e-4  # yaw 30°


def test_autopilot_version_advertises_bytewise_params_on_px4_only():
    for autopilot, bytewise in (("px4", True), ("ardupilot", False)):
        with connected(autopilot) as (_, conn):
            conn.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                       mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            version = recv(conn, "AUTOPILOT_VERSION")
            has = bool(version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
            assert has == bytewise and version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def test_ardupilot_raw_imu_is_corrected_by_compass_params_worked_by_hand():
    with connected("ardupilot", truth=AP_TRUTH, speed=4.0) as (_, conn):
        assert set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 20.0) == mav.MAV_RESULT_ACCEPTED
        m = _latest(conn, "RAW_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (200, 0, 450)  # no calibration: the raw body field
        assert set_interval(conn, mav.MAVLINK_MSG_ID_SCALED_IMU, 5.0) == mav.MAV_RESULT_ACCEPTED
        m = _latest(conn, "SCALED_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (200, 0, 450)  # send_scaled_imu(0): the first compass again
        set_interval(conn, mav.MAVLINK_MSG_ID_SCALED_IMU, 0)
        _set_all(conn, {"COMPASS_OFS_X": 100, "COMPASS_OFS_Y": 200, "COMPASS_OFS_Z": 300,
                        "COMPASS_DIA_X": 1.0, "COMPASS_DIA_Y": 1.1, "COMPASS_DIA_Z": 1.2,
                        "COMPASS_ODI_X": 0.004, "COMPASS_ODI_Y": 0.005, "COMPASS_ODI_Z": 0.005})
        # raw + OFS = (300, 200, 750)
        # x = 1.0·300   + 0.004·200 + 0.005·750 = 300 + 0.8 + 3.75   = 304.55 → 304
        # y = 0.004·300 + 1.1·200   + 0.005·750 = 1.2 + 220 + 3.75   = 224.95 → 224
        # z = 0.005·300 + 0.005·200 + 1.2·750   = 1.5 + 1.0 + 900    = 902.5  → 902
        m = _latest(conn, "RAW_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (304, 224, 902)
        # SCALE 1.1 multiplies before M: 1.1 · (304.55, 224.95, 902.5) = (335.005, 247.445, 992.75)
        _set_all(conn, {"COMPASS_SCALE": 1.1})
        m = _latest(conn, "RAW_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (335, 247, 992)
        # SCALE outside [1/1.5, 1.5] is ignored
        _set_all(conn, {"COMPASS_SCALE": 2.0})
        m = _latest(conn, "RAW_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (304, 224, 902)
        # MOTCT = 2 adds MOT · current (0.5 A disarmed, as SYS_STATUS reports): 304 + 0.5·20 = 314
        _set_all(conn, {"COMPASS_MOT_X": 20.0})
        _set_all(conn, {"COMPASS_MOTCT": 2}, mav.MAV_PARAM_TYPE_INT8)
        m = _latest(conn, "RAW_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (314, 224, 902)


def test_ardupilot_orientation_rotates_before_the_correction():
    truth = {**AP_TRUTH, "compasses": [{"device_id": 658953, "external": True, "orientation": 4}]}
    with connected("ardupilot", truth=truth, speed=4.0) as (_, conn):
        set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 20.0)
        m = _latest(conn, "RAW_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (200, 0, 450)  # COMPASS_ORIENT = mounting: body frame
        _set_all(conn, {"COMPASS_ORIENT": 0}, mav.MAV_PARAM_TYPE_INT8)
        m = _latest(conn, "RAW_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (-200, 0, 450)  # a yaw-180 chip read without rotation


def test_px4_scaled_imu_is_raw_and_highres_imu_is_corrected_worked_by_hand():
    with connected("px4", truth=PX4_TRUTH, speed=4.0) as (_, conn):
        set_interval(conn, mav.MAVLINK_MSG_ID_SCALED_IMU, 20.0)
        set_interval(conn, mav.MAVLINK_MSG_ID_HIGHRES_IMU, 20.0)
        m = _latest(conn, "SCALED_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (200, 0, 450)  # raw: CAL_MAG0_* does not move it
        # raw − OFF = (0.2, 0, 0.45) − (0.1, 0.2, 0.3) = (0.1, −0.2, 0.15) G
        # x = 1.0·0.1   + 0.004·(−0.2) + 0.005·0.15 = 0.1 − 0.0008 + 0.00075  =  0.09995
        # y = 0.004·0.1 + 1.1·(−0.2)   + 0.005·0.15 = 0.0004 − 0.22 + 0.00075 = −0.21885
        # z = 0.005·0.1 + 0.005·(−0.2) + 1.2·0.15   = 0.0005 − 0.001 + 0.18   =  0.1795
        h = _latest(conn, "HIGHRES_IMU")
        assert np.allclose([h.xmag, h.ymag, h.zmag], [0.09995, -0.21885, 0.1795], atol=2e-6)
        # a 0.004 G step is echoed but not applied (PX4's 0.005 G threshold)
        _set_all(conn, {"CAL_MAG0_XOFF": 0.104})
        h = _latest(conn, "HIGHRES_IMU")
        assert abs(h.xmag - 0.09995) < 2e-6
        _set_all(conn, {"CAL_MAG0_XOFF": 0.11})
        h = _latest(conn, "HIGHRES_IMU")
        assert abs(h.xmag - (0.09995 - 0.01)) < 2e-6
        # SCALED_IMU still did not move
        m = _latest(conn, "SCALED_IMU")
        assert (m.xmag, m.ymag, m.zmag) == (200, 0, 450)


def test_px4_calibration_slot_is_found_by_device_id_not_by_instance():
    truth = generate_truth("px4", seed=3)
    internal, external = truth["compasses"]
    assert (internal["instance"], internal["slot"]) == (0, 1) and (external["instance"], external["slot"]) == (1, 0)
    with connected("px4", truth=truth, speed=4.0) as (vehicle, conn):
        assert vehicle.params["CAL_MAG1_ID"] == internal["device_id"]
        assert set_interval(conn, mav.MAVLINK_MSG_ID_SCALED_IMU3, 10.0) == mav.MAV_RESULT_ACCEPTED  # no 3rd mag
        assert set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 10.0) == mav.MAV_RESULT_FAILED
        assert collect(conn, "SCALED_IMU3", 0.5) == []
        # disable the external mag (PRIO 0): HIGHRES_IMU then carries the internal one, calibrated by slot 1
        _set_all(conn, {"CAL_MAG0_PRIO": int32_bytewise(0)}, mav.MAV_PARAM_TYPE_INT32)
        set_interval(conn, mav.MAVLINK_MSG_ID_HIGHRES_IMU, 20.0)
        set_interval(conn, mav.MAVLINK_MSG_ID_SCALED_IMU, 20.0)

        def highres_and_raw_g():  # window means: the chip's noise averages out
            msgs = collect(conn, ["HIGHRES_IMU", "SCALED_IMU"], 0.5)
            h = [[m.xmag, m.ymag, m.zmag] for m in msgs if m.get_type() == "HIGHRES_IMU"]
            s = [[m.xmag, m.ymag, m.zmag] for m in msgs if m.get_type() == "SCALED_IMU"]
            return np.mean(h, axis=0), np.mean(s, axis=0) / 1000.0

        corrected, raw = highres_and_raw_g()
        offset = np.array([vehicle.params[f"CAL_MAG1_{ax}OFF"] for ax in "XYZ"])
        assert np.allclose(corrected, raw - offset, atol=0.005)  # slot 1's offsets, not slot 0's
        # an id no sensor has leaves the internal mag uncalibrated: HIGHRES_IMU = raw
        _set_all(conn, {"CAL_MAG1_ID": int32_bytewise(12345)}, mav.MAV_PARAM_TYPE_INT32)
        corrected, raw = highres_and_raw_g()
        assert np.allclose(corrected, raw, atol=0.005)


def test_ideal_params_from_the_truth_put_every_compass_on_the_true_sphere():
    truth = generate_truth("ardupilot", seed=5)
    for compass in truth["compasses"]:
        compass["noise_std_ut"] = 0.0
    with connected("ardupilot", truth=truth, motion="tumble", speed=4.0) as (_, conn):
        for compass in truth["compasses"]:
            _set_all(conn, compass["ideal_params"])
        for msg_id in (mav.MAVLINK_MSG_ID_RAW_IMU, mav.MAVLINK_MSG_ID_SCALED_IMU2, mav.MAVLINK_MSG_ID_SCALED_IMU3):
            set_interval(conn, msg_id, 25.0)
        msgs = collect(conn, ["RAW_IMU", "SCALED_IMU2", "SCALED_IMU3"], 1.5)
        assert {m.get_type() for m in msgs} == {"RAW_IMU", "SCALED_IMU2", "SCALED_IMU3"}
        field_mg = truth["field_strength_ut"] * 10.0
        for m in msgs:
            assert abs(np.linalg.norm([m.xmag, m.ymag, m.zmag]) - field_mg) < 2.0  # int16 truncation only


def test_ardupilot_set_sensor_offsets_and_calibration_76_save_device_ids():
    truth = generate_truth("ardupilot", seed=1)
    # compasses 2 and 3 were replaced: their saved dev ids do not match (and are read-only by PARAM_SET)
    truth["compasses"][1]["current_params"]["COMPASS_DEV_ID2"] = 0
    truth["compasses"][2]["current_params"]["COMPASS_DEV_ID3"] = 0
    with connected("ardupilot", truth=truth) as (vehicle, conn):
        param_set(conn, "COMPASS_DEV_ID2", 12345, mav.MAV_PARAM_TYPE_INT32)
        assert recv(conn, "STATUSTEXT", cond=lambda m: "denied" in m.text) is not None
        assert vehicle.params["COMPASS_DEV_ID2"] == 0
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS, 0, 5, -11.0, 22.0, -33.0, 0, 0, 0)
        ack = recv(conn, "COMMAND_ACK", cond=lambda m: m.command == mav.MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        p = vehicle.params
        assert (p["COMPASS_OFS2_X"], p["COMPASS_OFS2_Y"], p["COMPASS_OFS2_Z"]) == (-11.0, 22.0, -33.0)
        assert p["COMPASS_DEV_ID2"] == truth["compasses"][1]["device_id"]
        assert p["COMPASS_DEV_ID3"] == 0
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 76, 0, 0, 0, 0, 0)
        ack = recv(conn, "COMMAND_ACK", cond=lambda m: m.command == mav.MAV_CMD_PREFLIGHT_CALIBRATION)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        assert vehicle.params["COMPASS_DEV_ID3"] == truth["compasses"][2]["device_id"]


def test_ardupilot_priority_change_takes_effect_at_reboot_and_params_follow_the_device():
    truth = generate_truth("ardupilot", seed=2)
    first, second = truth["compasses"][0], truth["compasses"][1]
    with connected("ardupilot", truth=truth, speed=4.0) as (vehicle, conn):
        ofs_first = vehicle.params["COMPASS_OFS_X"]
        _set_all(conn, {"COMPASS_PRIO1_ID": second["device_id"], "COMPASS_PRIO2_ID": first["device_id"]},
                 mav.MAV_PARAM_TYPE_INT32)
        assert vehicle.truth["compasses"][0]["instance"] == 0  # not before a reboot
        set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 10.0)
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0)
        assert recv(conn, "COMMAND_ACK").result == mav.MAV_RESULT_ACCEPTED
        assert recv(conn, "STATUSTEXT", 5.0, cond=lambda m: "ArduCopter" in m.text) is not None
        assert collect(conn, "RAW_IMU", 0.5) == []  # a reboot resets stream rates
        assert vehicle.params["COMPASS_OFS2_X"] == ofs_first  # the set moved with its device
        assert vehicle.params["COMPASS_DEV_ID"] == second["device_id"]
        assert [c["instance"] for c in vehicle.truth["compasses"][:2]] == [1, 0]

"""Firmware generations of the simulated vehicle (gcs_magcal/sim/personality.py): each one's parameter
set, its version announcement and the services it answers, seen over a real link."""

from __future__ import annotations

import pytest
from pymavlink import mavutil
from sim_support import collect, command, connected, recv, set_interval

from gcs_magcal.sim import SimVehicle
from gcs_magcal.sim.personality import personality

M = mavutil.mavlink


def _names(vehicle: SimVehicle) -> set[str]:
    return set(vehicle.store.listed)


def test_ardupilot_parameter_sets_by_generation():
    v32, v36, v4 = (SimVehicle("ardupilot", firmware_version=v) for v in ("3.2", "3.6", "4.x"))
    assert "COMPASS_DIA_X" not in _names(v32) and "COMPASS_SCALE" not in _names(v32)
    assert {"COMPASS_DEV_ID", "COMPASS_OFS2_X", "COMPASS_PRIMARY"} <= _names(v32)
    assert "COMPASS_DEV_ID2" not in _names(v32) and "COMPASS_PRIO1_ID" not in _names(v32)
    assert {"COMPASS_DIA2_X", "COMPASS_ODI3_Z", "COMPASS_DEV_ID3", "COMPASS_CAL_FIT"} <= _names(v36)
    assert "COMPASS_SCALE" not in _names(v36) and "COMPASS_PRIO1_ID" not in _names(v36)
    assert {"COMPASS_SCALE3", "COMPASS_PRIO3_ID", "COMPASS_AUTO_ROT"} <= _names(v4)
    assert "COMPASS_PRIMARY" not in _names(v4)
    # the truth's record of the calibration in force holds only what the vehicle can hold
    assert all(k in v32.store for c in v32.truth["compasses"] for k in c["current_params"])
    assert len(_names(v4)) > len(_names(v36)) > len(_names(v32))


def test_px4_parameter_sets_by_generation():
    v110, v114 = SimVehicle("px4", firmware_version="1.10"), SimVehicle("px4", firmware_version="1.14")
    assert "CAL_MAG0_XODIAG" not in _names(v110) and "CAL_MAG0_PRIO" not in _names(v110)
    assert {"CAL_MAG0_XSCALE", "CAL_MAG1_ID", "CAL_MAG_PRIME"} <= _names(v110)
    assert {"CAL_MAG0_XODIAG", "CAL_MAG1_PRIO", "CAL_MAG_COMP_TYP"} <= _names(v114)
    assert sorted(v110.store.listed) == v110.store.listed  # PX4 lists in name order


def test_unknown_generation_is_refused_with_the_choices():
    with pytest.raises(ValueError, match=r"3\.2, 3\.6, 4"):
        SimVehicle("ardupilot", firmware_version="2.9")
    assert personality("ardupilot", "4.7").version == "4.7.0-dev"
    assert personality("px4").version == "1.16.0"


@pytest.mark.parametrize(("version", "text", "sw"), [
    ("3.6", "ArduCopter V3.6.12 (5153494d)", (3 << 24) | (6 << 16) | (12 << 8) | 255),
    ("4", "ArduCopter V4.7.0-dev (5153494d)", (4 << 24) | (7 << 16) | (0 << 8) | 0),
])
def test_ardupilot_announces_its_version_on_a_parameter_request_and_in_autopilot_version(version, text, sw):
    with connected("ardupilot", firmware_version=version) as (_vehicle, conn):
        conn.mav.param_request_list_send(1, 1)
        assert recv(conn, "STATUSTEXT", cond=lambda m: m.text == text) is not None  # send_banner
        conn.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0)
        reply = recv(conn, "AUTOPILOT_VERSION")
        assert reply is not None and reply.flight_sw_version == sw
        assert bool(reply.capabilities & M.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION)


def test_ardupilot_3_2_speaks_mavlink1_has_no_message_interval_and_no_onboard_calibrator():
    with connected("ardupilot", firmware_version="3.2", speed=4.0) as (vehicle, conn):
        hb = recv(conn, "HEARTBEAT")
        assert hb.get_msgbuf()[0] == 0xFE  # MAVLink 1 frame
        assert set_interval(conn, M.MAVLINK_MSG_ID_RAW_IMU, 10.0) == M.MAV_RESULT_UNSUPPORTED
        assert command(conn, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == M.MAV_RESULT_UNSUPPORTED
        assert command(conn, M.MAV_CMD_DO_START_MAG_CAL, 0) == M.MAV_RESULT_UNSUPPORTED
        conn.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_RAW_SENSORS, 10, 1)
        raw = collect(conn, "RAW_IMU", 0.6)
        assert raw and all(m.get_msgbuf()[0] == 0xFE for m in raw)
        conn.mav.param_request_list_send(1, 1)
        assert recv(conn, "STATUSTEXT", cond=lambda m: m.text.startswith("APM:Copter V3.2.1")) is not None
        # offsets only: RAW_IMU = raw + COMPASS_OFS, whatever the truth's soft iron
        assert vehicle.compasses.correct_mg(0, vehicle.compasses.raw_body_mg(0, [10.0, 0.0, 0.0]))[0] == \
            pytest.approx(100.0 + vehicle.params["COMPASS_OFS_X"])


def test_px4_1_10_corrects_with_scales_only_and_picks_the_primary_by_cal_mag_prime():
    vehicle = SimVehicle("px4", firmware_version="1.10")
    internal, external = vehicle._mags[0].device_id, vehicle._mags[1].device_id
    vehicle.store.store("CAL_MAG_PRIME", external)
    assert vehicle.compasses.primary() == 1
    vehicle.store.store("CAL_MAG_PRIME", internal)
    assert vehicle.compasses.primary() == 0
    assert vehicle.personality.flight_sw_version == (1 << 24) | (10 << 16) | (2 << 8) | 255


def test_ardupilot_3_6_onboard_calibration_has_no_scale_factor_and_saves_no_scale():
    with connected("ardupilot", firmware_version="3.6", motion="tumble", speed=12.0) as (vehicle, conn):
        assert set_interval(conn, M.MAVLINK_MSG_ID_MAG_CAL_REPORT, 1.0) == M.MAV_RESULT_ACCEPTED
        assert command(conn, M.MAV_CMD_DO_START_MAG_CAL, 1) == M.MAV_RESULT_ACCEPTED
        report = recv(conn, "MAG_CAL_REPORT", 40.0)
        assert report is not None and report.cal_status == M.MAG_CAL_SUCCESS
        assert report.scale_factor == 0.0 and report.orientation_confidence == 0.0
        assert command(conn, M.MAV_CMD_DO_ACCEPT_MAG_CAL, 0) == M.MAV_RESULT_ACCEPTED
        names = [m.param_id for m in collect(conn, "PARAM_VALUE", 0.5)]
        assert names == ["COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z", "COMPASS_DEV_ID", "COMPASS_DIA_X",
                         "COMPASS_DIA_Y", "COMPASS_DIA_Z", "COMPASS_ODI_X", "COMPASS_ODI_Y", "COMPASS_ODI_Z"]
        assert vehicle.params["COMPASS_DIA_X"] == pytest.approx(report.diag_x, abs=1e-6)


def test_px4_1_10_onboard_calibration_saves_offsets_and_scales_only():
    with connected("px4", firmware_version="1.10", motion="sides", speed=12.0) as (vehicle, conn):
        assert command(conn, M.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 1) == M.MAV_RESULT_ACCEPTED
        done = recv(conn, "STATUSTEXT", 60.0, cond=lambda m: m.text.startswith("[cal] calibration "))
        while done is not None and done.text.startswith("[cal] calibration started"):
            done = recv(conn, "STATUSTEXT", 60.0, cond=lambda m: m.text.startswith("[cal] calibration "))
        assert done is not None and done.text == "[cal] calibration done: mag"
        assert int(vehicle.params["CAL_MAG0_ID"]) == vehicle._mags[0].device_id
        assert "CAL_MAG0_XODIAG" not in vehicle.params


def test_a_silent_slot_is_listed_with_an_id_and_never_streams():
    with connected("px4", silent_slot=True, speed=4.0) as (vehicle, conn):
        conn.mav.param_request_list_send(1, 1)
        listed = {m.param_id: m for m in collect(conn, "PARAM_VALUE", 1.5)}
        assert {"CAL_MAG2_ID", "CAL_MAG2_XOFF", "CAL_MAG2_PRIO"} <= set(listed)  # a slot in use is listed whole
        assert vehicle.params["CAL_MAG2_ID"] == 197644
        # SET_MESSAGE_INTERVAL is ACCEPTED, as on the real PX4, and then nothing comes
        assert set_interval(conn, M.MAVLINK_MSG_ID_SCALED_IMU3, 20.0) == M.MAV_RESULT_ACCEPTED
        assert set_interval(conn, M.MAVLINK_MSG_ID_SCALED_IMU2, 20.0) == M.MAV_RESULT_ACCEPTED
        got = {m.get_type() for m in collect(conn, ["SCALED_IMU2", "SCALED_IMU3"], 0.8)}
        assert got == {"SCALED_IMU2"}
    with pytest.raises(ValueError, match="free compass slot"):
        SimVehicle("ardupilot", silent_slot=True)

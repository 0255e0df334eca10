"""The simulated vehicle's parameter protocol, checked with plain pymavlink over TCP."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav
from sim_support import bytewise_int32, collect, connected, gcs, int32_bytewise, param_set, recv, wait_param

from gcs_magcal.sim import FaultConfig, SimVehicle


def _fetch_all(conn, timeout_s: float = 10.0) -> dict[str, object]:
    conn.mav.param_request_list_send(1, 1)
    seen: dict[str, object] = {}
    first = recv(conn, "PARAM_VALUE", timeout_s)
    assert first is not None
    seen[first.param_id] = first
    while len(seen) < first.param_count:
        msg = recv(conn, "PARAM_VALUE", 2.0)
        assert msg is not None, f"list stopped after {len(seen)} of {first.param_count}"
        seen[msg.param_id] = msg
    return seen


def test_heartbeat_identifies_each_firmware():
    with connected("ardupilot") as (_, conn):
        hb = recv(conn, "HEARTBEAT")
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == mav.MAV_TYPE_QUADROTOR
        assert conn.mavlink20()
    with connected("px4") as (_, conn):
        hb = recv(conn, "HEARTBEAT")
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == 2
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)


def test_ardupilot_full_list_has_compass_parameters_and_indices():
    with connected("ardupilot", speed=4.0) as (vehicle, conn):
        params = _fetch_all(conn)
        assert len(params) == len(vehicle.params) > 300
        assert sorted(p.param_index for p in params.values()) == list(range(len(params)))
        for name in ("COMPASS_OFS_X", "COMPASS_DIA3_Z", "COMPASS_ODI2_Y", "COMPASS_SCALE2", "COMPASS_MOTCT",
                     "COMPASS_PRIO3_ID", "COMPASS_OFFS_MAX", "COMPASS_CAL_FIT", "COMPASS_EXTERN3"):
            assert name in params
        assert params["COMPASS_DEV_ID"].param_type == mav.MAV_PARAM_TYPE_INT32
        assert params["COMPASS_ORIENT"].param_type == mav.MAV_PARAM_TYPE_INT8
        truth = vehicle.truth
        # C-cast carriage: the int32 device id is the float's numeric value
        assert int(params["COMPASS_DEV_ID"].param_value) == truth["compasses"][0]["device_id"]
        # the default truth boots with a non-zero old calibration
        assert params["COMPASS_OFS_X"].param_value != 0.0 and params["COMPASS_SCALE"].param_value != 0.0


def test_ardupilot_set_is_c_cast_and_echoes_all_three_vector_elements():
    with connected("ardupilot", speed=4.0) as (vehicle, conn):
        old_y = vehicle.params["COMPASS_OFS_Y"]
        param_set(conn, "COMPASS_OFS_X", 123.25)
        echoes = {}
        for _ in range(3):
            msg = recv(conn, "PARAM_VALUE")
            echoes[msg.param_id] = msg
        assert set(echoes) == {"COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z"}
        assert echoes["COMPASS_OFS_X"].param_value == 123.25
        assert abs(echoes["COMPASS_OFS_Y"].param_value - old_y) < 1e-3  # still the old value
        assert echoes["COMPASS_OFS_X"].param_index == 65535  # −1 on the wire
        # INT8 stored type wins over the PARAM_SET type: 3.7 is C-cast to 3
        param_set(conn, "COMPASS_ORIENT", 3.7, mav.MAV_PARAM_TYPE_REAL32)
        echo = wait_param(conn, "COMPASS_ORIENT")
        assert echo.param_value == 3.0 and echo.param_type == mav.MAV_PARAM_TYPE_INT8
        assert vehicle.params["COMPASS_ORIENT"] == 3.0
        # read back by name: the reply carries the request's index −1 (GCS_Param.cpp
        # param_io_timer: reply.param_index = req.param_index), by index the index itself
        conn.mav.param_request_read_send(1, 1, b"COMPASS_OFS_X", -1)
        back = wait_param(conn, "COMPASS_OFS_X")
        assert back.param_value == 123.25 and back.param_index == 65535
        index = vehicle.store.index("COMPASS_OFS_X")
        conn.mav.param_request_read_send(1, 1, b"", index)
        by_index = recv(conn, "PARAM_VALUE", cond=lambda m: m.param_index == index)
        assert by_index is not None and by_index.param_id == "COMPASS_OFS_X"


def test_ardupilot_unknown_name_gets_param_error_and_refused_write_echoes_old_value():
    faults = FaultConfig(refuse_params=frozenset({"COMPASS_DIA_X"}))
    with connected("ardupilot", faults=faults) as (vehicle, conn):
        param_set(conn, "COMPASS_NOPE", 1.0)
        err = recv(conn, "PARAM_ERROR")
        assert err is not None and err.param_id == "COMPASS_NOPE" and err.error == 1
        old = vehicle.params["COMPASS_DIA_X"]
        param_set(conn, "COMPASS_DIA_X", 1.3)
        answers = collect(conn, ["PARAM_VALUE", "STATUSTEXT"], 1.0)
        echo = next(m for m in answers if m.get_type() == "PARAM_VALUE" and m.param_id == "COMPASS_DIA_X")
        assert abs(echo.param_value - old) < 1e-6 and vehicle.params["COMPASS_DIA_X"] == old
        assert any(m.get_type() == "STATUSTEXT" and "denied" in m.text for m in answers)


def test_px4_list_bytewise_ids_and_hidden_slots():
    with connected("px4", speed=4.0) as (vehicle, conn):
        params = _fetch_all(conn)
        names = list(params)
        assert "CAL_MAG0_XOFF" in params and "CAL_MAG2_ID" in params and "CAL_MAG2_ROT" in params
        assert "CAL_MAG2_XOFF" not in params  # unused slot: only ID and ROT are listed
        by_index = sorted(params.values(), key=lambda p: p.param_index)
        assert [p.param_id for p in by_index] == sorted(names)
        dev_ids = {c["device_id"] for c in vehicle.truth["compasses"]}
        wire_id = params["CAL_MAG0_ID"]
        assert wire_id.param_type == mav.MAV_PARAM_TYPE_INT32
        assert bytewise_int32(wire_id.param_value) in dev_ids  # bytes of the int, not its value
        assert int(wire_id.param_value) not in dev_ids
        # hidden parameters still answer by name, with index 65535
        conn.mav.param_request_read_send(1, 1, b"CAL_MAG2_XOFF", -1)
        hidden = wait_param(conn, "CAL_MAG2_XOFF")
        assert hidden is not None and hidden.param_index == 65535


def test_px4_set_bytewise_int32_with_duplicate_echo():
    with connected("px4", speed=1.0) as (vehicle, conn):
        param_set(conn, "CAL_MAG0_PRIO", int32_bytewise(75), mav.MAV_PARAM_TYPE_INT32)
        first = wait_param(conn, "CAL_MAG0_PRIO")
        second = wait_param(conn, "CAL_MAG0_PRIO", 1.0)
        assert bytewise_int32(first.param_value) == 75 and second is not None
        assert vehicle.params["CAL_MAG0_PRIO"] == 75
        param_set(conn, "CAL_MAG0_XOFF", 0.125)
        echo = wait_param(conn, "CAL_MAG0_XOFF")
        assert echo.param_value == 0.125 and echo.param_index < echo.param_count


def test_px4_wrong_type_and_unknown_name_get_no_reply():
    with connected("px4", speed=4.0) as (vehicle, conn):
        before = vehicle.params["CAL_MAG0_PRIO"]
        param_set(conn, "CAL_MAG0_PRIO", 75.0, mav.MAV_PARAM_TYPE_REAL32)  # C-cast write of an INT32
        param_set(conn, "CAL_MAG9_XOFF", 0.1)
        assert recv(conn, ["PARAM_VALUE", "PARAM_ERROR"], 1.0) is None
        assert vehicle.params["CAL_MAG0_PRIO"] == before


def test_parameters_persist_across_restart(tmp_path):
    path = tmp_path / "ap.json"
    with connected("ardupilot", param_file=path) as (_, conn):
        param_set(conn, "COMPASS_OFS2_Z", -321.5)
        assert wait_param(conn, "COMPASS_OFS2_Z").param_value == -321.5
    vehicle = SimVehicle("ardupilot", param_file=path)
    try:
        assert vehicle.params["COMPASS_OFS2_Z"] == -321.5
        port = vehicle.listen_tcp()
        vehicle.start()
        conn = gcs(f"tcp:127.0.0.1:{port}")
        conn.wait_heartbeat(timeout=5)
        conn.mav.param_request_read_send(1, 1, b"COMPASS_OFS2_Z", -1)
        assert wait_param(conn, "COMPASS_OFS2_Z").param_value == -321.5
        conn.close()
    finally:
        vehicle.stop()


def test_lost_param_echo_still_applies_the_value():
    with connected("ardupilot", faults=FaultConfig(lose_param_echo=1.0)) as (vehicle, conn):
        param_set(conn, "COMPASS_OFS3_X", 42.0)
        assert recv(conn, "PARAM_VALUE", 1.0) is None
        assert vehicle.params["COMPASS_OFS3_X"] == 42.0
        conn.mav.param_request_read_send(1, 1, b"COMPASS_OFS3_X", -1)
        assert wait_param(conn, "COMPASS_OFS3_X").param_value == 42.0

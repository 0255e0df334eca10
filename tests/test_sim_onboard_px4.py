"""The simulated PX4's onboard magnetometer calibration, against the protocol recorded on a real PX4
(datasets/px4-sitl/README.md): the `[cal]` STATUSTEXT lines, the double ACK of a cancel, the
un-prefixed rotation failure, placeholder MAG_CAL_REPORTs after parameter changes, and CAL_MAGn_* saved."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pymavlink import mavutil
from sim_support import collect, command, connected, param_set, recv, set_interval, wait_param

M = mavutil.mavlink
CAL = M.MAV_CMD_PREFLIGHT_CALIBRATION
SPEED = 12.0


def _texts_until(conn: Any, last: str, wall_s: float = 40.0, heartbeats: list | None = None) -> list[tuple[int, str]]:
    """(severity, text) of every STATUSTEXT until one starting with ``last`` (HEARTBEATs kept aside)."""
    out: list[tuple[int, str]] = []
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=["STATUSTEXT", "HEARTBEAT"], blocking=True, timeout=0.2)
        if msg is not None and msg.get_type() == "HEARTBEAT":
            if heartbeats is not None:
                heartbeats.append(msg)
        elif msg is not None:
            out.append((msg.severity, msg.text))
            if msg.text.startswith(last):
                break
    return out


def _acks(conn: Any, wall_s: float) -> list[int]:
    return [m.result for m in collect(conn, "COMMAND_ACK", wall_s) if m.command == CAL]


def test_six_sides_calibrate_and_save_cal_mag_by_device():
    with connected("px4", motion="sides", speed=SPEED) as (vehicle, conn):
        assert command(conn, CAL, 0, 1) == M.MAV_RESULT_ACCEPTED
        texts = _texts_until(conn, "[cal] calibration done", wall_s=60.0)
        words = [t for _, t in texts]
        assert words[:3] == ["[cal] calibration started: 2 mag", "[cal] pending: back front left right up down",
                             "[cal] hold vehicle still on a pending side"]
        assert words[-1] == "[cal] calibration done: mag"
        for side in ("back", "front", "left", "right", "up", "down"):
            assert words.count(f"[cal] {side} orientation detected") >= 2  # PX4 sends it twice
            assert f"[cal] {side} side done, rotate to a different side" in words
        assert "[cal] progress <100>" in words
        assert all(sev == M.MAV_SEVERITY_INFO for sev, t in texts if t.startswith("[cal]") and "already" not in t)
        params = vehicle.params
        for c in vehicle.truth["compasses"]:
            n = c["instance"]  # onboard calibration saves into the slot of the uORB instance
            assert int(params[f"CAL_MAG{n}_ID"]) == c["device_id"]
            ideal = c["ideal_params"]
            got = [params[f"CAL_MAG{n}_{a}OFF"] for a in "XYZ"]
            assert np.allclose(got, [ideal[f"CAL_MAG{c['slot']}_{a}OFF"] for a in "XYZ"], atol=0.004)
            assert int(params[f"CAL_MAG{n}_ROT"]) == (c["orientation"] if c["external"] else -1)
        assert sum(int(params[f"CAL_MAG{n}_ID"]) == vehicle.truth["compasses"][0]["device_id"] for n in range(4)) == 1


def test_a_still_vehicle_fails_for_want_of_rotation():
    with connected("px4", motion="still", speed=20.0) as (_vehicle, conn):
        assert command(conn, CAL, 0, 1) == M.MAV_RESULT_ACCEPTED
        beats: list[Any] = []
        texts = _texts_until(conn, "[cal] calibration failed", heartbeats=beats)
        assert beats and all(m.system_status == M.MAV_STATE_CALIBRATING for m in beats[1:])
        words = [t for _, t in texts]
        assert words[3:7] == ["[cal] detected rest position, hold still...", "[cal] down orientation detected",
                              "[cal] down orientation detected", "[cal] Rotate vehicle"]
        assert (M.MAV_SEVERITY_CRITICAL, "Failed: This calibration requires rotation.") in texts  # no [cal]
        assert texts[-1] == (M.MAV_SEVERITY_CRITICAL, "[cal] calibration failed: mag")
        assert recv(conn, "HEARTBEAT", 3.0, cond=lambda m: m.system_status == M.MAV_STATE_STANDBY) is not None


def test_cancel_gets_two_acks_and_with_nothing_running_one():
    with connected("px4", motion="still", speed=SPEED) as (_vehicle, conn):
        assert command(conn, CAL, 0, 1) == M.MAV_RESULT_ACCEPTED
        assert _texts_until(conn, "[cal] Rotate vehicle")[-1][1] == "[cal] Rotate vehicle"
        conn.mav.command_long_send(1, 1, CAL, 0, 0, 0, 0, 0, 0, 0, 0)
        msgs = collect(conn, ["COMMAND_ACK", "STATUSTEXT"], 0.5)
        assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [
            M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED]
        assert [(m.severity, m.text) for m in msgs if m.get_type() == "STATUSTEXT"] == [
            (M.MAV_SEVERITY_CRITICAL, "[cal] calibration cancelled")]
        conn.mav.command_long_send(1, 1, CAL, 0, 0, 0, 0, 0, 0, 0, 0)
        msgs = collect(conn, ["COMMAND_ACK", "STATUSTEXT"], 0.5)
        assert [(m.get_type(), getattr(m, "result", None)) for m in msgs] == [("COMMAND_ACK", M.MAV_RESULT_ACCEPTED)]


def test_placeholder_reports_follow_parameter_changes_and_a_0_01_scale_step_is_not_applied():
    with connected("px4", speed=SPEED) as (vehicle, conn):
        assert set_interval(conn, M.MAVLINK_MSG_ID_MAG_CAL_REPORT, 1.0) == M.MAV_RESULT_ACCEPTED
        first = collect(conn, "MAG_CAL_REPORT", 0.5)
        assert len(first) == 2 and not collect(conn, "MAG_CAL_REPORT", 0.5)  # only after an update
        slot = vehicle.truth["compasses"][0]["slot"]  # instance 0 (SCALED_IMU) sits in this slot
        old_x = vehicle.params[f"CAL_MAG{slot}_XOFF"]
        param_set(conn, f"CAL_MAG{slot}_XSCALE", 1.01)
        echo = wait_param(conn, f"CAL_MAG{slot}_XSCALE")
        assert echo is not None and abs(echo.param_value - 1.01) < 1e-6  # echoed …
        report = recv(conn, "MAG_CAL_REPORT", cond=lambda m: m.compass_id == 0)
        assert report.cal_status == M.MAG_CAL_SUCCESS and report.fitness == 0.0 and report.autosaved == 0
        assert report.diag_x == 1.0  # … but not applied: |1.01f − 1| < 0.01
        param_set(conn, f"CAL_MAG{slot}_XOFF", old_x + 0.05)
        report = recv(conn, "MAG_CAL_REPORT", cond=lambda m: m.compass_id == 0)
        assert abs(report.ofs_x - (old_x + 0.05)) < 1e-6  # gauss, the offset in use

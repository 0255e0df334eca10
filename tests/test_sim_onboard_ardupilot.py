"""The simulated ArduPilot's onboard compass calibrator, driven over MAVLink like Mission Planner does.

What the real firmware does (ardupilot.md §1, §9; the SITL tlog onboard_accept_tumble): DO_START_MAG_CAL
→ ACK, COMPASS_LEARN saved; MAG_CAL_PROGRESS per running compass with the 80-section mask;
"Mag(k) good orientation: 0 …"; MAG_CAL_REPORT repeated at the stream rate until accepted; on accept
every changed COMPASS_* (and COMPASS_DEV_IDn) is sent; arming then needs a reboot.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from sim_support import collect, command, connected, param_set, recv, set_interval, wait_param

from gcs_magcal.sim import SimVehicle, geodesic
from gcs_magcal.sim.frames import quat_to_euler
from gcs_magcal.sim.onboard_ardupilot import FAILED, SUCCESS, CompassCalibrator
from gcs_magcal.sim.truth import generate_truth
from gcs_magcal.sim.vehicle import _Reply

M = mavutil.mavlink
START, ACCEPT, CANCEL = M.MAV_CMD_DO_START_MAG_CAL, M.MAV_CMD_DO_ACCEPT_MAG_CAL, M.MAV_CMD_DO_CANCEL_MAG_CAL
ARM, REBOOT = M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
SPEED = 12.0
KINDS = ["MAG_CAL_PROGRESS", "MAG_CAL_REPORT", "STATUSTEXT", "PARAM_VALUE"]


def _until(conn: Any, done, wall_s: float = 60.0) -> list[Any]:
    """Every calibrator message until done(messages) is true (or wall_s passes)."""
    out: list[Any] = []
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline and not done(out):
        msg = conn.recv_match(type=KINDS, blocking=True, timeout=0.2)
        if msg is not None:
            out.append(msg)
    return out


def _command_texts(conn: Any, cmd: int, *params: float) -> tuple[int | None, set[str]]:
    """COMMAND_LONG; its ACK result and the STATUSTEXTs around it (ArduPilot sends its reason first)."""
    conn.mav.command_long_send(1, 1, cmd, 0, *params, *[0.0] * (7 - len(params)))
    msgs = collect(conn, ["COMMAND_ACK", "STATUSTEXT"], 0.5)
    acks = [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == cmd]
    return (acks[0] if acks else None), {m.text for m in msgs if m.get_type() == "STATUSTEXT"}


def _reports(msgs: list[Any]) -> dict[int, Any]:
    return {m.compass_id: m for m in msgs if m.get_type() == "MAG_CAL_REPORT"}


def _texts(msgs: list[Any]) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def _start_streams(conn: Any) -> None:
    assert set_interval(conn, M.MAVLINK_MSG_ID_MAG_CAL_PROGRESS, 5.0) == M.MAV_RESULT_ACCEPTED
    assert set_interval(conn, M.MAVLINK_MSG_ID_MAG_CAL_REPORT, 1.0) == M.MAV_RESULT_ACCEPTED


def _reboot(vehicle: Any, conn: Any) -> None:
    assert command(conn, REBOOT, 1) == M.MAV_RESULT_ACCEPTED
    time.sleep(0.3)
    assert conn.wait_heartbeat(timeout=5) is not None


def test_success_report_matches_truth_and_accept_saves_it_then_arming_needs_a_reboot():
    with connected("ardupilot", motion="tumble", speed=SPEED) as (vehicle, conn):
        _start_streams(conn)
        assert command(conn, START, 0, 0, 0, 0, 0) == M.MAV_RESULT_ACCEPTED
        assert wait_param(conn, "COMPASS_LEARN") is not None  # set_and_save(0), sent even though unchanged
        t0 = vehicle.sim_time_s
        msgs = _until(conn, lambda ms: len(_reports(ms)) == 3)
        assert vehicle.sim_time_s - t0 < 200.0  # the real one needed 75 s of tumbling (this one ~70 s, unloaded)
        reports = _reports(msgs)
        assert sorted(reports) == [0, 1, 2]
        progress = [m for m in msgs if m.get_type() == "MAG_CAL_PROGRESS" and m.compass_id == 0]
        pct = [m.completion_pct for m in progress]
        assert pct[0] == 0 and max(pct) >= 90 and pct == sorted(pct)
        assert {m.cal_status for m in progress} == {2, 3} and all(m.cal_mask == 7 for m in progress)
        assert sum(bin(b).count("1") for b in progress[-1].completion_mask) > 60  # most of the 80 sections
        truth = vehicle.truth["compasses"]
        for k, report in reports.items():
            assert report.cal_status == SUCCESS and report.autosaved == 0
            ideal = next(c for c in truth if c["instance"] == k)["ideal_params"]
            sfx = ("", "2", "3")[k]
            ofs = [report.ofs_x, report.ofs_y, report.ofs_z]
            assert np.allclose(ofs, [ideal[f"COMPASS_OFS{sfx}_{a}"] for a in "XYZ"], atol=6.0)
            diag = np.array([report.diag_x, report.diag_y, report.diag_z]) * report.scale_factor
            assert np.allclose(diag, [ideal[f"COMPASS_DIA{sfx}_{a}"] for a in "XYZ"], atol=0.01)
            assert 0.3 < report.fitness < 16.0 and report.orientation_confidence > 4.0
            assert f"Mag({k}) good orientation: 0 {report.orientation_confidence:.1f}" in _texts(msgs)
        # repeated until accepted, not sent again after
        assert len([m for m in msgs if m.get_type() == "MAG_CAL_REPORT" and m.compass_id == 0]) >= 1
        assert len(_reports(_until(conn, lambda ms: False, wall_s=3.0 / SPEED + 0.2))) == 3
        assert command(conn, ACCEPT, 0) == M.MAV_RESULT_ACCEPTED
        saved = collect(conn, ["PARAM_VALUE", "MAG_CAL_REPORT"], 3.0 / SPEED + 0.3)
        names = [m.param_id for m in saved if m.get_type() == "PARAM_VALUE"]
        assert names[:11] == ["COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z", "COMPASS_DEV_ID", "COMPASS_DIA_X",
                              "COMPASS_DIA_Y", "COMPASS_DIA_Z", "COMPASS_ODI_X", "COMPASS_ODI_Y", "COMPASS_ODI_Z",
                              "COMPASS_SCALE"]
        assert {"COMPASS_OFS3_Z", "COMPASS_DEV_ID2", "COMPASS_SCALE3"} <= set(names)
        assert not [m for m in saved[len(names):] if m.get_type() == "MAG_CAL_REPORT"][1:]
        params = vehicle.params
        assert params["COMPASS_OFS_X"] == pytest.approx(reports[0].ofs_x, abs=1e-3)
        assert params["COMPASS_SCALE2"] == pytest.approx(reports[1].scale_factor, abs=1e-6)
        # the reboot-required state: arming refused, with the firmware's words
        assert _command_texts(conn, ARM, 1) == (M.MAV_RESULT_FAILED, {"PreArm: Compass calibrated requires reboot"})
        _reboot(vehicle, conn)
        assert vehicle.params["COMPASS_OFS_X"] == params["COMPASS_OFS_X"]  # saved values survive the reboot
        assert command(conn, ARM, 1) == M.MAV_RESULT_ACCEPTED
        hb = recv(conn, "HEARTBEAT", cond=lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None
        assert _command_texts(conn, START, 0) == (M.MAV_RESULT_FAILED, {"Disarm to allow compass calibration"})


def test_cancel_stops_progress_and_still_needs_a_reboot():
    with connected("ardupilot", motion="tumble", speed=SPEED) as (vehicle, conn):
        _start_streams(conn)
        assert command(conn, ARM, 1) == M.MAV_RESULT_ACCEPTED  # a fresh vehicle arms
        assert command(conn, ARM, 0) == M.MAV_RESULT_ACCEPTED
        assert command(conn, START, 0) == M.MAV_RESULT_ACCEPTED
        assert recv(conn, "MAG_CAL_PROGRESS", 5.0) is not None
        assert command(conn, CANCEL, 0) == M.MAV_RESULT_ACCEPTED
        time.sleep(0.2)
        assert not collect(conn, ["MAG_CAL_PROGRESS", "MAG_CAL_REPORT"], 1.0)
        assert _command_texts(conn, ARM, 1) == (M.MAV_RESULT_FAILED, {"PreArm: Compass calibrated requires reboot"})
        _reboot(vehicle, conn)
        assert command(conn, ARM, 1) == M.MAV_RESULT_ACCEPTED


def test_fitness_worse_than_compass_cal_fit_fails_with_the_fitness_reported():
    with connected("ardupilot", motion="tumble", speed=SPEED, mag_noise_mg=10.0) as (vehicle, conn):
        _start_streams(conn)
        param_set(conn, "COMPASS_CAL_FIT", 4.0)
        assert wait_param(conn, "COMPASS_CAL_FIT") is not None
        assert command(conn, START, 1) == M.MAV_RESULT_ACCEPTED  # compass 0 only (mask bit 0)
        msgs = _until(conn, lambda ms: bool(_reports(ms)))
        report = _reports(msgs)[0]
        assert report.cal_status == FAILED and report.fitness > 4.0  # tolerance: COMPASS_CAL_FIT, external #0
        assert report.cal_mask == 1
        before = vehicle.params["COMPASS_OFS_X"]
        assert command(conn, ACCEPT, 0) == M.MAV_RESULT_FAILED  # nothing to save
        assert vehicle.params["COMPASS_OFS_X"] == before


def test_autosave_and_autoreboot():
    with connected("ardupilot", motion="tumble", speed=SPEED) as (vehicle, conn):
        _start_streams(conn)
        assert command(conn, START, 4, 0, 1, 0, 1) == M.MAV_RESULT_ACCEPTED  # compass 2, autosave, autoreboot
        msgs = _until(conn, lambda ms: any(m.get_type() == "PARAM_VALUE" and m.param_id == "COMPASS_SCALE3"
                                           for m in ms))
        report = _reports(msgs).get(2)
        assert report is None or report.cal_status == SUCCESS
        assert vehicle.params["COMPASS_SCALE3"] != 0.97  # the truth's old value was replaced
        # the vehicle reboots by itself 1 s after the calibration ended: a gap in its heartbeats
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0 and vehicle.onboard.requires_reboot:
            time.sleep(0.05)
        assert not vehicle.onboard.requires_reboot
        assert conn.wait_heartbeat(timeout=5) is not None
        assert command(conn, ARM, 1) == M.MAV_RESULT_ACCEPTED


def test_start_with_a_compass_the_vehicle_does_not_have_is_refused():
    with connected("ardupilot", speed=SPEED) as (_vehicle, conn):
        assert command(conn, START, 8) == M.MAV_RESULT_FAILED
        assert command(conn, ARM, 1) == M.MAV_RESULT_ACCEPTED  # nothing started: no reboot needed


def test_geodesic_sections_agree_with_ardupilots_own_test_vectors():
    g = geodesic._G
    # AP_Math/tests/test_geodesic_grid.cpp hard-coded vectors
    vectors = [(.25 * g, -.25 * (13 * g + 1), -1.25), (-.2667, .1667 * g, 2.2667 * g + .1667),
               (-.875, 6.125 * g, -1.125 * g - 6.125)]
    assert list(geodesic.sections(vectors)) == [17, 55, 34]
    # level at CMAC with SITL's default offsets: section 33, the first mask of the SITL tlog onboard_accept_tumble
    assert geodesic.completion_mask([(240.0 - 5, 55.0 - 13, -530.0 + 18)]) == [0, 0, 0, 0, 2, 0, 0, 0, 0, 0]


def test_calibrator_recovers_a_known_ellipsoid_from_well_spread_samples():
    rng = np.random.default_rng(4)
    field_mg = 500.0
    m_true = np.array([[1.05, 0.02, -0.01], [0.02, 0.97, 0.015], [-0.01, 0.015, 1.02]])
    ofs_true = np.array([-150.0, 80.0, 220.0])  # COMPASS_OFS: corrected = M (raw + OFS)
    cal = CompassCalibrator(0, lambda severity, text: None)
    cal.start(now_s=0.0, retry=False, delay_s=0.0, offsets_max=1800, tolerance_mg=16, field_strength_mg=field_mg,
              orientation=0, external=True, auto_rot=0)
    t = 0.0
    while cal.running and t < 5000:
        d = rng.normal(size=3)
        h = d / np.linalg.norm(d) * field_mg
        raw = np.linalg.solve(m_true, h) - ofs_true + rng.normal(0, 1.0, 3)
        cal.new_sample(raw, (0.0, 0.0, 0.0), t)
        t += 0.02
    report = cal.report
    assert cal.status == SUCCESS and report is not None
    assert np.allclose(report.offset_mg, ofs_true, atol=1.0)
    assert np.allclose(report.diag * report.scale_factor, np.diag(m_true), atol=0.003)
    assert np.allclose(report.offdiag * report.scale_factor, [0.02, -0.01, 0.015], atol=0.003)
    assert report.fitness_mg == pytest.approx(1.0, abs=0.3)



class _Command:
    """A COMMAND_LONG as the calibrator reads it (for driving it without a link)."""

    def __init__(self, command: int, *params: float) -> None:
        self.command = command
        self.param1, self.param2, self.param3, self.param4, self.param5 = (*params, *[0.0] * (5 - len(params)))


def _command_offline(vehicle: Any, cmd: int, *params: float) -> int | None:
    return vehicle.onboard.handle_command(_Command(cmd, *params), _Reply(vehicle, None), now_s=0.0, armed=False,
                                          healthy=[True] * 3,
                                          device_ids=[m.device_id for m in vehicle.compasses.by_priority])


def test_a_wrong_compass_orient_is_found_and_fixed_on_an_external_compass():
    truth = generate_truth("ardupilot", 0)
    truth["compasses"][0].update(orientation=6, orientation_param=0)  # mounted yaw 270°, told "none"
    vehicle = SimVehicle("ardupilot", truth=truth, motion="tumble")
    assert _command_offline(vehicle, START, 1) == M.MAV_RESULT_ACCEPTED
    t = 0.0
    while vehicle.onboard.running() and t < 200.0:  # the raw samples at 25 Hz, no link needed
        q = vehicle._motion.attitude(t)
        field = vehicle._field_body_ut(q)
        for k, mag in enumerate(vehicle.compasses.by_priority):
            vehicle.onboard.feed(k, vehicle.compasses.raw_body_mg(k, mag.read(field)), quat_to_euler(q), t)
        t += 0.04
    report = vehicle.onboard.calibrators[0].report
    assert report.status == SUCCESS and report.orientation_confidence > 4.0
    assert (report.old_orientation, report.new_orientation) == (0, 6)
    assert _command_offline(vehicle, ACCEPT, 0) == M.MAV_RESULT_ACCEPTED
    assert vehicle.params["COMPASS_ORIENT"] == 6  # COMPASS_AUTO_ROT 2 fixes an external compass

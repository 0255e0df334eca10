"""The simulator's onboard-calibrator and firmware-generation recordings (recordings/make_recordings.py)
replay, and the report matches each sidecar: our fit against the truth, the autopilot's own result
against what the simulated vehicle reported."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from gcs_magcal.cli import main
from gcs_magcal.errors import ExitCode

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


def _replay_json(name: str, capsys) -> tuple[int, dict, dict]:
    path = RECORDINGS / f"{name}.tlog"
    assert path.stat().st_size < 1_000_000
    meta = json.loads(path.with_suffix(".json").read_text())
    code = main(["replay", str(path), "--json"])
    out = capsys.readouterr().out
    return code, (json.loads(out) if out else {}), meta


def _types(name: str) -> list[tuple[int, str]]:
    conn = mavutil.mavlink_connection(str(RECORDINGS / f"{name}.tlog"), dialect="ardupilotmega")
    out = []
    while (msg := conn.recv_match()) is not None:
        out.append((msg.get_srcSystem(), msg.get_type()))
    return out


def test_ardupilot_onboard_accept_replays_with_the_onboard_result_beside_ours(capsys):
    code, report, meta = _replay_json("ardupilot_onboard_accept", capsys)
    assert code == ExitCode.OK
    kinds = _types("ardupilot_onboard_accept")
    assert (255, "COMMAND_LONG") in kinds and (1, "MAG_CAL_PROGRESS") in kinds  # both directions, as MP logs
    onboard = {r["compass_id"]: r for r in next(e for e in meta["events"] if e["command"] == 42425)["onboard_reports"]}
    truth = {c["instance"]: c for c in meta["compasses"]}
    assert sorted(onboard) == sorted(truth) == [0, 1, 2]
    for c in report["compasses"]:
        k = c["instance"]
        assert c["accepted"]
        assert np.allclose(c["offset_ut"], truth[k]["calibration"]["offset_ut"], atol=0.2)
        ob = c["onboard"]
        assert ob["status"] == "success" and ob["accepted"]
        assert ob["fitness"] == np.float32(onboard[k]["fitness_mg"])
        sfx = ("", "2", "3")[k]
        assert np.allclose([ob["params"][f"COMPASS_OFS{sfx}_{a}"] for a in "XYZ"], onboard[k]["ofs_mg"], atol=1e-3)


def test_px4_onboard_sides_replays_with_both_attempts_and_our_fit_of_the_same_motion(capsys):
    code, report, meta = _replay_json("px4_onboard_sides", capsys)
    # six held sides cover only ~52 of the 80 sections: our gate may refuse the ellipsoid (true today)
    assert code in (ExitCode.OK, ExitCode.REFUSED)
    kinds = _types("px4_onboard_sides")
    assert (255, "COMMAND_LONG") in kinds and (1, "MAG_CAL_REPORT") in kinds
    saved = next(e for e in meta["events"] if "cal_mag_after" in e)["cal_mag_after"]
    truth = {c["instance"]: c for c in meta["compasses"]}
    for c in report["compasses"]:
        k = c["instance"]
        assert np.allclose(c["offset_ut"], truth[k]["calibration"]["offset_ut"], atol=0.15)
        # PX4 saved the instance's calibration into slot k: offsets (gauss) agree with the truth
        assert int(saved[f"CAL_MAG{k}_ID"]) == truth[k]["device_id"]
        onboard_ut = [saved[f"CAL_MAG{k}_{a}OFF"] * 100.0 for a in "XYZ"]
        assert np.allclose(onboard_ut, truth[k]["calibration"]["offset_ut"], atol=0.5)
        assert [a["outcome"] for a in c["onboard"]["attempts"]] == ["done", "cancelled"]


def test_ardupilot_3_2_recording_is_mavlink1_offsets_only_and_names_its_firmware(capsys):
    data = (RECORDINGS / "ardupilot_v32_tumble.tlog").read_bytes()
    assert data[8] == 0xFE  # MAVLink 1 after the 8-byte tlog stamp
    code, report, meta = _replay_json("ardupilot_v32_tumble", capsys)
    assert code == ExitCode.OK
    assert report["firmware"]["version"] == "3.2.1" and meta["firmware"] == {"version": "3.2.1", "mavlink1": True}
    truth = {c["instance"]: c for c in meta["compasses"]}
    for c in report["compasses"]:
        sfx = ("", "2", "3")[c["instance"]]
        assert c["accepted"] and c["model"] == "offset"
        assert sorted(c["params"]) == [f"COMPASS_OFS{sfx}_{a}" for a in "XYZ"]
        assert np.allclose(c["offset_ut"], truth[c["instance"]]["calibration"]["offset_ut"], atol=0.3)
        assert c["device_id"] == truth[c["instance"]]["device_id"]  # 0 for compasses 2 and 3: one DEV_ID in 3.2


def test_px4_1_10_recording_fits_the_diagonal_model_and_names_its_firmware(capsys):
    code, report, meta = _replay_json("px4_v110_tumble", capsys)
    assert code == ExitCode.OK and report["firmware"]["version"] == "1.10.2"
    truth = {c["instance"]: c for c in meta["compasses"]}
    for c in report["compasses"]:
        assert c["accepted"] and c["model"] == "diagonal"
        assert not [name for name in c["params"] if "ODIAG" in name or "PRIO" in name]
        assert np.allclose(c["offset_ut"], truth[c["instance"]]["calibration"]["offset_ut"], atol=0.3)


def test_ardupilot_flight_recording_is_a_flight_with_current_and_motor_interference(capsys):
    kinds = _types("ardupilot_flight")
    assert {(1, "BATTERY_STATUS"), (1, "VFR_HUD"), (1, "GLOBAL_POSITION_INT"), (255, "PARAM_SET")} <= set(kinds)
    conn = mavutil.mavlink_connection(str(RECORDINGS / "ardupilot_flight.tlog"), dialect="ardupilotmega")
    currents, armed = [], []
    while (msg := conn.recv_match(type=["SYS_STATUS", "HEARTBEAT"])) is not None:
        if msg.get_type() == "SYS_STATUS":
            currents.append(msg.current_battery / 100.0)
        elif msg.get_srcSystem() == 1:
            armed.append(bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
    assert min(currents) == 0.5 and max(currents) > 40.0
    assert armed[0] is False and any(armed) and armed[-1] is False
    meta = json.loads((RECORDINGS / "ardupilot_flight.json").read_text())
    assert meta["flight"] and all(np.linalg.norm(c["truth_motor_mg_per_a"]) > 0.5 for c in meta["compasses"])
    assert "COMPASS_MOT_X" in meta["compasses"][0]["ideal_params"]
    code = main(["replay", str(RECORDINGS / "ardupilot_flight.tlog")])
    assert code in (ExitCode.OK, ExitCode.REFUSED)
    captured = capsys.readouterr()
    assert "this is a flight log" in captured.out + captured.err

"""The mount-rotation check in whole sessions: live over TCP to the simulated vehicle, and on
replayed recordings (the recordings with a wrong rotation are checked in test_replay_recordings).

The simulated vehicle's truth says how each compass is really mounted (``orientation``) and
what its firmware is told at boot (``orientation_param``); its firmware models apply
COMPASS_ORIENTn / CAL_MAGn_ROT / the board rotation as the reference docs say.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal import events as ev
from gcs_magcal.cli import main
from gcs_magcal.logs import recording as rec
from gcs_magcal.session.machine import CalibrationSession, SessionConfig
from gcs_magcal.sim import SimVehicle
from gcs_magcal.sim.truth import generate_truth

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


@pytest.fixture(autouse=True)
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def _calibrate(sim: SimVehicle, capsys, *extra: str) -> tuple[int, dict]:
    code = main(["calibrate", f"tcp:127.0.0.1:{sim.listen_tcp()}", "--yes", "--json", *extra])
    captured = capsys.readouterr()
    return code, json.loads(captured.out)


def test_ardupilot_live_wrong_rotation_is_changed_and_a_right_one_stays(capsys):
    truth = generate_truth("ardupilot", seed=3)
    truth["compasses"][0].update(orientation=6, orientation_param=0)  # GPS puck turned, ORIENT left at 0
    truth["compasses"][2].update(orientation=14, orientation_param=14)  # set right, non-zero
    with SimVehicle("ardupilot", seed=3, truth=truth, motion="tumble", speed=8.0) as sim:
        code, report = _calibrate(sim, capsys)
        assert code == 0 and report["uploaded"] and report["verified"]
        by_index = {c["instance"]: c for c in report["compasses"]}
        wrong, right = by_index[0], by_index[2]
        assert wrong["rotation"]["in_force"]["value"] == 0 and wrong["rotation"]["found"]["words"] == "yaw 270°"
        assert wrong["rotation"]["changed"] and wrong["params"]["COMPASS_ORIENT"] == 6
        assert right["rotation"]["status"] == "confirmed" and "COMPASS_ORIENT3" not in right["params"]
        assert by_index[1]["rotation"]["status"] == "confirmed"  # the internal one, AHRS_ORIENTATION 0
        on_vehicle = sim.params
        assert on_vehicle["COMPASS_ORIENT"] == 6 and on_vehicle["COMPASS_ORIENT3"] == 14
        # the offsets written are in the body frame after the new ORIENT: the truth's ideal ones
        ideal = sim.truth["compasses"][0]["ideal_params"]
        for axis in "XYZ":
            assert on_vehicle[f"COMPASS_OFS_{axis}"] == pytest.approx(ideal[f"COMPASS_OFS_{axis}"], abs=5.0)


def test_px4_live_external_rotation_changed_internal_mismatch_reported_not_fixed(capsys):
    truth = generate_truth("px4", seed=5)
    truth["compasses"][1].update(orientation=6, orientation_param=0)  # external, CAL_MAG0_ROT 0
    truth["compasses"][0].update(orientation=2, orientation_param=-1)  # internal chip turned on the board
    with SimVehicle("px4", seed=5, truth=truth, motion="tumble", speed=8.0) as sim:
        before = sim.params
        code, report = _calibrate(sim, capsys)
        by_index = {c["instance"]: c for c in report["compasses"]}
        external, internal = by_index[1], by_index[0]
        assert external["accepted"] and external["params"]["CAL_MAG0_ROT"] == 6
        assert external["rotation"]["found"]["value"] == 6
        assert not internal["accepted"] and internal["rotation"]["found"]["value"] == 2
        assert any("SENS_BOARD_ROT" in r for r in internal["reasons"])
        assert not any(name.endswith("_ROT") for name in internal["params"])
        on_vehicle = sim.params
        assert on_vehicle["CAL_MAG0_ROT"] == 6
        assert on_vehicle["CAL_MAG1_ROT"] == before["CAL_MAG1_ROT"] == -1
        assert on_vehicle["SENS_BOARD_ROT"] == before["SENS_BOARD_ROT"]
        # PX4 subtracts its offsets before CAL_MAGn_ROT: they stay in the sensor frame
        ideal = sim.truth["compasses"][1]["ideal_params"]
        assert on_vehicle["CAL_MAG0_XOFF"] == pytest.approx(ideal["CAL_MAG0_XOFF"], abs=0.005)
        assert code == 0 and report["uploaded"]  # the accepted compass was written


def test_force_uploads_the_calibration_but_never_a_contradicted_rotation(capsys):
    truth = generate_truth("px4", seed=5)
    truth["compasses"][0].update(orientation=2, orientation_param=-1)
    with SimVehicle("px4", seed=5, truth=truth, motion="tumble", speed=8.0) as sim:
        before = sim.params
        _, report = _calibrate(sim, capsys, "--force")
        internal = next(c for c in report["compasses"] if c["instance"] == 0)
        assert internal["accepted"] and any("kept" in w for w in internal["warnings"])
        assert sim.params["SENS_BOARD_ROT"] == before["SENS_BOARD_ROT"]
        assert sim.params["CAL_MAG1_ROT"] == before["CAL_MAG1_ROT"]


def test_without_attitude_the_report_says_not_checked():
    recording = rec.scan(RECORDINGS / "ardupilot_rotation_wrong.tlog")
    session = CalibrationSession(recording.firmware, config=SessionConfig(
        compasses=frozenset(recording.instances), live_fit=False, compasses_seen=True))
    session.handle(ev.Connected("ardupilot", 0))
    session.handle(ev.ParamsRead(dict(recording.params)))
    session.feed(e for e in rec.single_events(recording) if not isinstance(e, ev.AttitudeEvent))
    session.handle(ev.StopCollect("end"))
    outcome = next(o for o in session.outcomes if o.instance == 0)
    assert not outcome.rotation.checked and "no attitude" in outcome.rotation.reason
    assert any("mount rotation not checked" in w for w in outcome.warnings)
    assert "COMPASS_ORIENT" not in outcome.params


def test_csv_fit_says_the_rotation_was_not_checked(tmp_path, capsys):
    rng = np.random.default_rng(0)
    u = rng.normal(size=(300, 3))
    samples = 48 * u / np.linalg.norm(u, axis=1, keepdims=True) + [10, -5, 20]
    path = tmp_path / "samples.csv"
    np.savetxt(path, samples, delimiter=",", header="x,y,z", comments="")
    assert main(["fit", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["rotation"]["checked"] is False
    assert main(["fit", str(path)]) == 0
    assert "mount rotation:       not checked" in capsys.readouterr().out


def test_a_plan_for_a_vehicle_told_another_mount_is_refused():
    """replay --upload: the fit is in the body frame of the recording's COMPASS_ORIENT; a vehicle
    whose ORIENT differs would apply it in another frame."""
    from gcs_magcal.replay import replay

    session, recording = replay(RECORDINGS / "ardupilot_rotation_wrong.tlog")
    assert next(o for o in session.outcomes if o.instance == 0).params["COMPASS_ORIENT"] == 6
    params = dict(recording.params)
    params["COMPASS_ORIENT"] = 6.0
    session.retarget(params)
    outcome = next(o for o in session.outcomes if o.instance == 0)
    assert not outcome.accepted and any("another mounting" in r for r in outcome.reasons)


def test_real_sitl_recording_with_the_compass_turned_is_found():
    """Real ArduCopter SITL data (recordings/no_onboard_tumble_precal.tlog): compass 0's
    readings turned as a chip mounted at yaw 270° would give them with COMPASS_ORIENT left at 0
    (raw' = R(6)ᵀ raw, the real noise, timing and attitude kept): the plan sets ORIENT to 6."""
    import dataclasses

    from gcs_magcal.firmware.rotations import lookup

    turn = lookup("ardupilot", 6).matrix.T
    recording = rec.scan(RECORDINGS / "no_onboard_tumble_precal.tlog")
    session = CalibrationSession(recording.firmware, config=SessionConfig(
        compasses=frozenset({0}), live_fit=False, compasses_seen=True))
    session.handle(ev.Connected("ardupilot", 0))
    params = dict(recording.params)
    assert "COMPASS_EXTERNAL" not in params
    params["COMPASS_EXTERNAL"] = 1.0  # SITL's compass 1 is external (the dataset's README)
    session.handle(ev.ParamsRead(params))

    def turned(events):
        for e in events:
            if isinstance(e, ev.SampleEvent) and e.sample.instance == 0:
                e = ev.SampleEvent(dataclasses.replace(e.sample, raw_ut=turn @ e.sample.raw_ut,
                                                       streamed_ut=turn @ e.sample.streamed_ut))
            yield e

    session.feed(turned(rec.single_events(recording)))
    session.handle(ev.StopCollect("end"))
    (outcome,) = session.outcomes
    assert outcome.rotation.status == "found" and outcome.rotation.found.value == 6, outcome.rotation.reason
    assert outcome.rotation.in_force.value == 0 and outcome.params["COMPASS_ORIENT"] == 6, outcome.reasons
    assert outcome.rotation.best_rms_deg() < 1.5

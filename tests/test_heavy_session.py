"""The heavy flow end to end: a vehicle that cannot be turned over, over a real loopback socket.

The simulated vehicle (motion "heavy": it follows its pilot but never tilts more than 30°) runs at
8× speed; its current soft-iron matrix is stale, as on a vehicle whose soft iron has changed.
The session runs in heavy mode exactly as ``calibrate --heavy`` does (SessionRunner, TCP, the
coach's tilt mode), with the simulated pilot turning the vehicle toward each advised attitude as
``demo`` does. It must end on the coach's own "done", pass the gate, upload, verify, and land
near the simulator's truth. A recording of a yaw-only vehicle, replayed in heavy mode, is refused
with the reason in the heavy vehicle's own terms.
"""

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal.attitude import q_to_matrix
from gcs_magcal.calibration import Calibration
from gcs_magcal.errors import ExitCode
from gcs_magcal.report import level_heading_error_deg
from gcs_magcal.session.machine import SessionConfig, State
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.sim import SimVehicle

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


def truth_of(entry: dict) -> Calibration:
    cal = entry["calibration"]
    return Calibration(np.asarray(cal["offset_ut"]), np.asarray(cal["matrix"]), cal["field_strength_ut"])


@pytest.mark.timeout(120)
def test_heavy_calibration_reaches_done_uploads_and_verifies(tmp_path):
    targets = []
    with SimVehicle("ardupilot", seed=0, motion="heavy", speed=8.0) as sim:
        port = sim.listen_tcp()

        def pilot(advice):
            if advice.target_q is not None:
                targets.append(advice.target_q)
                sim.set_target_attitude(advice.target_q)

        config = SessionConfig(heavy=True, compasses=frozenset({2}), max_collect_s=240.0)
        options = LiveOptions(url=f"tcp:127.0.0.1:{port}", config=config, yes=True, sessions_dir=tmp_path)
        result = SessionRunner(options, out=io.StringIO(), advice_observers=[pilot]).run()
        truth = {c["instance"]: c for c in sim.truth["compasses"]}
        field_ned = np.asarray(sim.truth["field_ned_ut"])
        on_vehicle = sim.params

    session, report = result.session, result.report
    assert session.state is State.DONE, session.failure
    ended = next(t for t in session.transitions if t.old == "collect")
    assert ended.reason == "the coach says every compass is covered"  # not the time limit
    assert report["uploaded"] is True and report["verified"] is True and result.exit_code == 0
    (entry,) = report["compasses"]
    assert entry["accepted"], entry["reasons"]
    assert any(w.startswith("yaw-and-tilt: the samples determined") for w in entry["warnings"])
    fit = session.fits[2]
    true = truth_of(truth[2])
    error_ut = fit.calibration.offset - true.offset
    # x, y (what a level heading needs) within 1 µT; z, the direction a 30° tilt pins least,
    # within the fit's own 3σ
    assert np.abs(error_ut[:2]).max() < 1.0, error_ut
    assert abs(error_ut[2]) < 0.5 + 3 * fit.offset_std[2], (error_ut, fit.offset_std)
    # the coach stopped on the fit's own heading uncertainty, and the truth agrees
    assert fit.heading_error_deg <= 0.5
    assert level_heading_error_deg(true, fit.calibration, field_ned) < 1.0
    # what was uploaded is what the report says, and the pilot was never asked to tip it over
    for name, value in entry["params"].items():
        assert on_vehicle[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
    tilts = [math.degrees(math.acos(np.clip(q_to_matrix(q)[2, 2], -1, 1))) for q in targets]
    assert targets and max(tilts) <= 30.5


def test_a_yaw_only_recording_in_heavy_replay_is_refused_for_coverage(capsys):
    from gcs_magcal.cli import main

    code = main(["replay", str(RECORDINGS / "ardupilot_yaw_heavy.tlog"), "--heavy", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == ExitCode.REFUSED  # nothing passed the gate
    for entry in report["compasses"]:
        assert not entry["accepted"]
        # the vehicle only swayed ±8°: too little even of what a 30° tilt reaches, and it says so
        assert any("sections a vehicle can reach by yaw with tilts up to 30°" in r for r in entry["reasons"])
        assert not any("upside down" in r for r in entry["reasons"])
        assert any(w.startswith("yaw-and-tilt:") for w in entry["warnings"])

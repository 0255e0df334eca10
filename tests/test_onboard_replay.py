"""Replay of real-firmware tlogs where the autopilot's own calibrator ran (recordings/, copied from
shared/datasets/ardupilot-sitl and px4-sitl; their sidecar JSON holds the truth, for the tests only).

* ``onboard_accept_tumble``: ArduCopter 4.7.0-dev; the onboard result is accepted mid-log, so the
  calibration in force changes at the accept and the vehicle sends PARAM_VALUE for every COMPASS_*.
* ``onboard_poses_noisy``: the built-in poses, noise 5 mG, scaling 1.03; the result is not accepted.
* ``px4_onboard_cal_protocol``: PX4 main; attempt 1 fails by itself, attempt 2 is cancelled (two
  ACKs), and PX4's placeholder MAG_CAL_REPORTs (SUCCESS, fitness 0) are no result.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal import events as ev
from gcs_magcal.errors import ExitCode

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
ACCEPT = RECORDINGS / "onboard_accept_tumble.tlog"
NOISY = RECORDINGS / "onboard_poses_noisy.tlog"
PX4 = RECORDINGS / "px4_onboard_cal_protocol.tlog"


def sidecar(path: Path) -> dict:
    return json.loads(path.with_suffix(".json").read_text())


def replay_json(path: Path, capsys) -> dict:
    from gcs_magcal.cli import main

    code = main(["replay", str(path), "--json"])
    captured = capsys.readouterr()
    assert code in (ExitCode.OK, ExitCode.REFUSED), captured.err
    return json.loads(captured.out)


@pytest.fixture(scope="module")
def accept_report():
    from gcs_magcal.replay import replay
    from gcs_magcal.report import build_report

    session, recording = replay(ACCEPT)
    return session, build_report(recording.autopilot, session.outcomes, field_ned_ut=session.field_ned_ut,
                                 firmware=session.firmware_info())


def test_accepted_onboard_result_beside_ours(accept_report):
    """The firmware's own numbers (README: fitness 1.094, ofs (−150.03, 80.20, 220.19) mG) in our convention."""
    _, report = accept_report
    meta = sidecar(ACCEPT)
    for entry, true in zip(report["compasses"], meta["compasses"], strict=True):
        onboard, rep = entry["onboard"], true["onboard_report"]
        assert onboard["status"] == "success" and onboard["accepted"]
        assert onboard["fitness"] == pytest.approx(rep["fitness"], abs=1e-4)
        ofs = [rep["ofs_x"], rep["ofs_y"], rep["ofs_z"]]
        # ArduPilot adds OFS: our b is −OFS, in µT
        np.testing.assert_allclose(onboard["offset_ut"], -np.asarray(ofs) / 10, atol=1e-5)
        suffix = "" if entry["instance"] == 0 else str(entry["instance"] + 1)
        assert [onboard["params"][f"COMPASS_OFS{suffix}_{a}"] for a in "XYZ"] == pytest.approx(ofs, abs=1e-3)
        sf = rep["scale_factor"]
        np.testing.assert_allclose(np.diag(onboard["matrix"]), np.array([rep["diag_x"], rep["diag_y"],
                                                                         rep["diag_z"]]) * sf, rtol=1e-6)
        assert onboard["matrix"][0][2] == pytest.approx(rep["offdiag_y"] * sf, rel=1e-5)
        assert (onboard["orientation"]["old"], onboard["orientation"]["new"]) == (0, 0)
        # the two agree: a fraction of a µT apart, a fraction of a degree in heading
        assert onboard["difference_ut"] < 0.1 and onboard["heading_error_deg"] < 0.3
    first = report["compasses"][0]["onboard"]
    assert first["fitness"] == pytest.approx(1.094, abs=5e-4)
    assert first["params"]["COMPASS_OFS_X"] == pytest.approx(-150.03, abs=0.005)


def test_our_offsets_match_the_truth_across_the_accept(accept_report):
    """Within 1 mG (0.1 µT) of the injected error: the wrong calibration in force before the accept and
    the onboard one after it are each un-applied at their own samples."""
    _, report = accept_report
    for entry, true in zip(report["compasses"], sidecar(ACCEPT)["compasses"], strict=True):
        assert entry["accepted"], entry["reasons"]
        err = np.abs(np.subtract(entry["offset_ut"], true["calibration"]["offset_ut"]))
        assert np.all(err < 0.1), (entry["instance"], err)


def test_samples_after_the_accept_are_unapplied_with_the_new_calibration(accept_report):
    """After DO_ACCEPT_MAG_CAL the stream carries the onboard correction; un-applied with it, those
    samples sit on the same sphere as the rest (with the old one they would be ~2 µT off)."""
    from gcs_magcal.logs.recording import scan, single_events

    session, _ = accept_report
    ours = session.fits[0].calibration
    after, accepted_at = [], None
    for event in single_events(scan(ACCEPT)):
        if isinstance(event, ev.OnboardEvent) and event.kind == "accepted":
            accepted_at = event.time_us
        elif accepted_at is not None and isinstance(event, ev.SampleEvent) and event.sample.instance == 0:
            after.append(event.sample.raw_ut)
    assert accepted_at is not None and len(after) > 50
    error = np.abs(np.linalg.norm(ours.correct(np.asarray(after[2:])), axis=1) - ours.field_strength)
    assert np.max(error) < 0.5  # the first sample after the accept mixes both: the robust fit drops it


def test_noisy_poses_onboard_not_accepted_and_our_offsets(capsys):
    report = replay_json(NOISY, capsys)
    meta = sidecar(NOISY)
    for entry, true in zip(report["compasses"], meta["compasses"], strict=True):
        onboard = entry["onboard"]
        assert onboard["status"] == "success" and not onboard["accepted"]
        assert onboard["fitness"] == pytest.approx(true["onboard_report"]["fitness"], abs=1e-4)
        err = np.abs(np.subtract(entry["offset_ut"], true["calibration"]["offset_ut"]))
        assert np.all(err < 0.1), (entry["instance"], err)
    assert report["firmware"]["name"] == "ardupilot"


def test_px4_attempts_and_placeholders(capsys):
    from gcs_magcal.replay import replay

    report = replay_json(PX4, capsys)
    entry, silent = report["compasses"]  # SIH has one magnetometer; CAL_MAG1 is listed but silent
    assert silent["silent"] and "onboard" not in silent
    assert entry["device_id"] == 197388  # the placeholder reports still name the slot's sensor
    onboard = entry["onboard"]
    assert [a["outcome"] for a in onboard["attempts"]] == ["failed", "cancelled"]
    assert "requires rotation" in onboard["attempts"][0]["reason"]
    assert onboard["offset_ut"] is None and onboard["fitness"] is None and not onboard["accepted"]
    session, _ = replay(PX4)
    got = [e.kind for e in session.onboard.events]
    assert got.count("started") == 2 and "report" not in got
    assert "refused" not in got  # the TEMPORARILY_REJECTED after the cancel is not a failure
    assert session.onboard.results == {}


def test_human_report_shows_the_comparison_in_80_columns(capsys):
    from gcs_magcal.cli import main

    assert main(["replay", str(ACCEPT)]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "onboard        success, fitness 1.09 mG, accepted" in out
    onboard_lines = [line for line in out.splitlines() if line.startswith(("  onboard", "  heading  ", "  verdict"))]
    assert onboard_lines and all(len(line) <= 78 for line in onboard_lines)

"""The report: DESIGN.md's JSON keys, the "before" heading error, and the human text."""

import json
import math
from pathlib import Path

import numpy as np

from gcs_magcal.calibration import Calibration
from gcs_magcal.replay import replay
from gcs_magcal.report import build_report, format_report, level_heading_error_deg

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
DESIGN_KEYS = {"instance", "device_id", "samples", "coverage", "model", "offset_ut", "matrix", "field_strength_ut",
               "residual_rms_ut", "offset_std_ut", "heading_error_deg", "params", "accepted", "reasons"}


def test_level_heading_error_of_a_hard_iron_offset():
    # 20 µT horizontal field; an uncorrected 5 µT offset along x turns the heading by up to asin(5/20)
    field_ned = np.array([20.0, 0.0, 40.0])
    truth = Calibration(np.zeros(3), np.eye(3), float(np.linalg.norm(field_ned)))
    assert level_heading_error_deg(truth, truth, field_ned) < 1e-9
    offset_kept = Calibration(np.array([5.0, 0.0, 0.0]), np.eye(3), truth.field_strength)
    expected = math.degrees(math.asin(5.0 / 20.0))
    assert abs(level_heading_error_deg(truth, offset_kept, field_ned, step_deg=0.25) - expected) < 0.05
    # a vertical offset does not turn a level vehicle's heading
    vertical = Calibration(np.array([0.0, 0.0, 5.0]), np.eye(3), truth.field_strength)
    assert level_heading_error_deg(truth, vertical, field_ned) < 1e-9


def test_json_report_has_the_public_keys_and_truth_extras():
    session, recording = replay(RECORDINGS / "ardupilot_dataflash.bin")
    truth = json.loads((RECORDINGS / "ardupilot_dataflash.json").read_text())
    for outcome, true in zip(session.outcomes, truth["compasses"], strict=True):
        outcome.truth = {"offset_ut": true["calibration"]["offset_ut"], "matrix": true["calibration"]["matrix"],
                         "params": {}}
    report = build_report(recording.autopilot, session.outcomes, field_ned_ut=session.field_ned_ut,
                          uploaded=False, verified=False)
    report = json.loads(json.dumps(report))  # plain JSON, no numpy left inside
    assert report["autopilot"] == "ardupilot" and report["uploaded"] is False and report["verified"] is False
    for entry in report["compasses"]:
        assert set(entry) >= DESIGN_KEYS
        assert np.shape(entry["matrix"]) == (3, 3) and len(entry["offset_ut"]) == 3
        assert 0 < entry["offset_error_ut"] < 0.1
        # the current calibration is far off on these compasses; the new one predicts far better
        assert entry["before"]["heading_error_deg"] > 3 * entry["heading_error_deg"]


def test_human_report_fits_80_columns_and_shows_the_plan():
    session, recording = replay(RECORDINGS / "ardupilot_dataflash.bin")
    text = format_report(build_report(recording.autopilot, session.outcomes, field_ned_ut=session.field_ned_ut))
    assert max(len(line) for line in text.splitlines()) <= 80
    assert "heading error" in text and "now →" in text and "parameter plan (old → new)" in text
    assert "COMPASS_OFS3_Z" in text and "ACCEPTED" in text

"""``gcs-magcal demo --json`` end to end in a subprocess, both firmwares, numbers against truth."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest


@pytest.mark.parametrize("autopilot, n_compasses", [("ardupilot", 3), ("px4", 2)])
def test_demo_json_beside_truth(autopilot, n_compasses, tmp_path):
    env = dict(os.environ, GCS_MAGCAL_SESSIONS_DIR=str(tmp_path / "sessions"),
               GCS_MAGCAL_BACKUP_DIR=str(tmp_path / "backups"), RERUN_ANALYTICS="false")
    proc = subprocess.run([sys.executable, "-m", "gcs_magcal.cli", "demo", "--autopilot", autopilot, "--json",
                           "--speed", "4"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)  # stdout holds the report and nothing else
    assert report["autopilot"] == autopilot
    assert report["uploaded"] is True and report["verified"] is True
    assert len(report["compasses"]) >= n_compasses
    for entry in report["compasses"]:
        truth = entry["truth"]
        assert entry["accepted"], entry["reasons"]
        assert entry["offset_error_ut"] == pytest.approx(
            np.linalg.norm(np.subtract(entry["offset_ut"], truth["offset_ut"])))
        assert entry["offset_error_ut"] < 0.5
        np.testing.assert_allclose(entry["matrix"], truth["matrix"], atol=0.02)
        assert entry["heading_error_deg"] < 1.0
        assert set(truth["params"]) >= set(entry["params"]) - {n for n in entry["params"] if "SCALE" in n}
    assert "Result beside the simulator's truth" in proc.stderr

"""A session's own tlog replays to the same calibration; ``replay --upload`` goes through the gate."""

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal.cli import main
from gcs_magcal.sim import SimVehicle

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


@pytest.fixture(autouse=True)
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def test_session_tlog_replays_and_uploads_to_the_same_vehicle(capsys, tmp_path):
    with SimVehicle("ardupilot", seed=8, motion="tumble", speed=10.0) as sim:
        before = sim.params
        truth = {c["instance"]: c["calibration"]["offset_ut"] for c in sim.truth["compasses"]}
        # no --yes and no terminal to ask on: the report is made, nothing is written
        assert main(["calibrate", f"tcp:127.0.0.1:{sim.listen_tcp()}", "--json"]) == 0
        live = json.loads(capsys.readouterr().out)
        assert live["uploaded"] is False and sim.params == before
    tlog = Path(live["tlog"])

    assert main(["replay", str(tlog), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["format"] == "tlog"
    for a, b in zip(live["compasses"], replayed["compasses"], strict=True):
        assert a["instance"] == b["instance"] and a["device_id"] == b["device_id"]
        assert np.linalg.norm(np.subtract(b["offset_ut"], truth[b["instance"]])) < 0.5
        np.testing.assert_allclose(a["offset_ut"], b["offset_ut"], atol=0.3)

    with SimVehicle("ardupilot", seed=8, motion="still", speed=10.0) as sim:
        code = main(["replay", str(tlog), "--upload", f"tcp:127.0.0.1:{sim.listen_tcp()}", "--yes", "--json"])
        captured = capsys.readouterr()
        assert code == 0, captured.err[-2000:]
        report = json.loads(captured.out)
        assert report["uploaded"] is True and report["verified"] is True
        for entry in report["compasses"]:
            for name, value in entry["params"].items():
                assert sim.params[name] == pytest.approx(value, rel=1e-5, abs=1e-6)


def test_upload_to_a_vehicle_with_other_compasses_is_refused(capsys):
    with SimVehicle("ardupilot", seed=1, motion="still", speed=10.0) as sim:
        before = sim.params
        code = main(["replay", str(RECORDINGS / "ardupilot_dataflash.bin"), "--upload",
                     f"tcp:127.0.0.1:{sim.listen_tcp()}", "--yes", "--json"])
        captured = capsys.readouterr()
        assert sim.params == before
    assert code == 1
    report = json.loads(captured.out)
    assert report["uploaded"] is False
    assert all(not c["accepted"] and any("another compass" in r for r in c["reasons"]) for c in report["compasses"])

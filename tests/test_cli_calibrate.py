"""``gcs-magcal calibrate`` against the simulated vehicle over real UDP and TCP sockets.

The vehicle tumbles by itself (motion "tumble", 8× speed); the command runs unattended (--yes)
and its JSON report is checked against the simulator's truth, then the vehicle's own parameters
are checked against the report: the upload really happened, with the values reported.
"""

import json

import numpy as np
import pytest

from gcs_magcal.cli import main
from gcs_magcal.sim import SimVehicle


@pytest.fixture(autouse=True)
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def check_against_truth(report: dict, sim: SimVehicle) -> None:
    truth = {c["instance"]: c for c in sim.truth["compasses"]}
    assert report["uploaded"] is True and report["verified"] is True
    assert sorted(c["instance"] for c in report["compasses"]) == sorted(truth)
    on_vehicle = sim.params
    for entry in report["compasses"]:
        true = truth[entry["instance"]]
        assert entry["accepted"], entry["reasons"]
        assert entry["device_id"] == true["device_id"]
        offset_error = np.linalg.norm(np.subtract(entry["offset_ut"], true["calibration"]["offset_ut"]))
        assert offset_error < 0.5
        np.testing.assert_allclose(entry["matrix"], true["calibration"]["matrix"], atol=0.02)
        for name, value in entry["params"].items():
            assert on_vehicle[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name


@pytest.mark.parametrize("transport", ["tcp", "udp"])
def test_calibrate_ardupilot_over_a_real_socket(transport, capsys, tmp_path):
    with SimVehicle("ardupilot", seed=3, motion="tumble", speed=8.0) as sim:
        before = sim.params
        url = (f"tcp:127.0.0.1:{sim.listen_tcp()}" if transport == "tcp"
               else f"udpout:127.0.0.1:{sim.listen_udp()}")
        code = main(["calibrate", url, "--yes", "--json"])
        captured = capsys.readouterr()
        report = json.loads(captured.out)
        assert code == 0, captured.err
        check_against_truth(report, sim)
        assert any(sim.params[k] != before[k] for k in report["compasses"][0]["params"])
    tlog = tmp_path / "sessions"
    (folder,) = list(tlog.iterdir())
    assert (folder / "session.tlog").stat().st_size > 10_000
    assert json.loads((folder / "report.json").read_text())["compasses"] == report["compasses"]
    assert list((tmp_path / "backups").glob("*.param")), "a backup must exist before any write"


def test_calibrate_one_px4_compass_leaves_the_other_alone(capsys):
    with SimVehicle("px4", seed=5, motion="tumble", speed=8.0) as sim:
        before = sim.params
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        code = main(["calibrate", url, "--compass", "1", "--yes", "--json"])
        captured = capsys.readouterr()
        assert code == 0, captured.err
        report = json.loads(captured.out)
        assert [c["instance"] for c in report["compasses"]] == [1]
        entry = report["compasses"][0]
        true = next(c for c in sim.truth["compasses"] if c["instance"] == 1)
        assert np.linalg.norm(np.subtract(entry["offset_ut"], true["calibration"]["offset_ut"])) < 0.5
        # the simulated PX4 keeps this sensor in another CAL_MAGk than its stream index: the plan
        # must still name the slot whose CAL_MAGk_ID is this sensor's device id
        assert entry["device_id"] == true["device_id"]
        assert set(entry["params"]) == set(true["ideal_params"])
        # PX4 subtracts CAL_MAGn_xOFF in gauss: XOFF = b / 100 (a sign flip would double the error)
        slot = next(n for n in entry["params"] if n.endswith("_XOFF"))
        assert sim.params[slot] == pytest.approx(true["calibration"]["offset_ut"][0] / 100.0, abs=0.005)
        untouched = [n for n in before if n.startswith("CAL_MAG") and n not in entry["params"]]
        assert untouched and all(sim.params[n] == before[n] for n in untouched)


def test_no_vehicle_is_one_sentence_and_exit_code_3(capsys, tmp_path):
    code = main(["calibrate", "tcp:127.0.0.1:9", "--yes"])
    err = capsys.readouterr().err
    assert code == 3
    assert err.startswith("error: ") and "Traceback" not in err and "try:" in err
    assert not any((tmp_path / "sessions").glob("*/*"))  # no empty session folder left behind

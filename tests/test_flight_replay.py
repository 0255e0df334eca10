"""``gcs-magcal replay FLIGHT.tlog --flight`` on a real ArduPilot SITL flight (recordings/
flight_box_B_trim.tlog: EKF3 heading pulled up to 73° off by 450 mG of motor interference,
SIMSTATE and the SIM_* truth left out of the copy; ideal parameters in its JSON)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal.cli import main

RECORDINGS = Path(__file__).resolve().parent.parent / "recordings"
FLIGHT = RECORDINGS / "flight_box_B_trim.tlog"


@pytest.fixture(scope="module")
def flight_report(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("flight") / "report.json"
    import contextlib

    with open(out, "w") as f, contextlib.redirect_stdout(f):
        code = main(["replay", str(FLIGHT), "--flight", "--json"])
    assert code == 0
    return json.loads(out.read_text())


def test_flight_fit_recovers_the_ideal_parameters(flight_report: dict):
    ideal = json.loads(FLIGHT.with_suffix(".json").read_text())["ideal_compass1"]
    c = flight_report["compasses"][0]
    assert c["accepted"], c["reasons"]
    p = c["params"]
    ofs = np.array([p[f"COMPASS_OFS_{a}"] for a in "XYZ"])
    assert np.linalg.norm(ofs - ideal["COMPASS_OFS"]) < 8.0  # mG (the tlog's streams are not sampled together)
    mot = np.array([p[f"COMPASS_MOT_{a}"] for a in "XYZ"])
    # COMPASS_MOT = −SIM_MAG_MOT: a sign error would double the interference
    assert np.linalg.norm(mot - ideal["COMPASS_MOT"]) < 0.05 * np.linalg.norm(ideal["COMPASS_MOT"])
    assert p["COMPASS_MOTCT"] == 2
    scale = p["COMPASS_SCALE"]
    dia = np.array([p[f"COMPASS_DIA_{a}"] for a in "XYZ"]) * scale
    odi = np.array([p[f"COMPASS_ODI_{a}"] for a in "XYZ"]) * scale
    assert np.max(np.abs(dia - ideal["COMPASS_DIA"])) < 0.02
    assert np.max(np.abs(odi - ideal["COMPASS_ODI"])) < 0.02


def test_flight_report_says_what_was_left_out_and_the_field(flight_report: dict):
    c = flight_report["compasses"][0]
    motor = c["motor"]
    assert motor["type"] == "current"
    assert set(motor["params"]) == {"COMPASS_MOT_X", "COMPASS_MOT_Y", "COMPASS_MOT_Z", "COMPASS_MOTCT"}
    assert motor["excluded"]["near the ground"] > 0 and motor["excluded"]["angular rate"] > 0
    assert abs(motor["inclination_deg"] - motor["inclination_igrf_deg"]) < 1.0
    assert flight_report["flight"]["is_flight"] and flight_report["flight"]["climbed_m"] > 50
    # the calibration in force is ~180° wrong at hover current (uncompensated interference)
    assert c["before"]["heading_error_deg"] > 90 and c["heading_error_deg"] < 1.0


def test_plain_replay_of_a_flight_log_points_to_flight(capsys: pytest.CaptureFixture[str]):
    main(["replay", str(FLIGHT)])
    assert "this is a flight log; --flight calibrates from it" in capsys.readouterr().out


def test_flight_upload_waits_for_disarm_then_writes_the_motor_compensation(capsys, tmp_path, monkeypatch):
    """replay --flight --upload, over TCP to the simulated vehicle the recording was made on (seed
    10: the same compasses), armed: the write waits, nothing changes while it is armed, and 2 s
    after the tool says it waits the pilot disarms; then the plan (COMPASS_MOT with COMPASS_MOTCT
    2) is backed up, written and verified."""
    import io
    import threading

    from gcs_magcal.sim import SimVehicle

    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))
    recording = RECORDINGS / "ardupilot_flight.tlog"
    with SimVehicle("ardupilot", seed=10, motion="still", speed=10.0) as sim:
        sim.armed = True
        before = sim.params
        written_while_armed: list[str] = []
        stop = threading.Event()
        timers = [threading.Timer(90.0, setattr, (sim, "armed", False))]  # never hang: the asserts fail

        class Pilot(io.StringIO):  # reads the screen; disarms 2 s after the tool says it waits
            def write(self, text: str) -> int:
                if "waiting for disarm to write" in text and len(timers) == 1:
                    timers.append(threading.Timer(2.0, setattr, (sim, "armed", False)))
                    timers[-1].start()
                return super().write(text)

        def watch_writes() -> None:
            while not stop.wait(0.02):
                armed, now = sim.armed, sim.params
                written_while_armed.extend(k for k in now if armed and now[k] != before.get(k))

        watcher = threading.Thread(target=watch_writes, daemon=True)
        watcher.start()
        timers[0].start()
        screen = Pilot()
        monkeypatch.setattr("sys.stderr", screen)
        try:
            code = main(["replay", str(recording), "--flight", "--upload", f"tcp:127.0.0.1:{sim.listen_tcp()}",
                         "--yes", "--json"])
        finally:
            for timer in timers:
                timer.cancel()
            stop.set()
            watcher.join(1.0)
            monkeypatch.undo()
        after = sim.params
    out = capsys.readouterr().out
    err = screen.getvalue()
    assert code == 0, err[-3000:]
    assert written_while_armed == []
    waiting, writing = err.find("waiting for disarm to write"), err.find("writing parameters")
    assert 0 <= waiting < writing, err[-3000:]
    report = json.loads(out)
    assert report["uploaded"] is True and report["verified"] is True
    assert report["flight"]["motor_input"] == "current"
    assert after["COMPASS_MOTCT"] == 2.0
    truth = json.loads(recording.with_suffix(".json").read_text())["compasses"]
    for c, t in zip(report["compasses"], truth, strict=True):
        assert c["accepted"], c["reasons"]
        for name, value in c["params"].items():
            assert after[name] == pytest.approx(value, abs=1e-3)  # what the vehicle now holds
        mot = np.array([after[k] for k in sorted(t["ideal_params"]) if "MOT" in k])
        want = np.array([v for k, v in sorted(t["ideal_params"].items()) if "MOT" in k])
        assert np.linalg.norm(mot - want) < 0.15 * np.linalg.norm(want)  # a flipped sign would fail
    assert list((tmp_path / "backups").rglob("*.param"))


def test_flight_upload_is_refused_for_another_vehicles_compasses(capsys, tmp_path, monkeypatch):
    """The flight fit is judged again for the vehicle at URL: the SITL flight's compasses are not
    the simulated vehicle's (other device ids), so nothing is written."""
    from gcs_magcal.sim import SimVehicle

    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))
    with SimVehicle("ardupilot", seed=1, motion="still", speed=10.0) as sim:
        before = sim.params
        code = main(["replay", str(FLIGHT), "--flight", "--upload",
                     f"tcp:127.0.0.1:{sim.listen_tcp()}", "--yes", "--json"])
        after = sim.params
    captured = capsys.readouterr()
    assert after == before
    assert code == 1, captured.err[-2000:]
    report = json.loads(captured.out)
    assert report["uploaded"] is False
    assert not any(c["accepted"] for c in report["compasses"])
    first = report["compasses"][0]  # the trim's only compass with readings
    assert any("device 97539: this calibration belongs to another compass" in r for r in first["reasons"])


def test_vehicle_state_of_the_flight_and_of_a_bench_log():
    from gcs_magcal.logs.recording import scan
    from gcs_magcal.session.flight import read_vehicle_state

    state = read_vehicle_state(scan(FLIGHT))
    assert state.is_flight and state.climbed_m > 60
    assert 40 < state.current_a.values.max() < 50  # BATTERY_STATUS cA → A
    # the current's times are boot times (from the receive clock): inside the attitude's span
    assert 0 < state.current_a.time_s[0] < state.current_a.time_s[-1] < 300
    bench = read_vehicle_state(scan(RECORDINGS / "ardupilot_dataflash.bin"))
    assert not bench.is_flight


def test_receive_clock_maps_to_boot_time_across_a_reboot():
    from gcs_magcal.session.flight import _clock_map

    pairs = np.array([[100.0, 50.0], [101.0, 51.0], [102.0, 0.5], [103.0, 1.5]])  # reboot at 102 s
    to_boot = _clock_map(pairs)
    np.testing.assert_allclose(to_boot(np.array([102.5, 103.0])), [1.0, 1.5])


def test_the_simulators_flight_gives_its_own_truth_back(tmp_path: Path):
    """recordings/ardupilot_flight.tlog: the simulated vehicle's 'flight' motion (written
    independently of the tool's firmware code) with interference on three compasses. COMPASS_MOT
    comes back with the truth's sign and size on each, the offsets within the fit's own 4σ."""
    import contextlib

    sim = RECORDINGS / "ardupilot_flight.tlog"
    truth = json.loads(sim.with_suffix(".json").read_text())["compasses"]
    out = tmp_path / "report.json"
    with open(out, "w") as f, contextlib.redirect_stdout(f):
        assert main(["replay", str(sim), "--flight", "--json"]) == 0
    for c, t in zip(json.loads(out.read_text())["compasses"], truth, strict=True):
        assert c["accepted"], c["reasons"]
        ideal = t["ideal_params"]
        mot = np.array([v for k, v in c["params"].items() if "_MOT" in k and "MOTCT" not in k])
        want = np.array([v for k, v in ideal.items() if "MOT" in k])
        assert mot @ want > 0.9 * want @ want and np.linalg.norm(mot - want) < 0.15 * np.linalg.norm(want)
        ofs = np.array([v for k, v in c["params"].items() if "_OFS" in k])
        want_ofs = np.array([v for k, v in ideal.items() if "OFS" in k])
        assert np.all(np.abs(ofs - want_ofs) < 4 * 10 * np.array(c["offset_std_ut"]) + 3.0)


def test_flight_on_a_bench_tumble_is_refused_with_the_reason(capsys: pytest.CaptureFixture[str]):
    code = main(["replay", str(RECORDINGS / "ardupilot_3compass_tumble.tlog"), "--flight", "--compass", "0"])
    out = capsys.readouterr().out
    assert code != 0
    assert "usable for a flight fit" in out and "angular" in out and "without --flight" in out

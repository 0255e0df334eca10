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


def test_flight_with_upload_is_refused_until_the_writer_waits_for_disarm(capsys: pytest.CaptureFixture[str]):
    assert main(["replay", str(FLIGHT), "--flight", "--upload", "udp:127.0.0.1:1"]) != 0
    assert "--flight does not upload yet" in capsys.readouterr().err


def test_vehicle_state_of_the_flight_and_of_a_bench_log():
    from gcs_magcal.session.flight import read_vehicle_state
    from gcs_magcal.session.recording import scan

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

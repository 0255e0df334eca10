"""No compass parameter is written to an armed vehicle: ``write_plan`` (calibrate, replay --upload,
restore) refuses while the autopilot's HEARTBEAT has MAV_MODE_FLAG_SAFETY_ARMED, before the
backup and the first PARAM_SET. The simulated vehicle is armed the way a ground station arms a
real one (MAV_CMD_COMPONENT_ARM_DISARM over the link, real TCP sockets).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from test_upload_sim import FAST, assert_vehicle_holds, ideal_plan, vehicle

from gcs_magcal.cli import main
from gcs_magcal.errors import ExitCode
from gcs_magcal.session.machine import SessionConfig
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.sim import SimVehicle
from gcs_magcal.upload.armed import VehicleArmedError, refuse_if_armed, vehicle_armed
from gcs_magcal.upload.journal import find_interrupted
from gcs_magcal.upload.writer import write_plan

pytestmark = pytest.mark.timeout(120)

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_RESULT_ACCEPTED = 0
RECORDINGS = Path(__file__).resolve().parent.parent / "recordings"


@pytest.fixture(autouse=True)
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def arm(link, on: bool = True) -> None:
    assert link.command_long(MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if on else 0.0,)) == MAV_RESULT_ACCEPTED
    assert vehicle_armed(link) is on


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_write_plan_refuses_an_armed_vehicle_before_the_backup_and_writes_once_disarmed(tmp_path, autopilot):
    with vehicle(autopilot, speed=4.0) as (sim, link, _):
        params = link.params.fetch_all()
        before = sim.params
        plan = ideal_plan(sim, link, params, instances={0})
        assert any(c.changed for c in plan.changes)
        arm(link)
        with pytest.raises(VehicleArmedError) as err:
            write_plan(link, plan, backup_dir=tmp_path, timing=FAST)
        assert "ARMED" in str(err.value) and "no compass parameter was written" in str(err.value)
        assert "disarm" in err.value.hint
        assert_vehicle_holds(sim, {n: before[n] for n in plan.names})
        assert list(tmp_path.iterdir()) == []  # no backup, no journal: refused before either
        arm(link, False)
        report = write_plan(link, plan, backup_dir=tmp_path, timing=FAST)
        assert report.ok, report.summary()
        assert_vehicle_holds(sim, plan.new_values)
        assert find_interrupted(tmp_path) == []


def test_unknown_arming_state_is_refused_too():
    with vehicle("ardupilot") as (sim, link, _):
        sim.stop()  # the vehicle goes silent: no heartbeat says it is disarmed
        with pytest.raises(VehicleArmedError, match="cannot be told whether it is armed"):
            refuse_if_armed(link, timeout_s=1.5)


def test_restore_refuses_an_armed_vehicle_before_asking(tmp_path, capsys, monkeypatch):
    with vehicle("ardupilot", speed=4.0) as (sim, link, url):
        before = sim.params
        backup = tmp_path / "b.param"
        backup.write_text("COMPASS_OFS_X,-123.5\nCOMPASS_OFS_Y,77\n")
        arm(link)
        # no --yes and no terminal: the refusal comes first, not the question
        monkeypatch.setattr("sys.stdin.isatty", lambda: False, raising=False)
        assert main(["restore", url, str(backup), "--backup-dir", str(tmp_path / "pre")]) == ExitCode.UPLOAD
        err = capsys.readouterr().err
        assert "ARMED" in err and "disarm" in err and "--yes" not in err
        assert main(["restore", url, str(backup), "--yes", "--backup-dir", str(tmp_path / "pre")]) == ExitCode.UPLOAD
        assert "ARMED" in capsys.readouterr().err
        assert_vehicle_holds(sim, {n: before[n] for n in ("COMPASS_OFS_X", "COMPASS_OFS_Y")})
        assert not (tmp_path / "pre").exists()
        arm(link, False)
        assert main(["restore", url, str(backup), "--yes", "--backup-dir", str(tmp_path / "pre")]) == ExitCode.OK
        assert_vehicle_holds(sim, {"COMPASS_OFS_X": -123.5, "COMPASS_OFS_Y": 77.0})


def test_replay_upload_to_an_armed_vehicle_is_refused(capsys, tmp_path):
    with SimVehicle("ardupilot", seed=0, motion="still", speed=10.0) as sim:  # the recording's vehicle
        sim.armed = True
        before = sim.params
        code = main(["replay", str(RECORDINGS / "ardupilot_3compass_tumble.tlog"), "--upload",
                     f"tcp:127.0.0.1:{sim.listen_tcp()}", "--yes", "--json"])
        captured = capsys.readouterr()
        assert sim.params == before
    assert code == ExitCode.UPLOAD, captured.out[-2000:]
    report = json.loads(captured.out)
    assert report["uploaded"] is False and any(c["accepted"] for c in report["compasses"])
    assert "ARMED" in captured.err and "disarm" in captured.err
    assert not list((tmp_path / "backups").glob("*.param"))


def test_calibrate_on_an_armed_vehicle_writes_nothing_and_says_how_to_upload_later(capsys, tmp_path):
    with SimVehicle("ardupilot", seed=3, motion="tumble", speed=8.0) as sim:
        sim.armed = True
        before = sim.params
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        code = main(["calibrate", url, "--yes", "--json"])
        captured = capsys.readouterr()
        assert code == ExitCode.UPLOAD, captured.err[-2000:]
        assert sim.params == before
        assert not list((tmp_path / "backups").glob("*.param"))
        report = json.loads(captured.out)
        assert report["uploaded"] is False and all(c["accepted"] for c in report["compasses"])
        assert "ARMED" in captured.err
        hint = f"gcs-magcal replay {report['tlog']} --upload {url}"
        assert hint in " ".join(captured.err.split()), captured.err[-2000:]  # the terminal wraps lines
        # the hint works once the vehicle is disarmed: the samples are not collected again
        sim.armed = False
        assert main([*hint.split()[1:], "--yes", "--json"]) == ExitCode.OK
        uploaded = json.loads(capsys.readouterr().out)
        assert uploaded["uploaded"] is True
        assert any(sim.params[k] != before[k] for k in uploaded["compasses"][0]["params"])


def test_the_mavsdk_backend_hears_the_armed_flag_too():
    """MAVSDK's plugins carry no HEARTBEAT; its MavlinkDirect plugin delivers it, or every upload
    over ``--backend mavsdk`` would be refused as 'cannot be told whether it is armed'."""
    from link_peers import free_udp_port

    from gcs_magcal.link import open_link

    with SimVehicle("ardupilot", seed=12, motion="still", speed=4.0) as sim:
        port = free_udp_port()
        sim.add_udp_out("127.0.0.1", port)
        sim.start()
        with open_link(f"udpin://127.0.0.1:{port}", backend="mavsdk", heartbeat_timeout_s=5) as link:
            assert vehicle_armed(link) is False
            refuse_if_armed(link)  # disarmed: no refusal
            sim.armed = True
            assert vehicle_armed(link) is True
            with pytest.raises(VehicleArmedError, match="ARMED"):
                refuse_if_armed(link)


def test_the_pilot_hears_the_vehicle_is_armed_before_being_asked_to_write(tmp_path):
    questions: list[tuple[str, str]] = []
    said = io.StringIO()

    def pilot(question: str) -> bool:
        questions.append((question, said.getvalue()))
        return False

    with SimVehicle("ardupilot", seed=3, motion="tumble", speed=8.0) as sim:
        sim.armed = True
        before = sim.params
        options = LiveOptions(url=f"tcp:127.0.0.1:{sim.listen_tcp()}", config=SessionConfig(max_collect_s=240.0),
                              sessions_dir=tmp_path / "s")
        SessionRunner(options, out=said, prompt=pilot).run()
        assert sim.params == before
    assert [q for q, _ in questions] == ["Write these parameters to the vehicle?"]
    assert "ARMED: land and disarm" in " ".join(questions[0][1].split())

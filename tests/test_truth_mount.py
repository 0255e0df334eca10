"""The mount in force follows the log to its end (issue 19, deliver 3).

``recordings/ardupilot_autorot_accept.tlog``: the simulated ArduPilot's compass 0 is external
and mounted at yaw 180° with COMPASS_ORIENT 0; its onboard calibrator (COMPASS_AUTO_ROT 2)
finds 4, the ground station accepts, and the vehicle saves COMPASS_ORIENT 4 with the offsets.
As in the real-SITL recordings, only the calibration parameters were read: no COMPASS_EXTERNn,
so only the calibrator's fix says the compass is external. Before this, replay took it as
internal, kept the mount 0 in force and mixed both frames ("0 (none) in force; none fits",
a 61 µT field, refused, offsets hundreds of mG off).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs_magcal import events as ev
from gcs_magcal.cli import main
from gcs_magcal.firmware import get_firmware
from gcs_magcal.firmware.mounts import MountLog
from gcs_magcal.firmware.onboard import OnboardLog
from gcs_magcal.report import format_report

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


@pytest.fixture(autouse=True)
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def _replay(name: str, capsys) -> dict:
    main(["replay", str(RECORDINGS / name), "--json"])
    return json.loads(capsys.readouterr().out)


def test_an_orientation_the_onboard_calibrator_saved_is_the_mount_in_force(capsys):
    report = _replay("ardupilot_autorot_accept.tlog", capsys)
    truth = json.loads((RECORDINGS / "ardupilot_autorot_accept.json").read_text())
    compass = report["compasses"][0]
    rotation = compass["rotation"]
    assert compass["accepted"], compass["reasons"]
    assert rotation["status"] == "confirmed" and rotation["in_force"]["value"] == 4
    assert "COMPASS_ORIENT" not in compass["params"]  # already in force: nothing to write
    # the offsets are for the orientation the vehicle holds at the end (ideal: OFS in frame 4)
    ideal = truth["compasses"][0]["ideal_params"]
    for axis in "XYZ":
        assert compass["params"][f"COMPASS_OFS_{axis}"] == pytest.approx(ideal[f"COMPASS_OFS_{axis}"], abs=3.0)
    mount = rotation["mount"]
    assert mount["external"] is True and mount["evidence_source"] == "onboard"
    assert "fixed its orientation (0 → 4)" in mount["external_evidence"]
    (change,) = mount["changes"]
    assert (change["param"], change["old"], change["new"], change["cause"]) == ("COMPASS_ORIENT", 0, 4, "onboard")
    accepted_at_s = next(e["at_time_boot_ms"] for e in truth["events"] if e["command"] == 42425) / 1000
    assert change["time_s"] == pytest.approx(accepted_at_s, abs=1.0)
    text = format_report(report)
    assert f"COMPASS_ORIENT 0 → 4 at {change['time_s']:.1f} s: the onboard calibrator" in " ".join(text.split())
    assert "external       yes: the onboard calibrator fixed its orientation" in text


def test_a_ground_station_write_mid_log_is_said_with_its_evidence(capsys):
    report = _replay("ardupilot_rotation_midlog.tlog", capsys)
    mount = report["compasses"][0]["rotation"]["mount"]
    (change,) = mount["changes"]
    assert (change["old"], change["new"], change["cause"]) == (0, 6, "write")
    assert change["time_s"] == pytest.approx(30.0, abs=1.0)
    assert mount["external"] is True and mount["external_evidence"] == "COMPASS_EXTERNAL = 1"


def _report(cid: int, old: int, new: int, status: int = 4) -> ev.OnboardEvent:
    data = {"cal_status": status, "fitness_mg": 2.0, "ofs_mg": (0, 0, 0), "diag": (1, 1, 1), "offdiag": (0, 0, 0),
            "scale_factor": 1.0, "orientation_confidence": 9.0, "old_orientation": old, "new_orientation": new,
            "autosaved": 0}
    return ev.OnboardEvent(1_000_000, "report", cid, "", data)


PARAMS = {"COMPASS_DEV_ID": 97539, "COMPASS_ORIENT": 0, "COMPASS_OFS_X": 1, "COMPASS_OFS_Y": 1, "COMPASS_OFS_Z": 1}


def test_the_evidence_on_an_external_compass():
    firmware = get_firmware("ardupilot")
    log = OnboardLog()
    mounts = MountLog(onboard=log)
    assert mounts.external(firmware, PARAMS, 0).external is None  # nothing says: internal is assumed
    log.handle(ev.OnboardEvent(0, "started", None, "", {}))
    log.handle(_report(0, 0, 4))
    decided = mounts.external(firmware, PARAMS, 0)
    assert decided.external is True and decided.source == "onboard"
    # COMPASS_AUTO_ROT 3: the fix does not prove the compass external
    assert MountLog(onboard=log).external(firmware, {**PARAMS, "COMPASS_AUTO_ROT": 3}, 0).external is None
    # the parameter itself decides over any other evidence
    said = mounts.external(firmware, {**PARAMS, "COMPASS_EXTERNAL": 0}, 0)
    assert said.external is False and said.evidence == "COMPASS_EXTERNAL = 0"
    refused = OnboardLog()
    refused.handle(ev.OnboardEvent(0, "status", None, "Mag(0) internal bad orientation: 4/0 9.0", {}))
    assert MountLog(onboard=refused).external(firmware, PARAMS, 0).external is False


def test_a_change_is_kept_with_its_cause_and_the_first_read_is_not_a_change():
    firmware = get_firmware("ardupilot")
    log = OnboardLog()
    mounts = MountLog(onboard=log)
    mounts.observe_param(firmware, PARAMS, "COMPASS_ORIENT", 4.0, None)  # before any reading
    mounts.observe_param(firmware, {k: v for k, v in PARAMS.items() if k != "COMPASS_ORIENT"},
                         "COMPASS_ORIENT", 0.0, 5_000_000)  # its first value
    assert mounts.changes == []
    log.handle(_report(0, 0, 4))
    mounts.observe_param(firmware, PARAMS, "COMPASS_ORIENT", 4.0, 20_000_000)
    (change,) = mounts.changes
    assert (change.old, change.new, change.time_s, change.cause) == (0, 4, 20.0, "onboard")


def test_a_reboot_and_px4s_own_result_are_said_as_the_cause():
    firmware = get_firmware("ardupilot")
    mounts = MountLog(onboard=OnboardLog())
    mounts.observe_param(firmware, PARAMS, "COMPASS_OFS_X", 2.0, 60_000_000)
    mounts.observe_param(firmware, PARAMS, "COMPASS_ORIENT", 6.0, 4_000_000)  # the clock started again
    (change,) = mounts.changes
    assert change.cause == "reboot" and "rebooted" in change.words
    px4 = get_firmware("px4")
    params = {"CAL_MAG0_ID": 396809, "CAL_MAG0_PRIO": 50, "CAL_MAG0_ROT": 0}
    log = OnboardLog()
    log.handle(ev.OnboardEvent(0, "started", None, "[cal] calibration started: 1 mag", {}))
    px4_mounts = MountLog(onboard=log)
    px4_mounts.observe_param(px4, params, "CAL_MAG0_ROT", 4.0, 30_000_000)
    (change,) = px4_mounts.changes
    assert (change.old, change.new, change.cause) == (0, 4, "onboard_px4")
    assert px4_mounts.external(px4, {**params, "CAL_MAG0_ROT": 4}, 0).external is True
    assert px4_mounts.external(px4, {**params, "CAL_MAG0_ROT": -1}, 0).external is False

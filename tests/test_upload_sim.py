"""The verified write against the simulated vehicle over real TCP, with faults.

Every test checks the vehicle's own parameters (``SimVehicle.params``, the test's view of the
truth), not only what the tool reports.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

import numpy as np
import pytest

from gcs_magcal.calibration import Calibration
from gcs_magcal.cli import main
from gcs_magcal.errors import ExitCode, UploadError
from gcs_magcal.link import open_link
from gcs_magcal.logs.param_file import read_param_file
from gcs_magcal.sim import FaultConfig, SimVehicle
from gcs_magcal.upload.journal import find_interrupted
from gcs_magcal.upload.plan import make_plan, same_value
from gcs_magcal.upload.writer import UploadFailedError, WriteTiming, read_all, restore_values, write_plan

pytestmark = pytest.mark.timeout(90)

FAST = WriteTiming(total_s=40.0, rollback_s=20.0, echo_s=0.6, read_s=0.6, backoff_s=0.1, backoff_max_s=0.8)
NASTY = FaultConfig(loss=0.3, lose_param_echo=0.3, duplicate=0.2, reorder=0.2)


@contextmanager
def vehicle(autopilot="ardupilot", *, faults=None, seed=3, motion="still", speed=1.0):
    with SimVehicle(autopilot, seed=seed, faults=faults, motion=motion, speed=speed) as sim:
        port = sim.listen_tcp()
        sim.start()
        link = open_link(f"tcp:127.0.0.1:{port}")
        try:
            yield sim, link, f"tcp:127.0.0.1:{port}"
        finally:
            link.close()


def compass_params(link, sim, instance):
    """The parameters of one compass (and the globals), read by name: a full list over a
    30 %-loss link takes long, and the plan needs no more."""
    fw = link.firmware
    if fw.name == "ardupilot":
        group = fw.names({}, instance)
    else:
        slot = next(c["slot"] for c in sim.truth["compasses"] if c["instance"] == instance)
        group = {**fw.slot_names(slot), "others": [fw.slot_names(k)["device_id"] for k in range(4)]}
    names = [n for v in group.values() for n in (v if isinstance(v, list) else [v])]
    names += list(fw.profile.globals.values())
    got = read_all(link, names, time.monotonic() + 20.0, FAST)
    missing = [n for n, v in got.items() if v is None]
    assert not missing, missing
    return got


def ideal_plan(sim, link, params, instances=None):
    """The plan that writes the simulator's true calibration of every compass (or of ``instances``)."""
    truth = [c for c in sim.truth["compasses"] if instances is None or c["instance"] in instances]
    cals = {c["instance"]: Calibration.from_dict(c["calibration"]) for c in truth}
    if sim.autopilot == "px4":  # what the session learns with Firmware.match_slots
        link.firmware = link.firmware.with_device_ids({c["instance"]: c["device_id"] for c in truth})
    return make_plan(link.firmware, params, cals)


def assert_vehicle_holds(sim, values):
    held = sim.params
    wrong = {n: (held[n], v) for n, v in values.items() if not same_value(held[n], v)}
    assert not wrong, f"vehicle holds (actual, expected): {wrong}"


def assert_report_is_truthful(sim, report):
    """Every state the tool reports is what the vehicle really holds."""
    held = sim.params
    for s in report.states:
        if s.state == "new":
            assert same_value(held[s.name], s.new), s
        elif s.state == "old":
            assert same_value(held[s.name], s.old), s


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_loss_lost_echoes_duplicates_and_reordering_still_end_verified(tmp_path, autopilot):
    with vehicle(autopilot, faults=NASTY, seed=5) as (sim, link, _):
        params = compass_params(link, sim, 0)
        plan = ideal_plan(sim, link, params, instances={0})
        report = write_plan(link, plan, backup_dir=tmp_path, timing=FAST)
        assert report.ok, report.summary() + "\n" + report.state_table()
        assert_vehicle_holds(sim, plan.new_values)
        assert all(s.state == "new" for s in report.states)
        assert find_interrupted(tmp_path) == []


def test_a_refused_parameter_rolls_everything_back(tmp_path):
    faults = FaultConfig(refuse_params=frozenset({"COMPASS_OFS2_Y"}))
    with vehicle("ardupilot", faults=faults) as (sim, link, _):
        params = link.params.fetch_all()
        before = sim.params
        plan = ideal_plan(sim, link, params)
        report = write_plan(link, plan, backup_dir=tmp_path, timing=FAST)
        assert not report.ok and report.rolled_back and not report.half_applied
        assert "COMPASS_OFS2_Y" in report.failure and "refused" in report.failure
        assert_vehicle_holds(sim, {n: before[n] for n in plan.names})
        assert all(s.state == "old" for s in report.states)
        assert report.commands == []  # no dev-id save after a failed write
        assert find_interrupted(tmp_path) == []
        with pytest.raises(UploadFailedError) as err:
            report.raise_for_failure()
        assert isinstance(err.value, UploadError) and err.value.exit_code == ExitCode.UPLOAD
        assert "exactly as before" in str(err.value)


def test_a_short_link_drop_mid_write_ends_consistent(tmp_path):
    with vehicle("ardupilot") as (sim, link, _):
        params = link.params.fetch_all()
        plan = ideal_plan(sim, link, params)
        dropped = []

        def progress(text):
            if "confirmed" in text and not dropped:
                dropped.append(text)
                sim.inject("drop_link", duration_s=1.5)

        report = write_plan(link, plan, backup_dir=tmp_path, timing=FAST, progress=progress)
        assert dropped
        assert report.ok or report.rolled_back, report.summary()
        assert_report_is_truthful(sim, report)
        expected = plan.new_values if report.ok else plan.old_values
        assert_vehicle_holds(sim, expected)


def test_a_long_link_drop_is_reported_exactly_detected_next_run_and_restorable(tmp_path, capsys):
    with vehicle("ardupilot") as (sim, link, url):
        params = link.params.fetch_all()
        before = sim.params
        plan = ideal_plan(sim, link, params)
        drop_s = 6.0
        state = {}

        def progress(text):
            if "confirmed" in text and "t" not in state:
                state["t"] = time.monotonic()
                sim.inject("drop_link", duration_s=drop_s)

        short = WriteTiming(total_s=2.0, rollback_s=1.2, echo_s=0.3, read_s=0.3, backoff_s=0.1, backoff_max_s=0.3)
        report = write_plan(link, plan, backup_dir=tmp_path, timing=short, progress=progress)
        assert report.half_applied and not report.ok and not report.rolled_back
        assert "HALF-APPLIED" in report.summary() and str(report.backup_path) in report.summary()
        assert_report_is_truthful(sim, report)
        states = {s.name: s.state for s in report.states}
        assert states[plan.names[0]] in ("new", "unknown") and "unknown" in states.values()
        # The next run finds the unfinished upload and says how to undo it.
        found = find_interrupted(tmp_path)
        assert len(found) == 1 and found[0].backup_path == report.backup_path.resolve()
        assert plan.names[0] in found[0].uncertain and "gcs-magcal restore" in found[0].message()
        # Once the link is back, the restore command puts the backup back and clears the journal.
        time.sleep(max(0.0, state["t"] + drop_s + 0.5 - time.monotonic()))
        code = main(["restore", url, str(report.backup_path), "--yes", "--backup-dir", str(tmp_path / "pre")])
        assert code == ExitCode.OK, capsys.readouterr()
        assert_vehicle_holds(sim, {n: before[n] for n in plan.names})
        assert find_interrupted(tmp_path) == [] and find_interrupted(tmp_path / "pre") == []


def test_restore_writes_a_backup_back_and_reports_failures_with_exit_codes(tmp_path, capsys):
    faults = FaultConfig(refuse_params=frozenset({"COMPASS_DIA_Z"}))
    with vehicle("ardupilot", faults=faults) as (sim, link, url):
        before = sim.params
        backup = tmp_path / "b.param"
        backup.write_text("# test backup\nCOMPASS_OFS_X,-123.5\nCOMPASS_OFS_Y,77\nAHRS_TRIM_X,0.01\n")
        assert main(["restore", url, str(backup), "--yes", "--backup-dir", str(tmp_path)]) == ExitCode.OK
        assert_vehicle_holds(sim, {"COMPASS_OFS_X": -123.5, "COMPASS_OFS_Y": 77.0, "AHRS_TRIM_X": 0.01})
        # The restore backed up what it replaced, in its own file.
        saved = [p for p in tmp_path.glob("gcs-magcal-backup-*.param")]
        assert len(saved) == 1 and same_value(read_param_file(saved[0])["COMPASS_OFS_X"], before["COMPASS_OFS_X"])
        # A refused value: exit code UPLOAD, everything put back.
        bad = tmp_path / "bad.param"
        bad.write_text("COMPASS_OFS_X,5\nCOMPASS_DIA_Z,1.5\n")
        assert main(["restore", url, str(bad), "--yes", "--backup-dir", str(tmp_path)]) == ExitCode.UPLOAD
        assert_vehicle_holds(sim, {"COMPASS_OFS_X": -123.5, "COMPASS_DIA_Z": before["COMPASS_DIA_Z"]})
        unknown = tmp_path / "other.param"
        unknown.write_text("COMPASS_OFS_X,6\nNO_SUCH_PARAM,1\n")
        assert main(["restore", url, str(unknown), "--yes", "--backup-dir", str(tmp_path)]) == ExitCode.INPUT
        assert "NO_SUCH_PARAM" in capsys.readouterr().err and same_value(sim.params["COMPASS_OFS_X"], -123.5)
        report = restore_values(link, {"COMPASS_OFS_X": 1.0}, backup_dir=tmp_path, timing=FAST)
        assert report.ok and same_value(sim.params["COMPASS_OFS_X"], 1.0)
    assert main(["restore", "tcp:127.0.0.1:9", str(tmp_path / "missing.param"), "--yes"]) == ExitCode.INPUT
    assert "missing.param" in capsys.readouterr().err


def test_restore_without_yes_and_without_a_terminal_asks_for_yes(tmp_path, capsys, monkeypatch):
    with vehicle("ardupilot") as (_sim, _link, url):
        backup = tmp_path / "b.param"
        backup.write_text("COMPASS_OFS_X,-10\n")
        monkeypatch.setattr("sys.stdin.isatty", lambda: False, raising=False)
        assert main(["restore", url, str(backup)]) == ExitCode.USAGE
        assert "--yes" in capsys.readouterr().err


def test_verify_flags_a_field_that_is_not_steady():
    from gcs_magcal.upload.verify import judge_field

    rng = np.random.default_rng(0)
    u = rng.normal(size=(200, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    good = judge_field(0, 50.0 * u, 50.0)
    assert good.ok and good.direction_spread_deg > 90
    wobbly = judge_field(0, (50.0 * u) * np.array([1.1, 1.0, 0.9]), 50.0)
    assert not wobbly.ok and "varies" in wobbly.message
    off = judge_field(1, 40.0 * u, 50.0)
    assert not off.ok and "below the expected" in off.message
    few = judge_field(2, 50.0 * u[:3], 50.0)
    assert not few.ok and "only 3 readings" in few.message


def test_no_backup_means_nothing_is_written(tmp_path):
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    with vehicle("ardupilot") as (sim, link, _):
        params = link.params.fetch_all()
        before = sim.params
        plan = ideal_plan(sim, link, params, instances={0})
        with pytest.raises(UploadError) as err:
            write_plan(link, plan, backup_dir=not_a_folder, timing=FAST)
        assert "nothing was written" in str(err.value) and err.value.hint
        assert_vehicle_holds(sim, {n: before[n] for n in plan.names})


def test_ctrl_c_mid_write_rolls_back(tmp_path):
    with vehicle("ardupilot") as (sim, link, _):
        params = link.params.fetch_all()
        before = sim.params
        plan = ideal_plan(sim, link, params, instances={0, 1})
        confirmed = []

        def pilot_presses_ctrl_c(text):
            if text.endswith(" confirmed"):
                confirmed.append(text)
                if len(confirmed) == 4:
                    raise KeyboardInterrupt

        report = write_plan(link, plan, backup_dir=tmp_path, timing=FAST, progress=pilot_presses_ctrl_c)
        assert report.interrupted and report.rolled_back and report.failure == "interrupted by the user"
        assert_vehicle_holds(sim, {n: before[n] for n in plan.names})
        assert find_interrupted(tmp_path) == []

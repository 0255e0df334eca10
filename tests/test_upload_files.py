"""Backup, journal and export file formats (pure, no vehicle)."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest

from gcs_magcal.logs.param_file import ParamFileError, read_param_file
from gcs_magcal.upload.backup import format_value, write_backup, write_param_file
from gcs_magcal.upload.export import export_mission_planner, export_qgc
from gcs_magcal.upload.journal import Journal, clear_for_backup, find_interrupted, journal_path
from gcs_magcal.upload.plan import plan_from_values, same_value, stored_value

VALUES = {"COMPASS_OFS_X": -123.456789, "COMPASS_OFS_Y": 0.0001234, "COMPASS_DIA_X": 1.0, "COMPASS_DEV_ID": 97539}


def test_backup_round_trips_every_value_exactly_as_float32(tmp_path):
    stored = {k: stored_value(v, 6 if k == "COMPASS_DEV_ID" else 9) for k, v in VALUES.items()}
    path = write_backup(stored, autopilot="ardupilot", target_system=1, url="tcp:127.0.0.1:5760",
                        directory=tmp_path, param_types={"COMPASS_DEV_ID": 6},
                        now=dt.datetime(2026, 12, 12, 6, 0, 1, tzinfo=dt.UTC))
    assert path.name == "gcs-magcal-backup-ardupilot-sys1-20261212-060001Z.param"
    text = path.read_text()
    assert "COMPASS_DEV_ID,97539\n" in text and text.startswith("# ")
    back = read_param_file(path)
    assert list(back) == list(stored)
    for name, value in stored.items():
        assert np.float32(back[name]) == np.float32(value), name


def test_two_backups_in_the_same_second_do_not_overwrite_each_other(tmp_path):
    now = dt.datetime(2026, 12, 12, 6, 0, 1, tzinfo=dt.UTC)
    a = write_backup({"A": 1.0}, autopilot="px4", target_system=1, directory=tmp_path, now=now)
    b = write_backup({"A": 2.0}, autopilot="px4", target_system=1, directory=tmp_path, now=now)
    assert a != b and read_param_file(a) == {"A": 1.0} and read_param_file(b) == {"A": 2.0}


def test_reads_mission_planner_mavproxy_and_qgc_formats(tmp_path):
    mp = tmp_path / "a.param"
    mp.write_text("# comment\nCOMPASS_OFS_X,12.5\r\n\nCOMPASS_OFS_Y 3\n")
    assert read_param_file(mp) == {"COMPASS_OFS_X": 12.5, "COMPASS_OFS_Y": 3.0}
    qgc = tmp_path / "b.params"
    qgc.write_text("# Onboard parameters\n1\t1\tCAL_MAG0_XOFF\t0.125\t9\n1\t1\tCAL_MAG0_ID\t197388\t6\n")
    assert read_param_file(qgc) == {"CAL_MAG0_XOFF": 0.125, "CAL_MAG0_ID": 197388.0}


@pytest.mark.parametrize("body", ["COMPASS_OFS_X\n", "COMPASS_OFS_X,abc\n", "# only a comment\n",
                                  "COMPASS_OFS_X,nan\n", "A_NAME_LONGER_THAN_16,1\n"])
def test_bad_param_files_give_a_clear_input_error(tmp_path, body):
    path = tmp_path / "bad.param"
    path.write_text(body)
    with pytest.raises(ParamFileError) as err:
        read_param_file(path)
    assert err.value.hint and str(path) in str(err.value)


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(ParamFileError):
        read_param_file(tmp_path / "nope.param")


def test_format_value_keeps_integers_bare_and_floats_exact():
    assert format_value(97539, 6) == "97539"
    assert format_value(-3.0, 2) == "-3"
    x = float(np.float32(0.1))
    assert format_value(x, 9) == "0.1" and np.float32(float(format_value(x, 9))) == np.float32(x)
    assert np.float32(float(format_value(1e-30, 9))) == np.float32(1e-30)


def test_stored_value_and_same_value_follow_the_firmware_storage():
    assert stored_value(3.7, 2) == 4.0
    assert stored_value(0.1, 9) == float(np.float32(0.1))
    assert same_value(float(np.float32(0.1)), 0.1) and not same_value(0.1, 0.1001)
    assert not same_value(None, 1.0) and not same_value(float("nan"), float("nan"))


def test_journal_exists_until_finished_and_is_found_with_the_uncertain_parameters(tmp_path):
    backup = write_param_file(tmp_path / "b.param", {"COMPASS_OFS_X": 1.0, "COMPASS_OFS_Y": 2.0})
    journal = Journal(backup, url="udpin:0.0.0.0:14550", autopilot="ardupilot", target_system=1,
                      old={"COMPASS_OFS_X": 1.0, "COMPASS_OFS_Y": 2.0},
                      new={"COMPASS_OFS_X": 5.0, "COMPASS_OFS_Y": 6.0})
    assert journal.path == journal_path(backup) and journal.path.exists()
    journal.update({"COMPASS_OFS_X": "new", "COMPASS_OFS_Y": "unknown"}, phase="writing")
    found = find_interrupted(tmp_path)
    assert len(found) == 1
    assert found[0].uncertain == ["COMPASS_OFS_X", "COMPASS_OFS_Y"]
    assert "gcs-magcal restore" in found[0].message() and str(backup.resolve()) in found[0].message()
    journal.finish()
    assert find_interrupted(tmp_path) == []


def test_a_corrupt_journal_is_still_reported(tmp_path):
    (tmp_path / "x.param.pending").write_text("{not json")
    found = find_interrupted(tmp_path)
    assert len(found) == 1 and found[0].phase == "unreadable journal"


def test_clear_for_backup_removes_only_that_journal(tmp_path):
    a = write_param_file(tmp_path / "a.param", {"A": 1.0})
    b = write_param_file(tmp_path / "b.param", {"A": 1.0})
    for path in (a, b):
        Journal(path, url=None, autopilot="px4", target_system=1, old={"A": 1.0}, new={"A": 2.0})
    assert clear_for_backup(a) and not clear_for_backup(a)
    assert [i.backup_path.name for i in find_interrupted(tmp_path)] == ["b.param"]
    assert json.loads(journal_path(b).read_text())["new"] == {"A": 2.0}


def test_plan_from_values_orders_matrix_before_offsets():
    plan = plan_from_values("ardupilot", {"COMPASS_OFS_X": 1.0, "COMPASS_ODI_X": 0.1, "COMPASS_SCALE": 1.1,
                                          "COMPASS_DIA_X": 1.2, "COMPASS_USE": 1},
                            {"COMPASS_OFS_X": 0.0}, {"COMPASS_USE": 2})
    assert plan.names == ["COMPASS_ODI_X", "COMPASS_SCALE", "COMPASS_DIA_X", "COMPASS_OFS_X", "COMPASS_USE"]
    table = plan.format_table()
    assert "COMPASS_OFS_X" in table and "->" in table and "?" in table  # unknown old values shown as ?


def test_exports_load_back_with_the_plan_values_and_types(tmp_path):
    plan = plan_from_values("px4", {"CAL_MAG0_XOFF": 0.123456, "CAL_MAG0_XSCALE": 1.05, "CAL_MAG0_ID": 197388},
                            {}, {"CAL_MAG0_ID": 6})
    mp = export_mission_planner(tmp_path / "cal.param", plan)
    qgc = export_qgc(tmp_path / "cal.params", plan, target_system=3, target_component=1)
    for loaded in (read_param_file(mp), read_param_file(qgc)):
        assert list(loaded) == list(plan.new_values)
        assert all(np.float32(loaded[n]) == np.float32(v) for n, v in plan.new_values.items())
    rows = [line.split("\t") for line in qgc.read_text().splitlines() if not line.startswith("#")]
    assert ["3", "1", "CAL_MAG0_ID", "197388", "6"] in rows
    assert all(len(r) == 5 for r in rows) and rows[0][:3] == ["3", "1", "CAL_MAG0_XSCALE"] and rows[0][4] == "9"

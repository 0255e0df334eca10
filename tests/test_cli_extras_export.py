"""``--export-param`` / ``--export-qgc``: the accepted plan as Mission Planner and QGroundControl files.

Each file is read back with the tool's own parameter-file reader and must hold exactly the plan's
names and values (the values are float32 as the vehicle stores them, so equal to 1e-6). The
offsets are also checked against the recording's or the simulator's truth, so an export that
wrote the old values, or flipped a sign, fails. Covered: ``replay`` of an ArduPilot and a PX4
recording, ``calibrate`` when the pilot does not say yes (the files are still written; the
vehicle is untouched, and ``restore`` of the exported file then puts exactly the plan on it),
``demo``, and an unwritable export path (one sentence, before anything else happens).
"""

import json
import os
import re
from pathlib import Path

import pytest

from gcs_magcal.cli import main
from gcs_magcal.logs.param_file import read_param_file
from gcs_magcal.replay import replay
from gcs_magcal.sim import SimVehicle

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
#: 1 µT in each firmware's offset unit (ArduPilot mG, PX4 gauss)
ONE_UT = {"ardupilot": 10.0, "px4": 0.01}
_OFFSET = re.compile(r"^(COMPASS_OFS\d?_[XYZ]|CAL_MAG\d_[XYZ]OFF)$")


def plan_of(report: dict) -> dict[str, float]:
    return {name: value for c in report["compasses"] for name, value in c["params"].items()}


def qgc_rows(path: Path) -> list[list[str]]:
    return [line.split("\t") for line in path.read_text().splitlines() if line and not line.startswith("#")]


def assert_file_holds(path: Path, plan: dict[str, float]) -> None:
    values = read_param_file(path)
    assert set(values) == set(plan), path
    for name, value in plan.items():
        assert values[name] == pytest.approx(value, rel=1e-6, abs=1e-9), (path, name)


@pytest.mark.parametrize("recording", ["ardupilot_3compass_tumble", "px4_2compass_tumble"])
def test_replay_exports_the_plan(recording, tmp_path, capsys):
    sidecar = json.loads((RECORDINGS / f"{recording}.json").read_text())
    param, qgc = tmp_path / "out" / "cal.param", tmp_path / "cal.params"
    code = main(["replay", str(RECORDINGS / f"{recording}.tlog"), "--json", "--export-param", str(param),
                 "--export-qgc", str(qgc)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = json.loads(captured.out)
    assert report["exported"] == {"param": str(param), "qgc": str(qgc)}
    assert str(param) in captured.err and str(qgc) in captured.err  # said where (stderr: --json)
    plan = plan_of(report)
    assert plan
    # the report's params are the session's plan, value for value and in the plan's order
    session, _ = replay(RECORDINGS / f"{recording}.tlog")
    assert session.plan.new_values == pytest.approx(plan)
    assert list(read_param_file(param)) == list(session.plan.new_values)
    assert_file_holds(param, plan)
    assert_file_holds(qgc, plan)
    types = {c.name: c.param_type for c in session.plan.changes}
    for system, component, name, _value, param_type in qgc_rows(qgc):
        assert (system, component) == ("1", "1")
        assert int(param_type) == types[name]
    # offsets against the truth: a sign flip or the old values would be far off
    ideal = {k: v for c in sidecar["compasses"] for k, v in c["ideal_params"].items() if _OFFSET.match(k)}
    exported = read_param_file(param)
    assert ideal and set(ideal) <= set(exported)
    for name, value in ideal.items():
        assert exported[name] == pytest.approx(value, abs=ONE_UT[report["autopilot"]]), name


def test_calibrate_without_yes_still_exports_and_restore_applies_it(tmp_path, capsys):
    qgc = tmp_path / "px4.params"
    with SimVehicle("px4", seed=4, motion="tumble", speed=8.0) as sim:
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        before = sim.params
        # no --yes and no terminal: nothing is written, but the export is
        assert main(["calibrate", url, "--json", "--export-qgc", str(qgc)]) == 0
        captured = capsys.readouterr()
        report = json.loads(captured.out)
        assert report["uploaded"] is False and sim.params == before
        assert f"QGroundControl .params file: {qgc}" in " ".join(captured.err.split())  # wrapped at 80
        plan = plan_of(report)
        assert_file_holds(qgc, plan)
        assert {(r[0], r[1]) for r in qgc_rows(qgc)} == {("1", "1")}  # the vehicle's own ids
        truth = {c["instance"]: c["calibration"]["offset_ut"] for c in sim.truth["compasses"]}
        for entry in report["compasses"]:
            xoff = next(n for n in entry["params"] if n.endswith("_XOFF"))
            assert read_param_file(qgc)[xoff] == pytest.approx(truth[entry["instance"]][0] / 100.0, abs=0.01)
        # the exported file is loadable as it is: restoring it puts exactly the plan on the vehicle
        assert main(["restore", url, str(qgc), "--yes", "--json"]) == 0, capsys.readouterr().err
        capsys.readouterr()
        after = sim.params
    for name, value in plan.items():
        assert after[name] == pytest.approx(value, rel=1e-6, abs=1e-9), name


def test_demo_exports_both_files(tmp_path, capsys, monkeypatch):
    home = tmp_path / "home"  # nothing may land in the user's home: sessions and backups follow the variables
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    param, qgc = tmp_path / "demo.param", tmp_path / "demo.params"
    code = main(["demo", "--json", "--speed", "4", "--export-param", str(param), "--export-qgc", str(qgc)])
    captured = capsys.readouterr()
    assert code == 0, captured.err[-3000:]
    report = json.loads(captured.out)
    assert report["uploaded"] is True and report["exported"] == {"param": str(param), "qgc": str(qgc)}
    assert list(home.iterdir()) == []
    assert Path(report["session_dir"]).is_relative_to(os.environ["GCS_MAGCAL_SESSIONS_DIR"])
    assert Path(report["backup"]).is_relative_to(os.environ["GCS_MAGCAL_BACKUP_DIR"])
    plan = plan_of(report)
    assert_file_holds(param, plan)
    assert_file_holds(qgc, plan)
    exported = read_param_file(param)
    checked = 0
    for entry in report["compasses"]:  # against the simulator's ideal offsets (a sign flip is far off)
        for name in filter(_OFFSET.match, entry["params"]):
            assert exported[name] == pytest.approx(entry["truth"]["params"][name], abs=ONE_UT["ardupilot"]), name
            checked += 1
    assert checked == 3 * len(report["compasses"]) >= 9


def test_unwritable_export_path_is_refused_first(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    code = main(["calibrate", "tcp:127.0.0.1:9", "--export-param", str(blocker / "cal.param")])
    err = capsys.readouterr().err
    assert code == 4
    assert " ".join(err.split()).startswith(f"error: cannot write the export file {blocker / 'cal.param'}"), err
    assert "connect" not in err and "Traceback" not in err
    code = main(["replay", str(RECORDINGS / "px4_2compass_tumble.tlog"), "--export-qgc", str(tmp_path)])
    captured = capsys.readouterr()
    assert code == 4 and "cannot write the export file" in captured.err and captured.out == ""

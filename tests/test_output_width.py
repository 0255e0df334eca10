"""Human output fits an 80-column terminal, and says each fact once.

Each stage a pilot sees is rendered by the real command: ``demo`` (ArduPilot and PX4: connect,
collect in a pipe, report, plan, upload, verify, notes, the result beside the truth), replays
(three compasses, PX4, a refused heavy session, a DataFlash log, an onboard calibration, a
wrong mount rotation, a flight), a ``replay --upload`` that the vehicle refuses half-way
(rollback and the error), ``restore`` of the backup the demo wrote, and ``fit``. Two rules are
checked on every line:

* **width** — at most 80 columns. The one exception is a file path too long to fit, printed
  alone on its line (or after one label such as ``error:``), so that it can be copied whole.
* **repeats** — the same line twice is a fact said twice. Lines are compared with their clock
  (``[00:12]``) and stage-change (``[upload → verify]``) prefixes and indentation removed, and
  table borders are ignored. A compass's block of the report (``Compass N …`` to the blank
  line) is compared only within itself, since two compasses may well share a value
  ("field 48.4 µT, model full"); its header line, though, must not come twice. The live
  progress stream (clock lines and the coach's instructions under them) may come back to an
  earlier instruction, so there only a line identical to the one just before counts.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from gcs_magcal.cli import main
from gcs_magcal.sim import SimVehicle
from gcs_magcal.sim.transport import FaultConfig

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
WIDTH = 80
_PREFIX = re.compile(r"^(\[\d\d:\d\d\]|\[[a-z_]+ → [a-z_]+\])\s*")
_BORDER = set("─━═│┃╭╮╰╯┌┐└┘├┤┬┴┼-=+|:· ")
_COMPASS_BLOCK = re.compile(r"^Compass \d+\b")


def too_wide(text: str) -> list[str]:
    """Lines wider than the terminal, except for a file path too long to fit (alone on its line,
    or after one label such as ``error:``)."""
    return [line for line in text.splitlines()
            if len(line) > WIDTH and not (len(line.split()) <= 2 and "/" in line.split()[-1])]


def repeats(text: str) -> list[str]:
    """Lines that say again what an earlier line said (see the module docstring)."""
    said: set[str] = set()
    block: set[str] | None = None  # inside a compass block of the report
    previous_progress = ""
    found = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            block = None
            continue
        if _COMPASS_BLOCK.match(line):
            block = set()
        if set(line) <= _BORDER:
            continue
        progress = bool(re.match(r"^\[\d\d:\d\d\]", line)) or (raw.startswith("  ") and block is None and (
            line.startswith("→ ") or line.startswith("warning: ")))
        key = _PREFIX.sub("", line)
        if progress:
            if key == previous_progress:
                found.append(raw)
            previous_progress = key
            continue
        # a compass's header is a global fact: the same compass reported twice is a repeat
        seen = said if block is None or _COMPASS_BLOCK.match(line) else block
        if key in seen:
            found.append(raw)
        seen.add(key)
    return found


def check(text: str) -> None:
    assert text.strip(), "the command printed nothing"
    assert not too_wide(text), "\n".join(too_wide(text))
    assert not repeats(text), "\n".join(repeats(text))


def test_the_rules_catch_what_they_are_for():
    assert too_wide("x" * 81) and not too_wide("x" * 80)
    assert not too_wide("backup of the current values:\n  /a/" + "b" * 90 + ".param")
    upload = ("all 30 parameters written and read back\n"
              "[upload → verify] all 30 parameters written and read back")
    assert repeats(upload) == ["[upload → verify] all 30 parameters written and read back"]
    two_compasses = "Compass 0 (device 1): ACCEPTED\n  field 48 µT\n\nCompass 1 (device 2): ACCEPTED\n  field 48 µT"
    assert not repeats(two_compasses)
    assert repeats("Compass 0 (device 1): ACCEPTED\n  field 48 µT\n  field 48 µT")
    assert repeats("Compass 0 (device 1): ACCEPTED\n  field 48 µT\n\nCompass 0 (device 1): ACCEPTED")
    progress = "[00:01] collect  c0 5%\n  → Nose up\n[00:02] collect  c0 9%\n  → Roll left\n  → Nose up"
    assert not repeats(progress)
    assert repeats("[00:01] collect  c0 5%\n[00:02] collect  c0 5%")


@pytest.fixture
def homes(tmp_path, monkeypatch):
    """Sessions and backups in this test's folder (a realistic, long-ish path)."""
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))
    monkeypatch.setenv("COLUMNS", "80")
    return tmp_path


def run(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out + captured.err


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_demo_every_stage(autopilot, homes, capsys):
    code, text = run(capsys, "demo", "--autopilot", autopilot)
    assert code == 0, text
    for stage in ("collect", "Compass calibration report", "parameter plan", "[review → upload]",
                  "written and read back", "verified", "note:", "beside the simulator's truth"):
        assert stage in text, stage
    check(text)
    if autopilot == "ardupilot":  # then put the backup the demo made on another vehicle
        backup = next((homes / "backups").glob("*.param"))
        with SimVehicle("ardupilot", seed=1) as vehicle:
            port = vehicle.listen_tcp()
            code, text = run(capsys, "restore", f"tcp:127.0.0.1:{port}", str(backup), "--yes")
        assert code == 0, text
        assert "written and read back" in text
        check(text)


@pytest.mark.parametrize("recording, args, expected", [
    ("ardupilot_3compass_tumble.tlog", (), 0),
    ("px4_2compass_tumble.tlog", (), 0),
    ("ardupilot_yaw_heavy.tlog", ("--heavy",), 1),
    ("ardupilot_dataflash.bin", (), 0),
    ("px4_onboard_sides.tlog", (), 1),  # the onboard run beside ours; PX4's small-change warnings
    ("ardupilot_rotation_wrong.tlog", (), 0),  # a compass found mounted otherwise
    ("flight_box_B_trim.tlog", ("--flight",), 0),  # motor compensation from a flight
])
def test_replay(recording, args, expected, capsys):
    code, text = run(capsys, "replay", str(RECORDINGS / recording), *args)
    assert code == expected, text
    check(text)


def test_an_upload_the_vehicle_refuses(homes, capsys):
    # the vehicle refuses the last offset: every write before it is rolled back, then the error
    with SimVehicle("ardupilot", faults=FaultConfig(refuse_params=frozenset({"COMPASS_OFS3_Z"}))) as vehicle:
        port = vehicle.listen_tcp()
        code, text = run(capsys, "replay", str(RECORDINGS / "ardupilot_3compass_tumble.tlog"),
                         "--upload", f"tcp:127.0.0.1:{port}", "--yes")
    assert code == 5, text
    assert "back to" in text and "error:" in text
    check(text)


def test_fit(capsys):
    code, text = run(capsys, "fit", str(RECORDINGS / "hmc5883l-full-sphere-slice.csv"))
    assert code == 0, text
    check(text)


def test_wrap_keeps_tables_paths_and_labels_whole():
    from gcs_magcal.report import fit_width, wrap

    table = "    COMPASS_OFS_X          -106.3 → -102\n" + "x" * 80
    assert fit_width(table) == table  # lines that fit are left exactly as they are
    path = "/home/pilot/.local/share/gcs-magcal/backups/gcs-magcal-backup-ardupilot-sys1-20261212-060001Z.param"
    lines = wrap(f"backup of the current values: {path}")
    assert lines == ["backup of the current values:", f"  {path}"]  # never split, alone to copy
    lines = wrap(f"error: {path} is not a Mission Planner file", "", "  ")
    assert lines[0] == f"error: {path}" and lines[1] == "  is not a Mission Planner file"
    long = "the readings do not lie on one clean ellipsoid " * 4
    assert all(len(line) <= 80 for line in wrap(long, "  ✗ ", "    "))
    assert " ".join(" ".join(wrap(long)).split()) == " ".join(long.split())  # no word lost

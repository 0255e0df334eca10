"""``gcs-magcal --help`` and ``--version``: every DESIGN.md command listed, and no heavy import.

Run as a real subprocess (``python -m gcs_magcal.cli``), as a pilot's shell would. The import
check names modules rather than measuring time: a slow start comes from importing rerun, scipy,
pymavlink or the geomagnetic model's pandas just to print the help.
"""

import json
import os
import subprocess
import sys

import pytest

from gcs_magcal import __version__

#: the commands of DESIGN.md's "Command line" section
DESIGN_COMMANDS = ("demo", "calibrate", "replay", "sim", "restore")
HEAVY = ("rerun", "scipy", "pymavlink", "pandas", "ppigrf", "mavsdk", "rich")

_PROBE = """
import contextlib, io, json, sys
from gcs_magcal.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    try:
        main(sys.argv[1:])
    except SystemExit:
        pass
print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))
"""


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs_magcal.cli", *args], capture_output=True, text=True,
                          timeout=60)


def imported_after(*args: str) -> set[str]:
    proc = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return set(json.loads(proc.stdout.splitlines()[-1]))


def test_help_lists_every_design_command():
    proc = cli("--help")
    assert proc.returncode == 0, proc.stderr
    listed = {line.split()[0] for line in proc.stdout.splitlines() if line.startswith("    ") and line.split()}
    assert set(DESIGN_COMMANDS) <= listed, proc.stdout


def test_version_prints_the_package_version():
    proc = cli("--version")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"gcs-magcal {__version__}"


@pytest.mark.parametrize("args", [("--help",), ("--version",), ("demo", "--help"), ("calibrate", "--help"),
                                  ("replay", "--help"), ("restore", "--help")])
def test_help_imports_nothing_heavy(args):
    loaded = imported_after(*args)
    assert "gcs_magcal" in loaded  # the probe really ran the command line
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_each_command_help_shows_its_own_options():
    # the per-command parser is still complete although only that command's module is imported
    for name, option in [("demo", "--autopilot"), ("calibrate", "--resume"), ("replay", "--upload"),
                         ("restore", "--backup-dir"), ("sim", "--listen")]:
        proc = cli(name, "--help")
        assert proc.returncode == 0, proc.stderr
        assert option in proc.stdout, (name, proc.stdout)


def test_help_gives_one_line_per_command_with_an_example():
    from gcs_magcal.cli import COMMANDS

    proc = cli("--help")
    lines = {line.split()[0]: line for line in proc.stdout.splitlines() if line.startswith("    ") and line.split()}
    assert set(lines) == set(COMMANDS)
    for name, line in lines.items():
        assert f"gcs-magcal {name}" in line and len(line) <= 80, line


@pytest.mark.parametrize("name", ["demo", "calibrate", "replay", "restore", "sim", "fit"])
def test_each_command_help_ends_with_typical_invocations_that_parse(name):
    import shlex

    from gcs_magcal.cli import COMMANDS, build_parser

    proc = subprocess.run([sys.executable, "-m", "gcs_magcal.cli", name, "--help"], capture_output=True,
                          text=True, timeout=60, env={**os.environ, "COLUMNS": "80"})
    assert proc.returncode == 0, proc.stderr
    tail = proc.stdout.rsplit("examples:\n", 1)[1].splitlines()
    invocations = [line.strip() for line in tail if line.strip().startswith("gcs-magcal ")]
    assert 2 <= len(invocations) <= 3 and len(tail) == 2 * len(invocations), proc.stdout
    assert all(len(line) <= 80 for line in proc.stdout.splitlines()), proc.stdout
    for line in invocations:  # each example is a valid command line of that command
        args = build_parser([name]).parse_args(shlex.split(line)[1:])
        assert args.command == name
    assert [line for line, _ in COMMANDS[name].examples] == invocations

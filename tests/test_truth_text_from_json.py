"""Every figure the text report prints comes from the JSON report (issue 19, deliver 7): a wrong
figure is then wrong in one place, and tested once.

Two checks on real replays (tumbles of both firmwares, an onboard accept with a mount change, a
wrong mount found, a flight with its motor term, a heavy refusal): every number in
``format_report(report)`` is a JSON figure (a number, or a number inside a JSON string such as
a reason), at the digits printed, a percentage being the JSON fraction × 100; and the same holds
after every float of the JSON is perturbed, so a figure the text computes or keeps as a
constant of its own (a floor, a unit conversion) cannot match by chance.
"""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from gcs_magcal.cli import main
from gcs_magcal.report import format_report

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?(?![\w.])")
#: numbers in the text that are labels, not figures: "attempt 2" (the n-th start)
LABELS = re.compile(r"attempt \d+")


@pytest.fixture(autouse=True)
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def _leaves(node, floats: list[float], texts: list[str]) -> None:
    if isinstance(node, dict):
        for key, value in node.items():
            texts.append(str(key))
            _leaves(value, floats, texts)
    elif isinstance(node, list):
        for value in node:
            _leaves(value, floats, texts)
    elif isinstance(node, bool) or node is None:
        return
    elif isinstance(node, int | float):
        floats.append(float(node))
    elif isinstance(node, str):
        texts.append(node)


def _unexplained(report: dict) -> list[str]:
    """The text's numbers that no JSON figure gives at the digits printed."""
    floats: list[float] = []
    texts: list[str] = []
    _leaves(report, floats, texts)
    in_strings = {m.group(0).lstrip("+") for t in texts for m in NUMBER.finditer(t)}
    text = LABELS.sub("", format_report(report))
    out = []
    for match in NUMBER.finditer(text):
        token = match.group(0)
        if token.lstrip("+") in in_strings:
            continue
        value = float(token)
        mantissa, _, exponent = token.partition("e")
        decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
        tolerance = 0.5 * 10.0 ** (int(exponent or 0) - decimals) + 1e-12
        percent = text[match.end():match.end() + 1] == "%"
        candidates = [100.0 * f for f in floats] if percent else floats
        # a figure printed to significant digits (the plan's ".4g") rounds at its own magnitude
        if not any(abs(c - value) <= max(tolerance, 5e-4 * abs(c)) for c in candidates):
            line = text[text.rfind("\n", 0, match.start()) + 1:text.find("\n", match.end())]
            out.append(f"{token!r} in {line.strip()!r}")
    return out


def _perturbed(report: dict) -> dict:
    """Every float of the report changed (×1.0137 + 0.0291); ints, booleans and texts kept."""
    def walk(node):
        if isinstance(node, dict):
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        if isinstance(node, float):
            return node * 1.0137 + 0.0291
        return node
    return walk(copy.deepcopy(report))


CASES = [
    ("ardupilot_autorot_accept.tlog",),  # onboard beside ours, a mount change and its evidence
    ("px4_2compass_tumble.tlog",),
    ("ardupilot_rotation_wrong.tlog",),  # a mount found and changed
    ("ardupilot_flight.tlog", "--flight"),  # the motor term
    ("ardupilot_yaw_heavy.tlog", "--heavy"),  # refused for coverage
    ("onboard_accept_tumble.tlog",),  # real ArduPilot SITL
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_every_figure_of_the_text_is_a_json_figure(case, capsys):
    name, *options = case
    main(["replay", str(RECORDINGS / name), "--json", *options])
    report = json.loads(capsys.readouterr().out)
    assert _unexplained(report) == []
    assert _unexplained(_perturbed(report)) == []


def test_a_changed_json_figure_changes_the_text(capsys):
    main(["replay", str(RECORDINGS / "ardupilot_autorot_accept.tlog"), "--json"])
    report = json.loads(capsys.readouterr().out)
    compass = report["compasses"][2]
    compass["heading_error_deg"] = 0.0123
    compass["onboard"]["heading_error_deg"] = 0.0456
    compass["onboard"]["agree_within_deg"] = 0.0789
    compass["rotation"]["best_rms_deg"] = 7.77
    text = format_report(report)
    assert "0.01° predicted after" in text and "ours ±0.01° predicted; onboard 0.05° from ours" in text
    assert "they agree within our uncertainty (±0.08°)" in text
    assert "confirmed by the attitude (7.8° RMS)" in text

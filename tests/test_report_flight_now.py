"""The flight report's "heading error now" is explained: at the flight's mean current with no
motor compensation in force it is near 180° (true: the motors' field outweighs the horizontal
field), and the same figure at zero current shows the offsets' and matrix's own share
(recordings/flight_box_B_trim.tlog, a real ArduPilot SITL flight with 450 mG of interference)."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest

from gcs_magcal.cli import main
from gcs_magcal.report import format_report, now_line

FLIGHT = Path(__file__).resolve().parent.parent / "recordings" / "flight_box_B_trim.tlog"


@pytest.fixture(scope="module")
def report() -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["replay", str(FLIGHT), "--flight", "--json"]) == 0
    return json.loads(out.getvalue())


def test_now_at_zero_current_is_the_offsets_share(report: dict):
    c = report["compasses"][0]
    before = c["before"]
    assert before["heading_error_deg"] > 150  # at ~29 A the uncompensated motors dominate
    # compass 0 is 81 mG off in force: ~20° at zero current; far below the figure at the mean current
    assert 5 < before["heading_error_zero_current_deg"] < 60
    assert before["motor_kind"] == "current" and 20 < before["mean_motor_input"] < 40


def test_text_says_why_now_is_large_from_the_json(report: dict):
    c = report["compasses"][0]
    line = now_line(c)
    b = c["before"]
    assert f"{b['heading_error_deg']:.1f}°" in line and f"{b['heading_error_zero_current_deg']:.1f}°" in line
    assert "outweighs the horizontal field" in line
    text = format_report(report)
    assert "now, why" in text and "at 0 A (offsets and matrix alone)" in " ".join(text.split())
    # a tumble's report has no such line
    tumble = {k: v for k, v in c.items() if k != "before"} | {"before": {"heading_error_deg": 3.0}}
    assert now_line(tumble) is None

"""The onboard choice follows its rule on both firmwares (issue 19, deliver 5): ``--yes`` takes
the result with the lower predicted heading error (docs/onboard.md), and the JSON says why,
with both heading figures.

The issue's case: PX4 whose one magnetometer is simulated (SIH / HIL), CAL_MAG1 holding an id
with no sensor behind it. The silent slot has no fit of ours, so it counted as "ours refused"
and ``--yes`` kept PX4's ±0.29° over our ±0.05°.
"""

from __future__ import annotations

import os

import pytest
from test_generations_session import sih_like_truth

from gcs_magcal.session.machine import SessionConfig
from gcs_magcal.session.onboard_driver import choose_default
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.sim import SimVehicle


@pytest.fixture(autouse=True)
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def compass(instance, ours_ok, ours_deg, status, onboard_deg, silent=False):
    return {"instance": instance, "accepted": ours_ok, "heading_error_deg": ours_deg, "silent": silent,
            "onboard": {"status": status, "offset_ut": [0, 0, 0], "heading_error_deg": onboard_deg}}


def test_a_silent_slot_does_not_hand_the_choice_to_the_onboard_result():
    choice = choose_default([compass(0, True, 0.05, "success", 0.29),
                             compass(1, False, None, "success", None, silent=True)])
    assert choice.choice == "ours" and choice.compasses == (0,)
    assert (choice.ours_heading_deg, choice.onboard_heading_deg) == (0.05, 0.29)
    assert "±0.05°" in choice.why and "0.29°" in choice.why


def test_an_unknown_onboard_figure_never_wins_and_the_rule_holds_otherwise():
    assert choose_default([compass(0, True, 0.3, "success", None)]).choice == "ours"
    won = choose_default([compass(0, True, 0.3, "success", 0.1)])
    assert won.choice == "onboard" and won.to_dict()["why"].startswith("both passed; the onboard result is 0.10°")
    assert choose_default([compass(0, False, 0.3, "success", 0.9)]).to_dict() == {
        "default": "onboard", "why": "only the onboard result passed (ours was refused by the gate)",
        "ours_heading_deg": 0.3, "onboard_heading_deg": 0.9, "compasses": [0]}


def _run_yes(sim: SimVehicle):
    url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
    options = LiveOptions(url=url, config=SessionConfig(onboard=True, max_collect_s=300.0), onboard=True, yes=True)
    with open(os.devnull, "w") as quiet:
        return SessionRunner(options, out=quiet, prompt=lambda _question: False).run()


def _assert_the_rule(report):
    run = report["onboard_run"]
    why = run["why"]
    speaking = [c for c in report["compasses"] if not c.get("silent")]
    ours = max(c["heading_error_deg"] for c in speaking)
    theirs = max(c["onboard"]["heading_error_deg"] for c in speaking)
    assert (why["ours_heading_deg"], why["onboard_heading_deg"]) == (pytest.approx(ours), pytest.approx(theirs))
    assert run["choice"] == why["default"] == ("onboard" if theirs < ours else "ours")


@pytest.mark.timeout(240)
def test_px4_yes_with_a_silent_slot_keeps_the_result_with_the_lower_heading_error():
    with SimVehicle("px4", truth=sih_like_truth(), motion="sides", speed=10.0, seed=4) as sim:
        result = _run_yes(sim)
    report = result.report
    assert [c["silent"] for c in report["compasses"]] == [False, True]
    assert report["compasses"][0]["accepted"] and report["compasses"][0]["onboard"]["status"] == "success"
    _assert_the_rule(report)
    assert report["onboard_run"]["why"]["compasses"] == [0]


@pytest.mark.timeout(240)
def test_ardupilot_yes_keeps_the_result_with_the_lower_heading_error():
    with SimVehicle("ardupilot", seed=5, motion="tumble", speed=10.0) as sim:
        result = _run_yes(sim)
    report = result.report
    assert all(c["accepted"] and c["onboard"]["status"] == "success" for c in report["compasses"])
    _assert_the_rule(report)

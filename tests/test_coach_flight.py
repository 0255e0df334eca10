"""The coach in flight mode (coach_flight.FlightCoach): synthetic flight histories in, advice out."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_magcal.attitude import q_from_euler
from gcs_magcal.coach.flight import MAX_RATE_DPS, MOTOR_HOLD_S, FlightCoach
from gcs_magcal.fit import synthetic as syn


def _feed(coach: FlightCoach, t, roll, pitch, yaw, motor, airborne=True) -> FlightCoach:
    for i in range(len(t)):
        coach.observe_attitude(t[i], q_from_euler(roll[i], pitch[i], yaw[i]), airborne)
        coach.observe_motor(t[i], motor[i], airborne)
    return coach


def _heads(advice: list[str]) -> list[str]:
    return [a.split(" (")[0] for a in advice]


def test_a_whole_flight_needs_nothing_more_and_is_done():
    f = syn.flight_history(np.random.default_rng(0), 180.0, 10.0)
    coach = _feed(FlightCoach("current"), f["time_s"], f["roll"], f["pitch"], f["yaw"], f["current_a"])
    assert coach.missing() == []
    advice = coach.advice()
    assert advice.done and advice.progress == 1.0 and advice.target_q is None


def test_the_flight_so_far_names_each_missing_part_in_turn():
    """Box legs only: no circle done yet, no bank, no climb; then each part of the flight
    removes its own advice."""
    f = syn.flight_history(np.random.default_rng(1), 180.0, 10.0)
    n = len(f["time_s"])
    coach = FlightCoach("current")
    cut = [int(n * s) for s in (0.2, 0.75, 0.85, 1.0)]
    seen = []
    start = 0
    for end in cut:
        sl = slice(start, end)
        _feed(coach, f["time_s"][sl], f["roll"][sl], f["pitch"][sl], f["yaw"][sl], f["current_a"][sl])
        seen.append(_heads(coach.missing()))
        start = end
    assert seen[0] == ["fly a full circle", "bank both ways", "climb at high throttle", "descend at low throttle"]
    assert seen[1] == ["climb at high throttle", "descend at low throttle"]  # circles both ways flown
    assert seen[2] == ["descend at low throttle"]  # the climb drew 1.6× hover current
    assert seen[3] == []
    assert coach.progress() == 1.0


def test_constant_current_never_determines_the_motor_term():
    f = syn.flight_history(np.random.default_rng(2), 180.0, 10.0)
    flat = np.full(len(f["time_s"]), 28.0) + np.random.default_rng(3).normal(0, 0.3, len(f["time_s"]))
    coach = _feed(FlightCoach("current"), f["time_s"], f["roll"], f["pitch"], f["yaw"], flat)
    assert _heads(coach.missing()) == ["climb at high throttle", "descend at low throttle"]
    assert 0.6 < coach.progress() < 1.0


def test_a_short_burst_of_current_is_not_enough():
    """Above 1.25× hover for less than MOTOR_HOLD_S does not count as a climb."""
    t = np.arange(0, 60, 0.1)
    current = np.full(len(t), 20.0)
    current[(t > 10) & (t < 10 + MOTOR_HOLD_S / 2)] = 40.0
    current[(t > 30) & (t < 30 + 2 * MOTOR_HOLD_S)] = 8.0
    zeros = np.zeros(len(t))
    coach = _feed(FlightCoach("current"), t, zeros, zeros, zeros, current)
    assert _heads(coach.missing())[-1] == "climb at high throttle"
    assert "descend at low throttle" not in _heads(coach.missing())


def test_throttle_mode_judges_the_throttle_and_says_so():
    t = np.arange(0, 60, 0.1)
    throttle = np.where((t > 20) & (t < 30), 0.7, 0.45)
    zeros = np.zeros(len(t))
    coach = _feed(FlightCoach("throttle"), t, zeros, zeros, zeros, throttle)
    missing = coach.missing()
    # 0.7 ≥ 1.25 × 0.45 for 10 s: the climb is there; nothing below 0.75 × 0.45
    assert _heads(missing) == ["fly a full circle", "bank both ways", "descend at low throttle"]
    assert missing[-1].startswith("descend at low throttle (the throttle well below hover")


def test_on_the_ground_and_in_fast_turns_nothing_counts():
    f = syn.flight_history(np.random.default_rng(4), 180.0, 10.0)
    grounded = _feed(FlightCoach("current"), f["time_s"], f["roll"], f["pitch"], f["yaw"], f["current_a"],
                     airborne=False)
    assert grounded.n_attitudes == 0
    assert grounded.advice().instruction.startswith("take off and climb above 3 m")
    # a pirouette at twice the fit's rate limit: every heading, none usable
    t = np.arange(0, 30, 0.1)
    yaw = np.radians(2 * MAX_RATE_DPS) * t
    spun = _feed(FlightCoach(None), t, np.zeros(len(t)), np.zeros(len(t)), yaw, np.zeros(len(t)))
    assert spun.n_attitudes == 0
    assert _heads(spun.missing())[0] == "fly a full circle"


@pytest.mark.parametrize("bank_deg, expected", [(15.0, "bank both ways"), (-15.0, "bank both ways"), (0.0, None)])
def test_one_way_banks_ask_for_the_other(bank_deg, expected):
    t = np.arange(0, 60, 0.1)
    yaw = np.radians(10.0) * t  # a slow full circle, 6 times round
    roll = np.full(len(t), np.radians(bank_deg))
    if expected is None:  # half the time each way
        roll = np.where(t < 30, np.radians(15.0), np.radians(-15.0))
    coach = _feed(FlightCoach(None), t, roll, np.zeros(len(t)), yaw, np.zeros(len(t)))
    assert _heads(coach.missing()) == ([expected] if expected else [])

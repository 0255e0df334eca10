"""Flight mode's advice (coach.flight_missing): what the next flight must add."""

from __future__ import annotations

import numpy as np

from gcs_magcal.coach.tumble import flight_missing
from gcs_magcal.fit import synthetic as syn


def test_a_full_flight_needs_nothing_more():
    f = syn.flight_history(np.random.default_rng(0), 180.0, 10.0)
    assert flight_missing(f["yaw"], f["roll"], motor_determined=True) == []


def test_a_straight_line_at_constant_throttle_lacks_all_three():
    n = 600
    advice = flight_missing(np.full(n, 0.3), np.full(n, np.radians(1.0)), motor_determined=False)
    assert [a.split(" (")[0].split(":")[0] for a in advice] == [
        "fly a full circle", "bank both ways", "climb at high throttle, then descend"]
    assert "11 of 12 heading sectors" in advice[0]


def test_banking_one_way_only_is_not_enough():
    yaw = np.linspace(0, 2 * np.pi, 720)
    advice = flight_missing(yaw, np.full(720, np.radians(15.0)), motor_determined=True)
    assert advice == ["bank both ways (roll past ±5°, a circle each way)"]

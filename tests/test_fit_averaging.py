"""ArduPilot's compass value is the mean of its readings over each 100 ms: a turning field comes
out short, and fit.averaging lengthens it back from the chord between neighbours."""

from __future__ import annotations

import numpy as np

from gcs_magcal.fit.averaging import undo_averaging_shrink


def _averaged_turn(rate_dps: float, axis: np.ndarray, n: int = 50, per: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """A 50 µT field turning at ``rate_dps`` about ``axis``, read at 100 Hz, logged at 10 Hz as the
    mean of each ten readings; offset (10, −5, 3) µT."""
    t = np.arange(n * per) / 100.0
    ang = np.radians(rate_dps) * t
    a = axis / np.linalg.norm(axis)
    v0 = np.array([30.0, 0.0, 40.0])
    # Rodrigues
    v = (v0 * np.cos(ang)[:, None] + np.cross(a, v0) * np.sin(ang)[:, None]
         + a * (a @ v0) * (1 - np.cos(ang))[:, None])
    mean = v.reshape(n, per, 3).mean(axis=1)
    return mean + np.array([10.0, -5.0, 3.0]), t.reshape(n, per)[:, -1]


def test_a_turning_fields_length_comes_back():
    centre = np.array([10.0, -5.0, 3.0])
    for axis in (np.array([0, 0, 1.0]), np.array([1.0, 1, 0]), np.array([0.3, -1, 0.5])):
        logged, t = _averaged_turn(60.0, axis)
        short = np.linalg.norm(logged - centre, axis=1)[1:-1]
        assert np.all(50.0 - short > 0.005)  # the averaging shortens it (up to 0.02 µT at 60°/s)
        fixed = np.linalg.norm(undo_averaging_shrink(logged, t, centre) - centre, axis=1)[1:-1]
        assert np.max(np.abs(fixed - 50.0)) < 0.1 * np.max(50.0 - short)


def test_still_values_and_gaps_are_left_alone():
    centre = np.zeros(3)
    still = np.tile([20.0, 0.0, 30.0], (5, 1))
    assert np.array_equal(undo_averaging_shrink(still, np.arange(5) * 0.1, centre), still)
    logged, t = _averaged_turn(60.0, np.array([0, 0, 1.0]))
    t[20:] += 5.0  # a gap: the chord across it is no sweep
    out = undo_averaging_shrink(logged, t, centre)
    assert np.array_equal(out[19:21], logged[19:21]) and np.array_equal(out[[0, -1]], logged[[0, -1]])

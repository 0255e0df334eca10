"""Change detection on offset histories (pure), and the simulated fleet archive's own truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gcs_magcal.fleet.analysis import analyse_log
from gcs_magcal.fleet.history import MODEL_FLOOR_UT, find_change
from gcs_magcal.sim.fleet import KINDS, STEP_UT, write_archive


def _series(n: int, sigma: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 2.0 + rng.uniform(0, 0.5, n)
    x = np.array([10.0, -20.0, 5.0]) + rng.normal(0, sigma, (n, 3))
    return t, x, np.full((n, 3), np.hypot(sigma, MODEL_FLOOR_UT))


def test_noise_within_its_sigma_is_no_change():
    for seed in range(300):
        t, x, s = _series(20, 0.1, seed)
        assert find_change(t, x, s, 1.5) is None, seed


def test_a_step_is_dated_between_the_two_flights_around_it():
    t, x, s = _series(20, 0.1, 1)
    x[11:, 1] += 4.0
    change = find_change(t, x, s, 1.5)
    assert change is not None and change.kind == "step" and change.at == 11
    assert change.delta[1] == pytest.approx(4.0, abs=0.2) and change.z > 20


def test_a_slow_drift_is_not_called_a_step():
    t, x, s = _series(20, 0.1, 2)
    x[8:, 0] += 0.25 * (t[8:] - t[7])
    change = find_change(t, x, s, 1.5)
    assert change is not None and change.kind == "drift" and abs(change.at - 8) <= 2
    assert change.rate_per_day[0] == pytest.approx(0.25, rel=0.15)


def test_a_step_too_small_to_matter_is_not_reported():
    t, x, s = _series(20, 0.02, 3)
    x[10:, 2] += 0.6  # many σ, but 6 mG: a heading change of well under a degree
    assert find_change(t, x, s, 1.5) is None


def test_archive_truth_stays_out_of_the_logs_and_the_replay_finds_it(tmp_path):
    truth = write_archive(tmp_path, n_vehicles=2, n_flights=4, seed=5)
    assert [v["kind"] for v in truth["vehicles"]] == list(KINDS[:2])
    assert json.loads((tmp_path / "truth.json").read_text()) == json.loads(json.dumps(truth))
    step = truth["vehicles"][1]
    for log in step["logs"]:
        data = (tmp_path / log["log"]).read_bytes()
        assert b"step" not in data and b"truth" not in data and b"clean" not in data
    k = step["event_flight"]
    moved = np.subtract(step["logs"][k]["offset_ut"], step["logs"][k - 1]["offset_ut"])
    assert np.linalg.norm(moved) == pytest.approx(STEP_UT, rel=0.2)
    # the per-log analysis finds the truth's offset within a few σ on every log
    for log in step["logs"]:
        row = analyse_log(tmp_path / log["log"], "h").rows[0]
        error = np.abs(np.subtract(row["offset_ut"], log["offset_ut"]))
        assert (error < 4 * np.hypot(row["offset_std_ut"], MODEL_FLOOR_UT)).all(), (error, row["offset_std_ut"])

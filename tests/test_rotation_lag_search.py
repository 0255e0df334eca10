"""check_rotation_timed's lag search scores only the rotations that could still win at each lag;
it must choose the lag an exhaustive search (every rotation at every lag) chooses.

The exhaustive search is written out here from the public pieces (pairing, residuals, trimmed
RMS) and the module's rule: the smallest score of any rotation, a tie (1e-9°) to the smaller |τ|.
"""

import numpy as np
import pytest

from gcs_magcal.attitude import q_from_axis_angle, q_to_matrices
from gcs_magcal.checks.rotation import (
    MAX_LAG_US,
    MIN_SAMPLES,
    check_rotation_timed,
    pair_attitudes,
    residuals_deg,
    trimmed_rms,
)
from gcs_magcal.firmware import rotations as rot

FIELD_NED_UT = np.array([21.5, 1.4, 43.3])


def exhaustive_lag_us(t, corrected, ta, qa, firmware, frame, step_us=20_000):
    rotations = [r.matrix for r in rot.candidates(firmware)]
    best_lag, best_score = 0, np.inf
    for lag in range(-MAX_LAG_US, MAX_LAG_US + 1, step_us):
        q, ok = pair_attitudes(t + lag, ta, qa)
        if ok.sum() < MIN_SAMPLES:
            continue
        score = float(trimmed_rms(residuals_deg(corrected[ok], q[ok], FIELD_NED_UT, rotations, frame)).min())
        if score < best_score - 1e-9 or (abs(score - best_score) <= 1e-9 and abs(lag) < abs(best_lag)):
            best_lag, best_score = lag, score
    return best_lag


def session(seed, *, true, skew_us, rate_deg_s=60.0, noise_ut=0.3, burst=0, att_end_s=None, shuffle=False,
            dense=False):
    """Samples of a compass mounted ``true`` (corrected, in its sensor frame) and an attitude stream
    whose clock is ``skew_us`` ahead; optionally a disturbed burst, an attitude stream that stops
    early (stale samples at some lags only), samples out of time order, a dense (repeated) log."""
    rng = np.random.default_rng(seed)
    ta = np.arange(0, 40e6, 20e3 if dense else 100e3)
    axis = rng.normal(size=3)
    qa = np.array([q_from_axis_angle(axis, np.radians(rate_deg_s) * s * 1e-6 + 0.3 * np.sin(s * 1e-6)) for s in ta])
    if dense:  # every attitude sent twice, as a log with two copies of the stream interleaved
        ta, qa = np.repeat(ta, 2), np.repeat(qa, 2, axis=0)
    t = np.sort(rng.uniform(1e6, 39e6, 600))
    q_true, _ = pair_attitudes(t, ta, qa)
    body = np.einsum("nji,j->ni", q_to_matrices(q_true), FIELD_NED_UT)
    sensor = body @ np.linalg.inv(rot.lookup("ardupilot", true).matrix).T + rng.normal(0, noise_ut, (len(t), 3))
    if burst:
        sensor[100:100 + burst] += rng.normal(0, 15.0, (burst, 3))
    if att_end_s is not None:
        keep = ta < att_end_s * 1e6
        ta, qa = ta[keep], qa[keep]
    t_mag = t - skew_us
    if shuffle:
        order = rng.permutation(len(t_mag))
        t_mag, sensor = t_mag[order], sensor[order]
    return t_mag, sensor, ta, qa


@pytest.mark.parametrize("case", [
    dict(seed=0, true=0, skew_us=80e3),
    dict(seed=1, true=6, skew_us=-140e3),  # a wrong rotation in force
    dict(seed=2, true=0, skew_us=0.0, noise_ut=3.0, rate_deg_s=5.0),  # slow and noisy: lags hardly differ
    dict(seed=3, true=4, skew_us=200e3, burst=60),
    dict(seed=4, true=0, skew_us=60e3, att_end_s=38.95),  # the last samples are stale at the later lags
    dict(seed=5, true=2, skew_us=-40e3, shuffle=True),  # samples out of time order (a log whose clock reset)
    dict(seed=6, true=0, skew_us=100e3, dense=True),
    dict(seed=7, true=0, skew_us=290e3, rate_deg_s=20.0),  # near the edge of the search
])
def test_the_pruned_lag_search_chooses_the_exhaustive_lag(case) -> None:
    t, c, ta, qa = session(**case)
    frame = np.eye(3)
    check = check_rotation_timed(t, c, ta, qa, FIELD_NED_UT, firmware="ardupilot",
                                 in_force=rot.lookup("ardupilot", 0), frame_rotation=frame)
    assert check.attitude_lag_ms * 1000.0 == exhaustive_lag_us(t, c, ta, qa, "ardupilot", frame)


def test_px4_lag_search_matches_too() -> None:
    t, c, ta, qa = session(8, true=0, skew_us=-60e3)
    check = check_rotation_timed(t, c, ta, qa, FIELD_NED_UT, firmware="px4", in_force=rot.lookup("px4", 0))
    assert check.attitude_lag_ms * 1000.0 == exhaustive_lag_us(t, c, ta, qa, "px4", np.eye(3))
    assert check.attitude_lag_ms == pytest.approx(-60.0, abs=20.0)


def test_shared_pairings_give_each_compass_its_own_answer() -> None:
    """Two compasses sampled at the same instants share the lag search's pairings; a third at
    other instants does not get theirs."""
    t, c, ta, qa = session(9, true=0, skew_us=80e3)
    _, c_other, _, _ = session(10, true=6, skew_us=80e3)
    t_late, c_late, _, _ = session(11, true=0, skew_us=-100e3)
    kw = dict(firmware="ardupilot", in_force=rot.lookup("ardupilot", 0))
    pairings: dict = {}
    for times, corrected in ((t, c), (t, c_other), (t_late, c_late)):
        shared = check_rotation_timed(times, corrected, ta, qa, FIELD_NED_UT, pairings=pairings, **kw)
        alone = check_rotation_timed(times, corrected, ta, qa, FIELD_NED_UT, **kw)
        assert (shared.status, shared.attitude_lag_ms, shared.best_rms_deg()) == \
               (alone.status, alone.attitude_lag_ms, alone.best_rms_deg())
    assert len(pairings) == 2  # one entry per set of sample times

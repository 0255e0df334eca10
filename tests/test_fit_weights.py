"""What the session's fit is fed: every accepted sample, de-duplicated and evenly spread over the
sphere (``coverage.even_rows``, ``CalibrationSession.fit_samples``), not the coverage-thinned set."""

from __future__ import annotations

import numpy as np
from test_session_machine import TRUE, collecting, raw_samples, sample

from gcs_magcal import events as ev
from gcs_magcal.coach.coverage import NUM_SECTIONS, even_rows, sections_of
from gcs_magcal.fit import fit
from gcs_magcal.fit import synthetic as syn


def test_even_rows_keeps_an_even_sphere_whole_and_caps_a_crowded_section():
    rng = np.random.default_rng(2)
    u = syn.body_directions(rng, 4000)
    sections = sections_of(u)
    assert np.array_equal(even_rows(sections), np.arange(len(u)))  # even motion: nothing dropped
    crowded = np.r_[sections, np.full(3000, sections[0])]  # then held still in one pose
    rows = even_rows(crowded)
    counts = np.bincount(crowded[rows], minlength=NUM_SECTIONS)
    median = np.median(np.bincount(sections, minlength=NUM_SECTIONS)[np.bincount(sections) > 0])
    assert counts[sections[0]] <= 3 * median and np.all(np.diff(rows) > 0)
    assert np.array_equal(np.sort(np.r_[rows[rows < 4000]]), np.flatnonzero(np.isin(np.arange(4000), rows)))
    capped = even_rows(crowded, max_rows=1000)
    assert 900 <= len(capped) <= 1000 and len(np.unique(crowded[capped])) == len(np.unique(sections))


def test_a_lingering_pose_with_a_drift_does_not_steer_the_offset():
    """1500 samples held in one pose, 0.3 µT off (a slow drift): counted as they came they pull
    the centre toward them; evenly spread they weigh as much as any other section."""
    errors_all, errors_even = [], []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        distortion, offset = syn.random_distortion(rng)
        u = syn.body_directions(rng, 4000)
        x = syn.samples(rng, np.vstack([u, np.tile(u[:1], (1500, 1))]), distortion, offset, 1.0)
        x[4000:] += 0.3
        rows = even_rows(sections_of(x - offset))
        errors_all.append(np.linalg.norm(fit(x, field_strength=50.0).calibration.offset - offset))
        errors_even.append(np.linalg.norm(fit(x[rows], field_strength=50.0).calibration.offset - offset))
    assert np.median(errors_even) < 0.7 * np.median(errors_all)


def test_session_fits_every_accepted_sample_once():
    session = collecting()
    raws = raw_samples(3000, seed=4)
    k = 0
    for raw in raws:  # each reading sent twice with two timestamps (ArduPilot RAW_IMU at 20 Hz)
        for _ in range(2):
            session.handle(sample(1_000_000 + 50_000 * k, raw))
            k += 1
    (track,) = session.tracks.values()
    used = session.fit_samples(track)
    assert track.n_samples == 6000 and len(used) == 3000  # the repeats are one measurement
    kept = track.coverage.kept_ut
    assert len(kept) < 0.6 * len(used)
    session.handle(ev.StopCollect("enough"))
    (outcome,) = session.outcomes
    assert outcome.accepted, outcome.reasons
    assert len(outcome.raw_ut) == 3000 and len(outcome.fit.inliers) == 3000  # the gate sees what was fitted
    thinned = fit(kept, field_strength=TRUE.field_strength)
    # the variance falls as 1/N: the uncertainty about √(len(kept)/3000) of the thinned set's
    assert outcome.fit.heading_error_deg < 0.85 * thinned.heading_error_deg
    np.testing.assert_allclose(outcome.fit.calibration.offset, TRUE.offset, atol=0.05)

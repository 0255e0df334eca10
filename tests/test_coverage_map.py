"""CoverageMap: angle-based thinning and re-binning when the centre estimate moves."""

import math

import numpy as np
import pytest

from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage import DEFAULT_MIN_ANGLE_DEG, CoverageMap


def great_circle(step_deg: float, radius_ut: float = 50.0, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = np.radians(np.arange(0.0, 360.0, step_deg))
    return radius_ut * np.c_[np.cos(a), np.sin(a), np.zeros_like(a)] + np.asarray(offset)


def test_thinning_angle_is_ardupilots():
    # CompassCalibrator: θ = ½·acos(cos A/(1 − cos A)), A = 4π/(3·596) + π/3 → 0.1100 rad.
    assert math.radians(DEFAULT_MIN_ANGLE_DEG) == pytest.approx(0.1100, abs=2e-4)


def test_samples_closer_than_the_angle_add_nothing():
    cal = Calibration(np.zeros(3), np.eye(3), 50.0)
    cov = CoverageMap(cal)
    kept = cov.extend(great_circle(1.0))
    # A 1° stream around a circle keeps one sample per ≥ 6.3°: 360/6.3 → 57 at most.
    assert 50 <= kept <= 57
    assert cov.n_seen == 360 and cov.n_kept == kept
    d = cov.directions()
    cosines = d @ d.T - 2 * np.eye(len(d))
    assert math.degrees(math.acos(cosines.max())) >= DEFAULT_MIN_ANGLE_DEG - 1e-9
    # The same point again is rejected.
    assert not cov.add(great_circle(1.0)[0])


def test_thinning_does_not_depend_on_the_offset_estimate():
    off = (40.0, -25.0, 10.0)
    a = CoverageMap(Calibration(np.zeros(3), np.eye(3), 50.0))
    b = CoverageMap(Calibration(np.array(off), np.eye(3), 50.0))
    assert a.extend(great_circle(1.0, offset=off)) == b.extend(great_circle(1.0, offset=off))


def test_before_any_fit_thinning_keeps_more_not_less():
    # No estimate yet: chord measured against 20 µT, so a 50 µT field keeps ~2.5× as many.
    fresh = CoverageMap()
    fitted = CoverageMap(Calibration(np.zeros(3), np.eye(3), 50.0))
    assert fresh.extend(great_circle(1.0)) > 2 * fitted.extend(great_circle(1.0))


def test_recentre_rebins_kept_samples_without_loss_or_double_count():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(1500, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    offset = np.array([60.0, -45.0, 30.0])  # larger than the field: raw directions are lopsided
    raw = 48.0 * v + offset
    cov = CoverageMap()
    cov.extend(raw)
    kept_before = cov.kept_ut
    lopsided = cov.fraction
    cov.recentre(Calibration(offset, np.eye(3), 48.0))
    assert np.array_equal(cov.kept_ut, kept_before)  # the kept set is unchanged
    assert cov.section_counts.sum() == cov.n_kept  # each kept sample counted exactly once
    assert lopsided < 0.5 < 0.95 < cov.fraction
    # Re-centring again on the same estimate changes nothing.
    mask = cov.mask.copy()
    cov.recentre(Calibration(offset, np.eye(3), 48.0))
    assert np.array_equal(cov.mask, mask) and cov.section_counts.sum() == cov.n_kept


def test_sections_follow_the_estimate_when_it_moves():
    # One sample, seen from two centres: its section follows the direction from the centre.
    cov = CoverageMap(Calibration(np.zeros(3), np.eye(3), 50.0))
    sample = np.array([3.0, 4.0, 50.0])
    cov.add(sample)
    up = cov.mask.copy()
    cov.recentre(Calibration(2 * sample, np.eye(3), 50.0))
    assert cov.n_lit == 1 and not np.array_equal(cov.mask, up)
    assert np.flatnonzero(cov.mask)[0] == (np.flatnonzero(up)[0] + 40) % 80  # now seen from above


def test_non_finite_samples_are_refused_and_counted():
    cov = CoverageMap()
    assert not cov.add([np.nan, 1.0, 2.0])
    assert not cov.add([np.inf, 1.0, 2.0])
    assert cov.n_seen == 2 and cov.n_rejected_nonfinite == 2 and cov.n_kept == 0
    with pytest.raises(ValueError):
        CoverageMap(min_angle_deg=120)


def test_refine_shrinks_the_spacing_down_to_a_floor():
    cov = CoverageMap()
    assert cov.refine()
    assert cov.min_angle_deg == pytest.approx(DEFAULT_MIN_ANGLE_DEG / math.sqrt(2))
    while cov.refine():
        pass
    assert cov.min_angle_deg == 1.0


def _tumble(rng: np.random.Generator, n: int, radius_ut: float = 40.0) -> np.ndarray:
    """A slow random walk over the sphere, as a stream arrives: consecutive samples lie close."""
    t = np.cumsum(rng.normal(0, 0.05, (n, 2)), axis=0)
    v = np.c_[np.sin(t[:, 0]) * np.cos(t[:, 1]), np.sin(t[:, 0]) * np.sin(t[:, 1]), np.cos(t[:, 0])]
    return radius_ut * v + np.array([10.0, -5.0, 3.0]) + rng.normal(0, 0.2, (n, 3))


@pytest.mark.parametrize("seed", range(4))
def test_extend_decides_as_add_one_by_one(seed):
    # extend's shortcuts (anchors, the triangle inequality, the greedy pass) must keep exactly
    # the samples add keeps, in the same order, with the same counts; also after recentre/refine
    rng = np.random.default_rng(seed)
    raw = _tumble(rng, 5000)
    if seed % 2:  # every reading sent twice, as ArduPilot's RAW_IMU does
        raw = np.repeat(raw[:2500], 2, axis=0)
    raw[rng.choice(len(raw), 20, replace=False)] = np.nan
    cal = None if seed == 0 else Calibration(np.array([10.0, -5.0, 3.0]), np.eye(3) + rng.normal(0, 0.05, (3, 3)),
                                             40.0)
    one, bulk = CoverageMap(cal), CoverageMap(cal)
    kept_one = [one.add(r) for r in raw[:3000]]
    kept_bulk = bulk.extend(raw[:1200]) + bulk.extend(raw[1200:3000])
    assert sum(kept_one) == kept_bulk > 50
    if seed == 3:
        moved = Calibration(np.zeros(3), np.eye(3) * 1.1, 44.0)
        one.recentre(moved)
        bulk.recentre(moved)
    one.refine()
    bulk.refine()
    kept_one += [one.add(r) for r in raw[3000:]]
    kept_bulk += bulk.extend(raw[3000:])
    assert np.array_equal(one.kept_ut, bulk.kept_ut)
    assert (one.n_seen, one.n_rejected_nonfinite) == (bulk.n_seen, bulk.n_rejected_nonfinite) == (5000, 20)


def test_samples_exactly_one_chord_away_are_decided_alike():
    # at the limit the faster paths defer to one arithmetic: add and extend agree there too
    cal = Calibration(np.zeros(3), np.eye(3), 50.0)
    one, bulk = CoverageMap(cal), CoverageMap(cal)
    chord = 2 * math.sin(math.radians(one.min_angle_deg) / 2) * 50.0
    base = np.array([50.0, 0.0, 0.0])
    # six points one chord (± a hair) from the first kept sample and from their neighbours
    ring = [base + chord * (1 + s) * np.array([0.0, math.cos(a), math.sin(a)])
            for a in np.radians(np.arange(0, 360, 60)) for s in (-1e-13, 0.0, 1e-13)]
    assert one.add(base) and bulk.extend(base[None]) == 1
    kept_one = [one.add(r) for r in ring]
    bulk.extend(np.array(ring))
    assert 1 < one.n_kept == bulk.n_kept == 1 + sum(kept_one)
    assert np.array_equal(one.kept_ut, bulk.kept_ut)


def test_without_a_spacing_every_repeat_is_kept_alike():
    raw = np.repeat(_tumble(np.random.default_rng(5), 50), 2, axis=0)
    one, bulk = CoverageMap(min_angle_deg=0.0), CoverageMap(min_angle_deg=0.0)
    assert sum(one.add(r) for r in raw) == bulk.extend(raw) == 100


def test_offered_samples_are_judged_before_any_read():
    raw = _tumble(np.random.default_rng(6), 4000)
    one, queued = CoverageMap(), CoverageMap()
    for r in raw[:1500]:
        one.add(r)
    for start in range(0, 1500, 100):
        queued.offer(raw[start:start + 100])
    assert queued.n_kept == one.n_kept and queued.n_seen == 1500  # a read judges the queue
    queued.offer(raw[1500:2000])
    for r in raw[1500:2000]:
        one.add(r)
    assert queued.add(raw[2000]) == one.add(raw[2000])  # so does add, first
    queued.offer(raw[2001:3000])
    for r in raw[2001:3000]:
        one.add(r)
    moved = Calibration(np.array([10.0, -5.0, 3.0]), np.eye(3) * 1.05, 40.0)
    queued.recentre(moved)  # the queue is judged under the estimate it was offered with
    one.recentre(moved)
    queued.offer(raw[3000:])
    for r in raw[3000:]:
        one.add(r)
    assert np.array_equal(queued.kept_ut, one.kept_ut) and queued.n_seen == one.n_seen == 4000

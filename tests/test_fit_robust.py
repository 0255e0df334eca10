"""Non-finite rows are dropped and counted; outliers are flagged and do not drag the fit."""

import numpy as np
import pytest

from gcs_magcal import fit
from gcs_magcal.fit import FitError
from gcs_magcal.fit import synthetic as syn


def _clean(seed=0, n=800, noise=0.4):
    rng = np.random.default_rng(seed)
    d, b = syn.random_distortion(rng, 50.0)
    return rng, syn.samples(rng, syn.body_directions(rng, n), d, b, noise), b


def test_nan_and_inf_rows_are_dropped_and_counted():
    rng, x, b = _clean(1)
    bad = rng.choice(len(x), 25, replace=False)
    x[bad[:10], 0] = np.nan
    x[bad[10:20], 2] = np.inf
    x[bad[20:], 1] = -np.inf
    res = fit(x)
    assert res.n_nonfinite == 25
    assert res.inliers.shape == (len(x),)
    assert not res.inliers[bad].any()
    assert np.allclose(res.calibration.offset, b, atol=0.15)


def test_outliers_are_flagged_and_do_not_drag_the_fit():
    rng, x, _ = _clean(2)
    ref = fit(x)
    hit = rng.choice(len(x), 40, replace=False)  # 5 %: a screwdriver next to the sensor
    x_bad = x.copy()
    x_bad[hit] += np.array([25.0, -15.0, 10.0]) + rng.normal(scale=3, size=(40, 3))
    res = fit(x_bad)
    assert res.inliers[hit].sum() <= 2
    assert (~res.inliers).sum() <= 40 + 5
    assert np.linalg.norm(res.calibration.offset - ref.calibration.offset) < 0.1
    plain = fit(x_bad, robust=False)
    assert plain.inliers.all()
    assert np.linalg.norm(plain.calibration.offset - ref.calibration.offset) > 0.5


def test_clean_gaussian_data_loses_almost_nothing():
    _, x, _ = _clean(3, n=3000)
    res = fit(x)
    assert res.n_used >= 2990


def test_noise_free_samples_are_all_inliers():
    _, x, b = _clean(4, noise=0.0)
    res = fit(x)
    assert res.inliers.all()
    assert np.allclose(res.calibration.offset, b, atol=1e-9)


def test_a_quarter_of_gross_outliers_is_survived():
    rng, x, b = _clean(5, n=600, noise=0.5)
    bad = rng.random(len(x)) < 0.25
    x[bad] = b + rng.normal(scale=80.0, size=(bad.sum(), 3))  # a cloud in and around the sphere
    res = fit(x)
    assert np.linalg.norm(res.calibration.offset - b) < 0.3
    assert res.inliers[bad].sum() <= 3 and res.inliers[~bad].mean() > 0.99


def test_samples_that_are_not_an_ellipsoid_are_refused():
    rng = np.random.default_rng(6)
    cloud = rng.normal(scale=40.0, size=(500, 3)) + np.array([10.0, 0.0, 0.0])
    with pytest.raises(FitError):
        fit(cloud)

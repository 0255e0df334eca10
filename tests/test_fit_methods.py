"""Each fit method on generated data: recovers b and A, ALS stays unbiased where LS is not."""

import numpy as np
import pytest

from gcs_magcal import FitResult, fit
from gcs_magcal.fit import synthetic as syn

H = 50.0


def _dataset(seed, n=600, noise=0.3, tilt=None, bias_ratio=1.5):
    rng = np.random.default_rng(seed)
    d, b = syn.random_distortion(rng, H, bias_max_ratio=bias_ratio)
    d *= H / np.linalg.det(d) ** (1 / 3)
    u = syn.body_directions(rng, n, tilt)
    return syn.samples(rng, u, d, b, noise), d, b


def _d_hat(res: FitResult):
    a = res.calibration.matrix
    return res.calibration.field_strength * np.linalg.inv(a)


@pytest.mark.parametrize("method", ["ls", "als", "ml"])
def test_ellipsoid_methods_recover_offset_and_matrix(method):
    x, d, b = _dataset(1)
    res = fit(x, method=method)
    assert res.method == method and res.model == "full"
    assert np.allclose(res.calibration.offset, b, atol=0.15)
    assert np.allclose(_d_hat(res), d, atol=0.3)
    assert np.allclose(res.calibration.matrix, res.calibration.matrix.T)
    assert np.all(np.linalg.eigvalsh(res.calibration.matrix) > 0)
    # |corrected| ≈ H (here the fitted radius) up to the noise
    assert abs(res.residual_rms - 0.3) < 0.08
    assert res.fitted_radius == pytest.approx(H, abs=0.2)


def test_baselines_give_their_models_and_rough_offsets():
    x, _, b = _dataset(2, bias_ratio=0.5)
    mm = fit(x, method="minmax")
    sp = fit(x, method="sphere")
    assert mm.model == "diagonal" and sp.model == "offset"
    assert np.allclose(sp.calibration.matrix, np.eye(3) * sp.calibration.matrix[0, 0])
    # baselines ignore the soft iron: offsets within a few µT, not the ML's tenths
    assert np.linalg.norm(mm.calibration.offset - b) < 8
    assert np.linalg.norm(sp.calibration.offset - b) < 8


def test_field_strength_anchors_the_corrected_magnitude():
    x, _, _ = _dataset(3)
    res = fit(x, field_strength=47.0)
    mags = np.linalg.norm(res.calibration.correct(x), axis=1)
    assert res.calibration.field_strength == 47.0
    assert np.median(mags) == pytest.approx(47.0, abs=0.1)
    assert res.fitted_radius == pytest.approx(H, abs=0.2)  # the raw radius is reported unchanged


def test_high_noise_ls_is_biased_and_als_ml_are_not():
    # σ = 8 µT (16 % of the field), averaged over a few sets so the bias stands out of the noise
    radii = {m: [] for m in ("ls", "als", "ml")}
    for seed in range(6):
        x, _, _ = _dataset(10 + seed, n=2000, noise=8.0)
        for m in radii:
            radii[m].append(fit(x, method=m, robust=False).fitted_radius)
    ls, als, ml = (np.mean(radii[m]) for m in ("ls", "als", "ml"))
    assert ls - H > 1.5  # plain LS inflates the radius by ~ σ²·(…)/H
    assert abs(als - H) < 0.6
    assert abs(ml - H) < 0.6


def test_noise_std_is_estimated():
    x, _, _ = _dataset(4, n=1500, noise=1.2)
    res = fit(x)
    assert res.noise_std == pytest.approx(1.2, rel=0.08)
    # the uncertainty follows: ~ σ·√(3/N) per axis on a full sphere
    assert np.all(res.offset_std < 0.1) and np.all(res.offset_std > 0.02)


def test_fast_path_for_many_samples_matches_the_full_fit():
    x, d, b = _dataset(5, n=30000, noise=0.5)
    res = fit(x)
    assert np.allclose(res.calibration.offset, b, atol=0.03)
    assert np.allclose(_d_hat(res), d, atol=0.06)


def test_offset_std_matches_monte_carlo_spread():
    rng = np.random.default_rng(6)
    d, b = syn.random_distortion(rng, H)
    errs, stds = [], []
    for _ in range(40):
        x = syn.samples(rng, syn.body_directions(rng, 400), d, b, 1.0)
        res = fit(x)
        errs.append(res.calibration.offset - b)
        stds.append(res.offset_std)
    ratio = np.std(errs, axis=0) / np.mean(stds, axis=0)
    assert np.all((ratio > 0.7) & (ratio < 1.4))


def test_fast_path_converges_on_thin_coverage_too(monkeypatch):
    from gcs_magcal.fit import core

    x, _, _ = _dataset(7, n=20000, noise=1.0, tilt=30)
    fast = fit(x)
    monkeypatch.setattr(core, "_ML_SUBSAMPLE", 10**9)
    full = fit(x)
    assert fast.model == full.model
    assert np.allclose(fast.calibration.offset, full.calibration.offset, atol=0.1 * full.offset_std.max())

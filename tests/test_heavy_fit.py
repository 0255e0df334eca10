"""Fitting for a heavy vehicle (yaw and tilt only): fit_from_current keeps what the data cannot give.

Synthetic samples m = D u + b + e (gcs_magcal.fit.synthetic) from attitudes yawed freely and
tilted at most 30°, with a *stale* current calibration (the soft iron has changed since it was
made): the fit relative to it must still find the true offsets where the data determine them,
say which parameters it kept, and never warn on a degenerate early fit.
"""

import warnings

import numpy as np
import pytest

from gcs_magcal.calibration import Calibration
from gcs_magcal.fit import NotPositiveDefiniteError, fit, fit_from_current
from gcs_magcal.fit.quadric import Ellipsoid
from gcs_magcal.fit.synthetic import body_directions, samples

H_UT = 48.4
INCLINATION_DEG = 64.0
# a distortion whose overall gain is 1 (det D^(1/3) = H): the raw radius is the field strength
D = np.array([[1.06, 0.03, -0.02], [0.03, 0.93, 0.04], [-0.02, 0.04, 1.0]])
D = D / np.cbrt(np.linalg.det(D)) * H_UT
B_UT = np.array([27.5, -60.9, 27.8])
TRUE = Calibration(B_UT, H_UT * np.linalg.inv(D), H_UT)
STALE = Calibration(np.zeros(3), np.diag([0.97, 1.04, 1.0]), H_UT)


def heavy_samples(n: int, tilt_deg: float, seed: int = 0, noise_ut: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return samples(rng, body_directions(rng, n, tilt_deg, INCLINATION_DEG), D, B_UT, noise_ut)


def test_with_enough_tilt_the_whole_matrix_is_fitted_and_nothing_kept():
    x = heavy_samples(1500, 30.0)
    result = fit_from_current(x, STALE, H_UT, inclination_deg=INCLINATION_DEG)
    assert result.model == "full" and result.kept_parameters == ()
    assert np.linalg.norm(result.calibration.offset - B_UT) < 1.5
    assert np.abs(result.calibration.offset - B_UT)[:2].max() < 0.5  # x, y: what heading needs
    np.testing.assert_allclose(result.calibration.matrix, TRUE.matrix, atol=0.02)
    # the same ellipsoid as a raw fit, so the same calibration and uncertainty (a frame change only)
    raw = fit(x, H_UT, inclination_deg=INCLINATION_DEG)
    np.testing.assert_allclose(result.calibration.offset, raw.calibration.offset, atol=0.1)  # σ_z ≈ 1 µT
    np.testing.assert_allclose(result.calibration.matrix, raw.calibration.matrix, atol=2e-3)
    assert result.heading_error_deg == pytest.approx(raw.heading_error_deg, rel=0.05)
    np.testing.assert_allclose(result.offset_std, raw.offset_std, rtol=0.05)


def test_a_model_the_data_cannot_support_keeps_the_current_matrix():
    x = heavy_samples(600, 30.0)
    current = Calibration(np.zeros(3), TRUE.matrix, H_UT)  # the soft iron in force is right
    offset = fit_from_current(x, current, H_UT, model="offset")
    assert offset.model == "offset" and "whole matrix" in offset.kept_parameters[0]
    np.testing.assert_allclose(offset.calibration.matrix, TRUE.matrix, atol=0.005)
    assert np.linalg.norm(offset.calibration.offset - B_UT) < 0.5
    diagonal = fit_from_current(x, STALE, H_UT, model="diagonal")
    assert "off-diagonals" in diagonal.kept_parameters[0]
    m = diagonal.calibration.matrix
    np.testing.assert_allclose(m, m.T)  # a symmetric slot can hold it
    assert np.all(np.linalg.eigvalsh(m) > 0)


def test_the_covariance_follows_the_frame_change():
    # a current matrix far from the identity: offsets in the raw frame are A0⁻¹ c, their σ too
    x = heavy_samples(1500, 30.0, seed=2)
    skew = Calibration(np.zeros(3), np.diag([1.5, 0.7, 1.0]), H_UT)
    result = fit_from_current(x, skew, H_UT, inclination_deg=INCLINATION_DEG)
    raw = fit(x, H_UT, inclination_deg=INCLINATION_DEG)
    np.testing.assert_allclose(result.offset_std, raw.offset_std, rtol=0.1)
    assert result.heading_error_deg == pytest.approx(raw.heading_error_deg, rel=0.1)


def test_a_current_matrix_that_is_not_positive_definite_is_refused():
    with pytest.raises(NotPositiveDefiniteError, match="in force"):
        fit_from_current(heavy_samples(200, 30.0), Calibration(np.zeros(3), -np.eye(3), H_UT), H_UT)


@pytest.mark.parametrize("shape", [np.zeros((3, 3)), np.full((3, 3), np.nan)])
def test_a_degenerate_ellipsoid_raises_instead_of_warning(shape):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(NotPositiveDefiniteError):
            _ = Ellipsoid(np.zeros(3), shape).radius

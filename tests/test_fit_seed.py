"""The seed chapter's own result (Figure 5.39, HMC5883L) is fitted back, and correct() has no flip."""

import numpy as np
import pytest

from gcs_magcal import fit
from gcs_magcal.fit import synthetic as syn

# seed's normalised correction matrix A/H (n.u.) and combined bias (µT)
A_SEED_NU = np.array([[0.0020, 0.0, 0.0], [0.0, 0.0020, 0.0003], [0.0, 0.0003, 0.0020]])
B_SEED_UT = np.array([-84.4699, -37.8363, -7.3886])
H = 50.0


def _seed_samples(n=2000, noise_ut=0.5, seed=0):
    rng = np.random.default_rng(seed)
    h_unit = syn.body_directions(rng, n)  # the true normalised field |h| = 1
    raw = np.linalg.solve(A_SEED_NU, h_unit.T).T + B_SEED_UT
    return raw + rng.normal(scale=noise_ut, size=raw.shape), h_unit


def test_seed_figure_5_39_is_fitted_back():
    raw, _ = _seed_samples()
    res = fit(raw, field_strength=H)
    cal = res.calibration
    assert res.model == "full"
    assert np.allclose(cal.offset, B_SEED_UT, atol=0.15)
    assert np.allclose(cal.normalized_matrix, A_SEED_NU, atol=4e-6)  # 0.2 % of the diagonal
    assert np.allclose(cal.matrix, H * A_SEED_NU, rtol=0, atol=2e-4)


@pytest.mark.parametrize("method", ["als", "ml"])
def test_seed_result_recovered_by_the_ellipsoid_methods(method):
    raw, _ = _seed_samples(seed=1)
    cal = fit(raw, field_strength=H, method=method).calibration
    assert np.allclose(cal.offset, B_SEED_UT, atol=0.2)
    assert np.allclose(cal.normalized_matrix, A_SEED_NU, atol=5e-6)


def test_corrected_vectors_not_just_magnitudes_match_the_truth():
    """A sign flip of b, A⁻¹ for A, or a transposed/rotated A keeps |corrected| but breaks this."""
    raw, h_unit = _seed_samples(noise_ut=0.05, seed=2)
    cal = fit(raw, field_strength=H).calibration
    corrected = cal.correct(raw)
    assert np.max(np.linalg.norm(corrected - H * h_unit, axis=1)) < 0.1
    # the headings of a level vehicle come out right (FRD, atan2(−y, x))
    psi = syn.level_turn_headings(36)
    h_level = syn.level_turn_directions(psi, 64.0)
    level_raw = np.linalg.solve(A_SEED_NU, h_level.T).T + B_SEED_UT
    err = np.angle(np.exp(1j * (syn.heading_rad(cal.correct(level_raw)) - psi)))
    assert np.degrees(np.abs(err).max()) < 0.05
    # and the flipped variants are really caught by the same check
    wrong_sign = (raw + cal.offset) @ cal.matrix.T
    wrong_inverse = (raw - cal.offset) @ np.linalg.inv(cal.matrix).T * H**2
    for wrong in (wrong_sign, wrong_inverse):
        assert np.max(np.linalg.norm(wrong - H * h_unit, axis=1)) > 5


def test_correct_applies_the_matrix_untransposed():
    """With a non-symmetric matrix a transposition in correct() shows (fits are symmetric, so it hides there)."""
    from gcs_magcal import Calibration

    m = np.array([[1.0, 0.2, 0.0], [-0.1, 0.9, 0.3], [0.05, 0.0, 1.1]])
    b = np.array([10.0, -20.0, 5.0])
    raw = np.array([[30.0, 4.0, -7.0], [-12.0, 40.0, 22.0]])
    cal = Calibration(b, m, 50.0)
    expected = np.array([m @ (r - b) for r in raw])
    assert np.allclose(cal.correct(raw), expected)
    assert not np.allclose(cal.correct(raw), (raw - b) @ m)
    assert np.allclose(cal.uncorrect(expected), raw)

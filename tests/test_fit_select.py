"""model="auto" never returns a wild matrix for a vehicle that can only be yawed."""

import numpy as np
import pytest

from gcs_magcal import fit
from gcs_magcal.fit import InsufficientCoverageError
from gcs_magcal.fit import synthetic as syn

H = 50.0


def _yaw_only(seed, tilt_deg, n=600, noise=0.5):
    rng = np.random.default_rng(seed)
    d, b = syn.random_distortion(rng, H, spread=0.08)
    d *= H / np.linalg.det(d) ** (1 / 3)
    return syn.samples(rng, syn.body_directions(rng, n, tilt_deg), d, b, noise), d, b


def test_full_sphere_gets_the_full_model():
    rng = np.random.default_rng(0)
    d, b = syn.random_distortion(rng, H)
    res = fit(syn.samples(rng, syn.body_directions(rng, 300), d, b, 0.5))
    assert res.model == "full" and not res.radius_held


def test_yaw_only_without_field_strength_falls_back_or_refuses():
    x, _, b = _yaw_only(1, tilt_deg=5)
    full = fit(x, model="full")  # forced: the vertical terms are not determined
    assert full.worst_relative_std > 0.1
    res = fit(x)
    assert res.model == "offset" and not res.radius_held
    assert np.linalg.norm(res.calibration.offset[:2] - b[:2]) < 3.5
    x_flat, _, _ = _yaw_only(1, tilt_deg=3)  # hardly tipped at all: not even a sphere is determined
    with pytest.raises(InsufficientCoverageError) as info:
        fit(x_flat)
    assert "-Z / up" in info.value.missing


def test_yaw_only_with_field_strength_holds_the_radius_and_stays_sane():
    x, d, b = _yaw_only(2, tilt_deg=10)
    res = fit(x, field_strength=H)
    assert res.radius_held
    assert res.worst_relative_std <= 0.04
    assert np.linalg.norm(res.calibration.offset - b) < 5
    cond = np.linalg.cond(res.calibration.matrix)
    assert cond < 1.5  # nothing wild: the true D has eigenvalues within ±8 %
    # corrected level headings are usable
    psi = syn.level_turn_headings(72)
    raw = syn.level_turn_directions(psi, 64.0) @ d.T + b
    err = np.angle(np.exp(1j * (syn.heading_rad(res.calibration.correct(raw)) - psi)))
    assert np.degrees(np.abs(err).max()) < 6


def test_explicit_offset_model_with_field_strength_is_offset_only():
    x, _, _ = _yaw_only(3, tilt_deg=30)
    res = fit(x, field_strength=H, model="offset")
    assert res.model == "offset" and res.radius_held
    assert np.allclose(res.calibration.matrix, np.eye(3))
    assert res.covariance[3:, 3:] == pytest.approx(np.zeros((6, 6)), abs=1e-12)


def test_tilt_45_keeps_the_full_model():
    x, _, _ = _yaw_only(4, tilt_deg=45)
    assert fit(x).model == "full"


def test_predicted_heading_error_is_reported_and_shrinks_with_coverage():
    x20, _, _ = _yaw_only(5, tilt_deg=20)
    rng = np.random.default_rng(5)
    d, b = syn.random_distortion(rng, H)
    xs = syn.samples(rng, syn.body_directions(rng, 600), d, b, 0.5)
    narrow, wide = fit(x20, field_strength=H), fit(xs)
    assert 0 < wide.heading_error_deg < narrow.heading_error_deg
    assert wide.heading_error_deg < 0.5

"""The predicted heading error is an honest 95 % bound on a level vehicle's worst heading error."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_magcal import Calibration
from gcs_magcal.fit import fit, quality
from gcs_magcal.report import level_heading_error_deg

NED = np.array([19.0, 3.0, 45.0])


def test_a_horizontal_offset_error_is_bounded_by_its_rayleigh_quantile():
    # an isotropic horizontal offset error: the heading error is one sinusoid whose amplitude is
    # Rayleigh-distributed; its 95 % quantile is √(−2 ln 0.05) σ = 2.45 σ, not 1.96 σ
    cal = Calibration(np.zeros(3), np.eye(3), 50.0)
    cov = np.zeros((9, 9))
    cov[:2, :2] = np.eye(2) * 0.1**2
    inc = np.degrees(np.arctan2(30.0, 40.0))  # horizontal field 40 µT
    rayleigh = np.sqrt(-2 * np.log(0.05)) * np.degrees(0.1 / 40.0)
    assert quality.heading_error_deg(cal, cov, inc) == pytest.approx(rayleigh, rel=0.03)


def test_the_bound_covers_the_worst_heading_in_95_percent_of_draws():
    rng = np.random.default_rng(5)
    truth = Calibration(np.array([12.0, -7.0, 20.0]), np.array([[1.03, 0.02, -0.01], [0.02, 0.97, 0.015],
                                                                  [-0.01, 0.015, 1.01]]), float(np.linalg.norm(NED)))
    u = rng.normal(size=(400, 3))
    field = u / np.linalg.norm(u, axis=1)[:, None] * truth.field_strength
    raw = truth.uncorrect(field) + rng.normal(scale=0.5, size=field.shape)
    res = fit(raw, field_strength=truth.field_strength, model="full")
    inc = float(np.degrees(np.arctan2(NED[2], np.hypot(NED[0], NED[1]))))
    bound = quality.heading_error_deg(res.calibration, res.covariance, inc)
    assert res.model == "full" and bound > 0
    # truths drawn from the fit's own covariance: the worst level heading error of the fit
    # against each must stay within the bound in 95 % of them (the old 1.96 σ at one heading: ~88 %)
    root = np.linalg.cholesky(res.covariance[:9, :9] + 1e-18 * np.eye(9))
    misses = 0
    draws = 1000
    for _ in range(draws):
        d = root @ rng.standard_normal(9)
        a = res.calibration.matrix.copy()
        for n, (j, k) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
            a[j, k] += d[3 + n]
            if j != k:
                a[k, j] += d[3 + n]
        drawn = Calibration(res.calibration.offset + d[:3], a, res.calibration.field_strength)
        misses += level_heading_error_deg(drawn, res.calibration, NED) > bound
    assert 0.035 <= misses / draws <= 0.07

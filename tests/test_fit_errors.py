"""Every way a fit is refused: a named error with a clear message, never a garbage calibration."""

import numpy as np
import pytest

from gcs_magcal import fit
from gcs_magcal.errors import ExitCode, InputError
from gcs_magcal.fit import (
    FitError,
    InsufficientCoverageError,
    NotPositiveDefiniteError,
    TooFewSamplesError,
)
from gcs_magcal.fit import synthetic as syn


def test_too_few_samples():
    rng = np.random.default_rng(0)
    x = syn.body_directions(rng, 5) * 50
    with pytest.raises(TooFewSamplesError, match="only 5 usable samples"):
        fit(x)
    with pytest.raises(TooFewSamplesError):
        fit(syn.body_directions(rng, 15) * 50, model="full")


def test_nan_rows_do_not_count_towards_the_minimum():
    x = np.full((30, 3), np.nan)
    x[:4] = [[50, 0, 0], [0, 50, 0], [0, 0, 50], [-50, 0, 0]]
    with pytest.raises(TooFewSamplesError, match="only 4"):
        fit(x)


def test_stationary_samples_are_refused_and_name_the_missing_directions():
    rng = np.random.default_rng(1)
    # a vehicle standing level, field pointing forward-down in the body frame, plus an offset
    x = np.array([20.0, -5.0, 40.0]) + np.array([10.0, 3.0, -2.0]) + rng.normal(scale=0.15, size=(5000, 3))
    with pytest.raises(InsufficientCoverageError) as info:
        fit(x)
    err = info.value
    assert "point the same way" in str(err)
    assert "-Z / up" in err.missing and "+Z / down" not in err.missing
    assert "-Z / up" in str(err) and err.hint
    assert isinstance(err, InputError) and err.exit_code == ExitCode.INPUT


def test_one_sided_coverage_is_refused():
    rng = np.random.default_rng(2)
    u = syn.body_directions(rng, 4000)
    u = u[u[:, 2] > 0.9]  # only a 26° cap around +Z: never seen from the sides or below
    x = syn.samples(rng, u, 50 * np.eye(3), np.array([30.0, 0, 0]), 1.0)
    with pytest.raises(InsufficientCoverageError) as info:
        fit(x)
    assert "-Z / up" in info.value.missing and "+X / forward" in info.value.missing


def test_not_positive_definite_quadric():
    rng = np.random.default_rng(3)
    # points on a one-sheet hyperboloid x² + y² − z² = 50²: no ellipsoid fits them
    t = rng.uniform(0, 2 * np.pi, 800)
    s = rng.uniform(-1.0, 1.0, 800)
    x = np.column_stack([50 * np.cosh(s) * np.cos(t), 50 * np.cosh(s) * np.sin(t), 50 * np.sinh(s)])
    with pytest.raises(NotPositiveDefiniteError):
        fit(x, method="ls", model="full")


def test_bad_arguments_and_shapes():
    x = np.ones((50, 3))
    with pytest.raises(FitError, match="unknown fit method"):
        fit(x, method="magic")
    with pytest.raises(FitError, match="unknown model"):
        fit(x, model="banana")
    with pytest.raises(FitError, match="shape"):
        fit(np.ones((50, 2)))
    with pytest.raises(FitError, match="field strength"):
        fit(x, field_strength=-3)
    with pytest.raises(FitError, match="numbers"):
        fit([["a", "b", "c"]] * 20)

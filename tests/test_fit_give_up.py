"""The fit's shortcuts for candidates the samples do not determine decide as the full work would.

A yaw-only ring does not determine a full ellipsoid: its ML minimum lies far along a flat valley and
Levenberg–Marquardt walks down it with a growing uncertainty until its step cap. ``refine`` may stop
once the predicted uncertainty is far past model selection's bar, and the robust rounds take only a
few steps while the inliers still change; model selection must pick what it picks without them.
"""

import numpy as np
import pytest

from gcs_magcal import fit
from gcs_magcal.fit import core, select
from gcs_magcal.fit import synthetic as syn
from gcs_magcal.fit.als import fit_als
from gcs_magcal.fit.ml import ShapeModel, covariance, refine
from gcs_magcal.fit.quadric import Normalisation

H = 50.0


def _yaw_only(seed: int, tilt_deg: float, n: int = 600, noise: float = 0.5, outliers: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d, b = syn.random_distortion(rng, H, spread=0.08)
    d *= H / np.linalg.det(d) ** (1 / 3)
    x = syn.samples(rng, syn.body_directions(rng, n, tilt_deg), d, b, noise)
    x[rng.choice(n, outliers, replace=False)] += rng.normal(0, 15.0, (outliers, 3))  # a tool near the sensor
    return x


def test_refine_on_a_ring_walks_off_and_the_early_stop_cuts_it_short() -> None:
    x_n = Normalisation.of(x := _yaw_only(1, tilt_deg=2)).apply(x)
    start = fit_als(x_n, "full")[0]
    model = ShapeModel.of("full")
    walked = refine(x_n, start, model)
    assert walked.iterations == 50  # the cap: the minimum is not at a finite, determined point
    stopped = refine(x_n, start, model, give_up_rel_std=core._GIVE_UP_REL_STD)
    assert 10 <= stopped.iterations < 50
    # what model selection would have judged the walked-off fit by: far past its bar either way
    for f in (walked, stopped):
        noise_var = float(f.residuals @ f.residuals) / (len(x_n) - model.n_params)
        assert select.worst_relative_std(covariance(f, noise_var), f.ellipsoid) > core._GIVE_UP_REL_STD


def test_a_determined_fit_never_gives_up() -> None:
    rng = np.random.default_rng(4)
    d, b = syn.random_distortion(rng, H)
    x_n = Normalisation.of(x := syn.samples(rng, syn.body_directions(rng, 400), d, b, 0.5)).apply(x)
    model = ShapeModel.of("full")
    start = fit_als(x_n, "full")[0]
    plain, early = refine(x_n, start, model), refine(x_n, start, model, give_up_rel_std=core._GIVE_UP_REL_STD)
    assert plain.iterations == early.iterations < 10
    np.testing.assert_array_equal(plain.ellipsoid.offset, early.ellipsoid.offset)


@pytest.mark.parametrize(("seed", "tilt_deg", "strength", "outliers"), [
    (1, 5, None, 0), (1, 5, H, 0), (2, 20, H, 0), (3, 12, H, 30), (5, 30, None, 30), (6, 8, H, 60), (7, 45, None, 0),
])
def test_model_selection_is_unchanged_by_the_shortcuts(monkeypatch: pytest.MonkeyPatch, seed: int, tilt_deg: float,
                                                       strength: float | None, outliers: int) -> None:
    """The same model, and offsets within a small fraction of their σ, as refining every candidate
    to its step cap in every robust round."""
    x = _yaw_only(seed, tilt_deg, outliers=outliers)
    fast = fit(x, field_strength=strength)
    monkeypatch.setattr(core, "_GIVE_UP_REL_STD", None)
    monkeypatch.setattr(core, "_ROUND_ITER", 50)
    slow = fit(x, field_strength=strength)
    assert (fast.model, fast.radius_held) == (slow.model, slow.radius_held)
    assert np.all(np.abs(fast.calibration.offset - slow.calibration.offset) <= 0.05 * slow.offset_std)
    np.testing.assert_allclose(fast.calibration.matrix, slow.calibration.matrix, atol=1e-3)

"""Fitting relative to the calibration in force: keep only what the samples cannot determine.

A vehicle that can only be yawed and tilted a little leaves some soft-iron parameters
undetermined; :func:`gcs_magcal.fit.fit` with ``model="auto"`` then falls back to a smaller model
(:mod:`~gcs_magcal.fit.select`). Fitted on raw samples, a smaller model would set the missing
parameters to the identity; fitted on the samples as the current calibration A₀ corrects them,
y = A₀ x, it leaves them as they are. With the fit |A_y (y − c)| = H in that frame:

    |A_y (A₀ x − c)| = |A_y A₀ (x − A₀⁻¹ c)|,  so  b = A₀⁻¹ c  and  A = (Mᵀ M)^{1/2}, M = A_y A₀,

the symmetric positive-definite matrix with |A v| = |M v| for every v (the polar factor of M; a
symmetric firmware slot cannot hold the rotation, which no ellipsoid fit determines anyway).
Model "full" keeps nothing (the same ellipsoid as a raw fit); "diagonal" keeps A₀'s cross-axis
terms; "offset" keeps A₀ whole (when the radius is held at H, A₀'s overall gain too). The
covariance maps through the Jacobian of (c, A_y) → (b, A) (exact for b, central differences for
A), and the heading error is recomputed from it (:mod:`~gcs_magcal.fit.quality`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.fit import quality
from gcs_magcal.fit.core import DEFAULT_INCLINATION_DEG, fit
from gcs_magcal.fit.errors import NotPositiveDefiniteError
from gcs_magcal.fit.quadric import symmetric_sqrt
from gcs_magcal.fit.result import FitResult

#: what each model leaves to the current calibration, in the pilot's words
KEPT_BY_MODEL: dict[str, tuple[str, ...]] = {
    "full": (),
    "diagonal": ("soft-iron cross-axis terms (off-diagonals)",),
    "offset": ("soft-iron scales and cross-axis terms (the whole matrix)",),
}
_ENTRIES = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # quality's covariance order for A
_STEP = 1e-6


def fit_from_current(samples_ut: ArrayLike, current: Calibration, field_strength: float | None = None,
                     model: str = "auto", *, inclination_deg: float = DEFAULT_INCLINATION_DEG,
                     **kw: object) -> FitResult:
    """:func:`~gcs_magcal.fit.fit` in the frame of ``current`` (see the module docstring).

    Returns a FitResult in the raw frame whose ``kept_parameters`` name what came from
    ``current``; other keywords go to ``fit``. Raises NotPositiveDefiniteError when the current
    matrix is not positive definite (it cannot be kept).
    """
    a0 = np.asarray(current.matrix, dtype=float)
    if not (np.all(np.isfinite(a0)) and np.linalg.eigvalsh(0.5 * (a0 + a0.T))[0] > 0):
        raise NotPositiveDefiniteError("the soft-iron matrix in force is not positive definite, so it cannot be kept",
                                       "calibrate once turning the vehicle over, or reset the soft-iron parameters")
    x = np.asarray(samples_ut, dtype=float)
    inner = fit(x @ a0.T, field_strength, model, inclination_deg=inclination_deg, **kw)
    a_y, c = inner.calibration.matrix, inner.calibration.offset
    cal = Calibration(np.linalg.solve(a0, c), _polar(a_y, a0), inner.calibration.field_strength)
    jac = np.zeros((9, 9))
    jac[:3, :3] = np.linalg.inv(a0)
    for n, (j, k) in enumerate(_ENTRIES):
        step = np.zeros((3, 3))
        step[j, k] = step[k, j] = _STEP
        diff = (_polar(a_y + step, a0) - _polar(a_y - step, a0)) / (2 * _STEP)
        jac[3:, 3 + n] = [diff[p, q] for p, q in _ENTRIES]
    cov = jac @ inner.covariance @ jac.T
    return dataclasses.replace(
        inner, calibration=cal, covariance=cov, offset_std=np.sqrt(np.maximum(np.diag(cov)[:3], 0.0)),
        heading_error_deg=quality.heading_error_deg(cal, cov, inclination_deg),
        kept_parameters=KEPT_BY_MODEL[inner.model])


def _polar(a_y: NDArray[np.float64], a0: NDArray[np.float64]) -> NDArray[np.float64]:
    """(Mᵀ M)^{1/2} for M = A_y A₀."""
    m = a_y @ a0
    return symmetric_sqrt(m.T @ m)

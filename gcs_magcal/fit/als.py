"""Adjusted least squares (Markovsky, Kukush & Van Huffel 2004; Renaudin et al. 2010).

With x = x̄ + e, e ~ N(0, σ²I), the plain LS moment matrix Ψ0 = mean(z zᵀ) is biased because
E[x⁴] = x̄⁴ + 6σ²x̄² + 3σ⁴ etc. ALS replaces every monomial x^k by the Hermite-type t_k(x)
(t2 = x² − σ², t3 = x³ − 3σ²x, t4 = x⁴ − 6σ²x² + 3σ⁴) whose expectation is x̄^k, giving
Ψ(σ²) = Ψ0 + σ²Ψ1 + σ⁴Ψ2 (see :mod:`~gcs_magcal.fit.algebraic`); β̂ is its smallest eigenvector.
The estimate is consistent as N grows for any σ.

σ² unknown: Ψ(σ²) is positive semi-definite for σ² ≤ σ̄² and λ_min(Ψ(σ̄²)) = 0 at the true
noise level (in the limit), so σ̂² is found by bisection on λ_min = 0 (as Markovsky's als_fit.m).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit.algebraic import MODEL_BASIS, ellipsoid_from_beta, psi_terms, raw_moments, smallest_eigvec
from gcs_magcal.fit.quadric import Ellipsoid

_BISECTION_STEPS = 40


def _lambda_min(terms: NDArray[np.float64], t: NDArray[np.float64], s: float) -> float:
    psi = terms[0] + s * terms[1] + s * s * terms[2]
    return float(np.linalg.eigvalsh(t @ psi @ t.T)[0])


def estimate_noise_var(terms: NDArray[np.float64], model: str = "full", upper: float = 0.25) -> float:
    """σ̂² (normalised units) where λ_min(Ψ(σ²)) crosses zero, by bisection on [0, upper]."""
    t = MODEL_BASIS[model]
    lo, hi = 0.0, upper
    if _lambda_min(terms, t, hi) > 0:
        return hi
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if _lambda_min(terms, t, mid) > 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def fit_als(x_n: NDArray[np.float64], model: str = "full", noise_var: float | None = None,
            terms: NDArray[np.float64] | None = None) -> tuple[Ellipsoid, float]:
    """ALS ellipsoid on normalised samples; returns it and σ² (given, or estimated) in normalised units.

    ``terms`` (from :func:`~gcs_magcal.fit.algebraic.psi_terms`) may be passed to reuse the moments."""
    if terms is None:
        terms = psi_terms(raw_moments(x_n))
    s = estimate_noise_var(terms, model) if noise_var is None else noise_var
    psi = terms[0] + s * terms[1] + s * s * terms[2]
    return ellipsoid_from_beta(smallest_eigvec(psi, model)), s

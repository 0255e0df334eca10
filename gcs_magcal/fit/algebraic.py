"""Algebraic ellipsoid least squares (seed eq. 3.14) and the moment machinery ALS reuses.

Each sample gives one row of monomials z = [x², y², z², 2xy, 2xz, 2yz, x, y, z, 1]; the quadric
β = [Q11, Q22, Q33, Q12, Q13, Q23, u1, u2, u3, k] with |β| = 1 minimises βᵀ(Σ z zᵀ)β, i.e. β is
the eigenvector of the smallest eigenvalue of the moment matrix Ψ = Σ z zᵀ. This is biased when
the noise is large (E[x⁴] contains σ² terms), which :mod:`gcs_magcal.fit.als` corrects.

Reduced models restrict β to a subspace β = Tᵀγ: "diagonal" drops the cross terms, "offset"
ties Q = q·I (a sphere), so Ψ_model = T Ψ Tᵀ.

All entries of Ψ are raw moments Σ x^a y^b z^c with a+b+c ≤ 4 (35 of them); the moments come from
one (N×10)ᵀ(N×10) product of the plain monomials, then :data:`_PSI_COEFFS` maps moments to Ψ.
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit.quadric import Ellipsoid, ellipsoid_from_quadric

# exponents of the 10 quadric monomials in the order of β, and their constant factors
_EXPONENTS = np.array([(2, 0, 0), (0, 2, 0), (0, 0, 2), (1, 1, 0), (1, 0, 1), (0, 1, 1),
                       (1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)])
_FACTORS = np.array([1, 1, 1, 2, 2, 2, 1, 1, 1, 1], dtype=float)
# every exponent triple of degree ≤ 4
_MOMENTS = [e for e in itertools.product(range(5), repeat=3) if sum(e) <= 4]
_MOMENT_INDEX = {e: i for i, e in enumerate(_MOMENTS)}
# where each moment sits in the Gram matrix of the plain monomials
_GRAM_POS = np.zeros((len(_MOMENTS), 2), dtype=int)
for _p, _q in itertools.product(range(10), repeat=2):
    _GRAM_POS[_MOMENT_INDEX[tuple(_EXPONENTS[_p] + _EXPONENTS[_q])]] = (_p, _q)

# Hermite-type polynomials t_k(x) = Σ_j c_kj σ^(2j) x^(k−2j) with E[t_k(x̄ + e)] = x̄^k (ALS):
# t0 = 1, t1 = x, t2 = x² − σ², t3 = x³ − 3σ²x, t4 = x⁴ − 6σ²x² + 3σ⁴
_HERMITE = {0: {0: 1.0}, 1: {0: 1.0}, 2: {0: 1.0, 1: -1.0}, 3: {0: 1.0, 1: -3.0}, 4: {0: 1.0, 1: -6.0, 2: 3.0}}


def _psi_coefficients() -> NDArray[np.float64]:
    """C[m] (100 × 35): vec Ψ_m = C[m] · moments, where Ψ(σ²) = Ψ0 + σ² Ψ1 + σ⁴ Ψ2 (ALS-corrected)."""
    coeffs = np.zeros((3, 100, len(_MOMENTS)))
    for p, q in itertools.product(range(10), repeat=2):
        e = _EXPONENTS[p] + _EXPONENTS[q]
        for js in itertools.product(*(list(_HERMITE[int(ei)].items()) for ei in e)):
            power = sum(j for j, _ in js)
            c = np.prod([c for _, c in js]) * _FACTORS[p] * _FACTORS[q]
            reduced = tuple(int(ei - 2 * j) for ei, (j, _) in zip(e, js, strict=True))
            coeffs[power, 10 * p + q, _MOMENT_INDEX[reduced]] += c
    return coeffs


_PSI_COEFFS = _psi_coefficients()

#: β = Tᵀγ for each model (rows: the model's basis vectors in the full 10-vector)
MODEL_BASIS: dict[str, NDArray[np.float64]] = {
    "full": np.eye(10),
    "diagonal": np.eye(10)[[0, 1, 2, 6, 7, 8, 9]],
    "offset": np.vstack([[1, 1, 1, 0, 0, 0, 0, 0, 0, 0], np.eye(10)[[6, 7, 8, 9]]]).astype(float),
}


def raw_moments(x_n: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mean of x^a y^b z^c over samples, for the 35 exponent triples of degree ≤ 4."""
    x, y, z = x_n.T
    mono = np.column_stack([x * x, y * y, z * z, x * y, x * z, y * z, x, y, z, np.ones(len(x_n))])
    gram = mono.T @ mono / len(x_n)
    return gram[_GRAM_POS[:, 0], _GRAM_POS[:, 1]]


def psi_terms(moments: NDArray[np.float64]) -> NDArray[np.float64]:
    """(3, 10, 10): Ψ0, Ψ1, Ψ2 with Ψ(σ²) = Ψ0 + σ²Ψ1 + σ⁴Ψ2 (Ψ0 is the plain LS moment matrix)."""
    return (_PSI_COEFFS @ moments).reshape(3, 10, 10)


def smallest_eigvec(psi: NDArray[np.float64], model: str) -> NDArray[np.float64]:
    """β (10,) minimising βᵀΨβ over the model's subspace, |γ| = 1."""
    t = MODEL_BASIS[model]
    _, vecs = np.linalg.eigh(t @ psi @ t.T)
    return t.T @ vecs[:, 0]


def ellipsoid_from_beta(beta: NDArray[np.float64]) -> Ellipsoid:
    q = np.array([[beta[0], beta[3], beta[4]], [beta[3], beta[1], beta[5]], [beta[4], beta[5], beta[2]]])
    return ellipsoid_from_quadric(q, beta[6:9], float(beta[9]))


def fit_ls(x_n: NDArray[np.float64], model: str = "full") -> Ellipsoid:
    """Plain algebraic least squares of eq. 3.14 on normalised samples."""
    return ellipsoid_from_beta(smallest_eigvec(psi_terms(raw_moments(x_n))[0], model))

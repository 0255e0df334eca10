"""How good a calibration is: the predicted heading error from the parameter covariance.

Covariance order (9 × 9, µT units): (b_x, b_y, b_z, A_xx, A_yy, A_zz, A_xy, A_xz, A_yz) with
A = H·W and H held fixed; rows of parameters the model does not fit are zero.

Heading error: a level vehicle turning through 360° in a field of inclination I sees the true
corrected field h(ψ) = H (cos I cos ψ, −cos I sin ψ, sin I) from the raw reading m = A⁻¹h + b.
Its heading ψ̂ = atan2(−c_y, c_x) with c = A(m − b) moves by dψ = (c_y dc_x − c_x dc_y)/(c_x² + c_y²)
when the parameters move, dc = −A db + dA (m − b). With the gradient g(ψ), δψ(ψ) = g(ψ)ᵀ δθ.

The reported figure is the 95 % quantile of the worst heading's error, max over ψ of |δψ(ψ)|,
for δθ ~ N(0, C): the error a pilot meets somewhere in a full turn, not at one chosen heading.
With C = V Λ Vᵀ and L = V Λ^½, δψ = G L z for z ~ N(0, I); the quantile is taken over a fixed
set of z (seeded, :data:`_DRAWS` of them: the same covariance always gives the same figure, to
about 1 % of Monte Carlo error), over 120 headings 3° apart. It is never below 1.96 σ at the
worst single heading (the old pointwise figure: max ≥ any one heading's |δψ|). An error that is
one sinusoid in ψ (a horizontal offset error) has a Rayleigh-distributed amplitude: its 95 %
bound is √(−2 ln 0.05) = 2.45 σ, where a pointwise 1.96 σ covered it in only 85 % of sessions.
It covers the estimation noise only, not an unmodelled distortion a reduced model leaves out.
A 12 × 12 covariance adds the motor vector k (raw frame, :mod:`~gcs_magcal.fit.aided`): at
motor input t, dc = −A t dk, so its gradient is t times that of b.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.calibration import Calibration

# (j, k) of A's six free entries in covariance order
_ENTRIES = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
_HEADING_STEPS = 120
_Z95 = 1.96
_QUANTILE = 0.95
_DRAWS = 4096
# the fixed standard-normal draws (one column per parameter, 12 at most): a deterministic figure
_Z = np.random.default_rng(19).standard_normal((_DRAWS, 12))


def heading_error_deg(calibration: Calibration, covariance: NDArray[np.float64], inclination_deg: float,
                      motor_input: float = 0.0) -> float:
    """Predicted heading error (degrees): a 95 % bound on a level vehicle's worst heading error.

    ``covariance`` 9 × 9, or 12 × 12 with the motor vector last (then at ``motor_input``).
    The math is in the module's docstring."""
    a, h_ut = calibration.matrix, calibration.field_strength
    psi = np.linspace(0, 2 * np.pi, _HEADING_STEPS, endpoint=False)
    inc = np.radians(inclination_deg)
    c = h_ut * np.column_stack([np.cos(inc) * np.cos(psi), -np.cos(inc) * np.sin(psi), np.full(len(psi), np.sin(inc))])
    m_minus_b = np.linalg.solve(a, c.T).T
    dpsi_dc = np.column_stack([c[:, 1], -c[:, 0], np.zeros(len(psi))]) / (c[:, 0] ** 2 + c[:, 1] ** 2)[:, None]
    grad = np.zeros((len(psi), len(covariance)))
    grad[:, :3] = -dpsi_dc @ a
    for n, (j, k) in enumerate(_ENTRIES):
        # dc = E_jk (m − b): row j gains (m − b)_k, and row k gains (m − b)_j when j ≠ k
        dc_j = dpsi_dc[:, j] * m_minus_b[:, k]
        grad[:, 3 + n] = dc_j if j == k else dc_j + dpsi_dc[:, k] * m_minus_b[:, j]
    if len(covariance) == 12:
        grad[:, 9:] = motor_input * grad[:, :3]
    return float(np.degrees(worst_heading_bound(grad, covariance)))


def worst_heading_bound(grad: NDArray[np.float64], covariance: NDArray[np.float64]) -> float:
    """95 % quantile of max_i |g_iᵀ δθ| for δθ ~ N(0, C) (radians); ``grad`` one row per heading.

    Never below 1.96 σ of the worst single row."""
    cov = 0.5 * (covariance + covariance.T)
    var = np.einsum("ij,jk,ik->i", grad, cov, grad)
    pointwise = _Z95 * np.sqrt(max(float(var.max()), 0.0))
    if pointwise == 0.0 or not np.isfinite(pointwise):
        return pointwise
    eigval, eigvec = np.linalg.eigh(cov)
    root = eigvec * np.sqrt(np.clip(eigval, 0.0, None))  # L with L Lᵀ = C
    errors = _Z[:, : len(cov)] @ (grad @ root).T  # draws × headings
    worst = np.max(np.abs(errors), axis=1)
    return max(float(np.quantile(worst, _QUANTILE)), pointwise)

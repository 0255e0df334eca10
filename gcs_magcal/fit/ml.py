"""Maximum-likelihood (orthogonal-distance) refinement of an ellipsoid, by Levenberg–Marquardt.

Model: x_i = x̄_i + e_i, e_i ~ N(0, σ²I), x̄_i on |W (x̄ − b)| = 1, directions unknown. The ML
estimate minimises Σ d_i², d_i the orthogonal distance of x_i to the surface (Vasconcelos et al.
2011). d_i is approximated to first order (Sampson): with y = W(x − b), f = |y| − 1 and
∇ₓf = W ŷ,  d ≈ f / |W ŷ| — exact for a sphere, error O(f²·anisotropy) otherwise.

Parameters θ = (b, φ) with the six entries w = [W11, W22, W33, W12, W13, W23] = P φ + w0, so
one solver serves every model: "full" (P = I), "diagonal" (3 diagonal entries), "offset"
(W = w·I, a sphere) and each of them with the radius held at the known field
strength. Holding the radius r = det(W)^(−1/3) at the known field strength (any model) is done
by parametrising W = Ŵ·det(Ŵ)^(−1/3)/r: the constraint that fixes the vertical offset of a
vehicle that can only be yawed. The Jacobian rows are ∂f/∂b = −(Wŷ)ᵀ, ∂f/∂W_jk = ŷ_j d_k + ŷ_k d_j (j≠k),
ŷ_j d_j (j = k), each divided by |Wŷ| (whose own derivative is second order and is ignored).
At convergence σ̂² = Σd²/(N − p) and Cov(θ) = σ̂² (JᵀJ)⁻¹ (Gauss–Newton information).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit.errors import NotPositiveDefiniteError
from gcs_magcal.fit.lm import levenberg_marquardt
from gcs_magcal.fit.quadric import Ellipsoid
from gcs_magcal.fit.select import worst_relative_std

_MAX_ITER = 50
_TOL = 1e-9  # relative cost change that counts as converged
#: also converged when the cost falls by less than this many noise variances (σ̂² ≈ cost/N): the
#: parameters then move by about √(this) (3 %) of their own standard error, far below what matters
_STAT_TOL = 1e-3
#: refine(give_up_rel_std=…) looks at the uncertainty from this many steps on, every few steps (a
#: determined fit converges in 2–6; one that walks off does so for its whole step cap)
_GIVE_UP_AFTER = 10
_GIVE_UP_EVERY = 5


@dataclass(frozen=True)
class ShapeModel:
    """w = P φ (P is 6 × n_shape); ``held_radius`` (normalised units) or None for a free radius."""

    name: str
    basis: NDArray[np.float64]
    held_radius: float | None = None

    @property
    def n_params(self) -> int:
        """Free parameters (the held radius removes one)."""
        return 3 + self.basis.shape[1] - (self.held_radius is not None)

    @classmethod
    def of(cls, name: str, held_radius: float | None = None) -> ShapeModel:
        eye = np.eye(6)
        bases = {"full": eye, "diagonal": eye[:, :3], "offset": np.array([[1.0, 1, 1, 0, 0, 0]]).T}
        if name not in bases:
            raise ValueError(f"unknown model {name!r}")
        return cls(name, bases[name], held_radius)

    @functools.cached_property
    def free_lift(self) -> NDArray[np.float64]:
        """∂(b, w)/∂(b, φ) of a free radius, diag(I, P): the same at every φ (read only)."""
        lift = np.zeros((9, 3 + self.basis.shape[1]))
        lift[:3, :3] = np.eye(3)
        lift[3:, 3:] = self.basis
        lift.flags.writeable = False
        return lift

    def phi(self, w: NDArray[np.float64]) -> NDArray[np.float64]:
        """Least-squares projection of a full shape vector onto the model (a starting point)."""
        return np.linalg.lstsq(self.basis, w, rcond=None)[0]


def shape_vector(w_mat: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([w_mat[0, 0], w_mat[1, 1], w_mat[2, 2], w_mat[0, 1], w_mat[0, 2], w_mat[1, 2]])


def shape_matrix(w: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([[w[0], w[3], w[4]], [w[3], w[1], w[5]], [w[4], w[5], w[2]]])


def residuals_and_jacobian(xt: NDArray[np.float64], b: NDArray[np.float64], w: NDArray[np.float64],
                           out: NDArray[np.float64] | None = None,
                           rows: tuple | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Approximate orthogonal distances d = f/g (N,) and their exact derivatives ∂d/∂(b, w) (9, N).

    ``xt`` is the samples transposed, (3, N) (component rows: every product below is a 3 × 3
    matrix times a 3 × N block, or elementwise on rows).
    v = x − b, y = Wv, ŷ = y/|y|, q = Wŷ, g = |q|, p = (I − ŷŷᵀ) W q̂ / |y|:
    ∂f = −qᵀdb + ŷᵀ dW v,  ∂g = −(Wp)ᵀdb + q̂ᵀ dW ŷ + pᵀ dW v,  ∂d = ∂f/g − f ∂g/g².
    Dropping ∂g would shift the fixed point by σ²/r (the mean residual would not be zero).
    ``out``: a (9, ≥ N) buffer to hold the Jacobian (reused across calls: no fresh memory);
    ``rows``: :func:`_distances_rows` at the same (b, w), if already computed (a trial step taken).
    """
    w_mat = shape_matrix(w)
    d, v, yh, inv_ny, q, inv_g = _distances_rows(xt, b, w_mat) if rows is None else rows
    # in place where a value is not needed again: a fit on many samples is bound by memory traffic
    qh = q * inv_g
    wq = w_mat @ qh
    wq -= yh * _column_dot(yh, wq)
    p = np.multiply(wq, inv_ny, out=wq)
    ds = d * inv_g
    jac = np.empty((9, len(d))) if out is None else out[:, :len(d)]
    wp = w_mat @ p
    wp *= ds
    np.subtract(wp, qh, out=jac[:3])
    # ∂d/∂W_jk = (ŷᵀE v − d (q̂ᵀE ŷ + pᵀE v))/g = αᵀE v − βᵀE ŷ with α = (ŷ − d p)/g, β = d q̂/g
    # (E ↦ aᵀE c is bilinear): two products per entry instead of three; aᵀE_jj c = a_j c_j and
    # aᵀE_jk c = a_j c_k + a_k c_j for the off-diagonal entries (w = [W11, W22, W33, W12, W13, W23])
    alpha = yh * inv_g
    alpha -= np.multiply(p, ds, out=p)
    beta = np.multiply(qh, ds, out=qh)
    np.multiply(alpha, v, out=jac[3:6])
    jac[3:6] -= beta * yh
    for row, (j, k) in enumerate(((0, 1), (0, 2), (1, 2)), start=6):
        out = jac[row]
        np.multiply(alpha[j], v[k], out=out)
        out += alpha[k] * v[j]
        out -= beta[j] * yh[k]
        out -= beta[k] * yh[j]
    return d, jac


def _column_dot(a: NDArray[np.float64], c: NDArray[np.float64]) -> NDArray[np.float64]:
    """aᵢ · cᵢ for each column of two (3, N) blocks."""
    out = a[0] * c[0]
    out += a[1] * c[1]
    out += a[2] * c[2]
    return out


def _distances_rows(xt: NDArray[np.float64], b: NDArray[np.float64], w_mat: NDArray[np.float64]) -> tuple:
    """d = (|y| − 1)/|Wŷ| on component rows, with the intermediates the Jacobian reuses."""
    v = xt - b[:, None]
    y = w_mat @ v
    ny = np.sqrt(_column_dot(y, y))
    inv_ny = 1.0 / ny
    yh = np.multiply(y, inv_ny, out=y)
    q = w_mat @ yh
    inv_g = np.sqrt(_column_dot(q, q))
    np.divide(1.0, inv_g, out=inv_g)
    ny -= 1.0
    return np.multiply(ny, inv_g, out=ny), v, yh, inv_ny, q, inv_g


#: samples per block of the Jacobian and the cost (the ML subsample, ``core._ML_SUBSAMPLE``, is one
#: block): a block's (3, 5000) temporaries (120 kB) stay in the cache and under glibc's 128 kB mmap
#: threshold, where a (3, 100 000) one is fresh memory, page-faulted in on every use (that was most
#: of a 100 000-sample fit on a loaded machine); the Jacobian is never held whole, only J Jᵀ and J d
_BLOCK = 5000


def _blocks(n: int) -> list[slice]:
    """Blocks of at most :data:`_BLOCK` of n samples."""
    return [slice(a, a + _BLOCK) for a in range(0, n, _BLOCK)]


def distances(x: NDArray[np.float64], e: Ellipsoid) -> NDArray[np.float64]:
    """Approximate orthogonal distance of each sample to the ellipsoid (same units as x)."""
    xt = np.asarray(x, dtype=float).T
    d = np.empty(xt.shape[1])
    for block in _blocks(len(d)):  # block by block, as refine (no large temporaries)
        d[block] = _distances_rows(xt[:, block], e.offset, e.shape)[0]
    return d


@dataclass(frozen=True)
class MLFit:
    ellipsoid: Ellipsoid
    model: ShapeModel
    information: NDArray[np.float64]  # (n, n) J Jᵀ, J = ∂d/∂(b, φ) at the solution
    lift: NDArray[np.float64]  # (9, n) ∂(b, w)/∂(b, φ)
    residuals: NDArray[np.float64]  # (N,) d at the solution
    iterations: int
    gave_up: bool = False  # stopped by ``give_up_rel_std``: the samples do not determine the model


def _logdet_gradient(w_mat: NDArray[np.float64]) -> NDArray[np.float64]:
    """∂ log det W / ∂w for the six entries (off-diagonals count twice)."""
    inv = np.linalg.inv(w_mat)
    return np.array([inv[0, 0], inv[1, 1], inv[2, 2], 2 * inv[0, 1], 2 * inv[0, 2], 2 * inv[1, 2]])


def _held_factor(w_hat: NDArray[np.float64], model: ShapeModel) -> tuple[float, NDArray[np.float64]]:
    """c = det(Ŵ)^(−1/3) / r_h and Ŵ, for a held radius."""
    w_mat = shape_matrix(w_hat)
    det = np.linalg.det(w_mat)
    return float(np.sign(det) * abs(det) ** (-1.0 / 3.0) / model.held_radius), w_mat


def _shape(phi: NDArray[np.float64], model: ShapeModel) -> NDArray[np.float64]:
    """w(φ) (see :func:`_shape_and_lift`)."""
    w_hat = model.basis @ phi
    return w_hat if model.held_radius is None else _held_factor(w_hat, model)[0] * w_hat


def _shape_and_lift(phi: NDArray[np.float64], model: ShapeModel) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """w(φ) and ∂(b, w)/∂(b, φ) (9 × n).

    Free radius: w = Pφ. Held radius r_h: w = ŵ · det(Ŵ)^(−1/3) / r_h with ŵ = Pφ, so
    det(W)^(−1/3) = r_h exactly and ∂w/∂φ = c (I − ⅓ ŵ gᵀ) P, g = ∂ log det Ŵ/∂ŵ, c the factor.
    (The overall scale of φ is then a free gauge direction, harmless to LM and to the pinv.)
    """
    w_hat = model.basis @ phi
    if model.held_radius is None:
        return w_hat, model.free_lift
    lift = np.zeros((9, 3 + model.basis.shape[1]))
    lift[:3, :3] = np.eye(3)
    c, w_mat = _held_factor(w_hat, model)
    lift[3:, 3:] = c * (np.eye(6) - np.outer(w_hat, _logdet_gradient(w_mat)) / 3.0) @ model.basis
    return c * w_hat, lift


def _normal_equations(xt: NDArray[np.float64], b: NDArray[np.float64], phi: NDArray[np.float64],
                      model: ShapeModel, work: NDArray[np.float64],
                      rows: tuple | None = None) -> tuple[NDArray[np.float64], ...]:
    """Residuals d (N,), J Jᵀ and J d (J the Jacobian (n, N) in the model's parameters), the shape
    vector w and the lift to (b, w), at (b, φ); ``work`` a (9 + n, :data:`_BLOCK`) buffer;
    ``rows`` the distances' intermediates there when N is one block (:func:`_cost`)."""
    w, lift = _shape_and_lift(phi, model)
    lift_t = None if model.name == "full" and model.held_radius is None else lift.T
    n = xt.shape[1]
    d = np.empty(n)
    jtj = np.zeros((lift.shape[1], lift.shape[1]))
    jtd = np.zeros(lift.shape[1])
    for block in _blocks(n):
        d_block, jac = residuals_and_jacobian(xt[:, block], b, w, work[:9], rows)
        if lift_t is not None:
            jac = np.matmul(lift_t, jac, out=work[9:9 + lift_t.shape[0], :jac.shape[1]])
        jtj += jac @ jac.T
        jtd += jac @ d_block
        d[block] = d_block
    return d, jtj, jtd, w, lift


def _cost(xt: NDArray[np.float64], b: NDArray[np.float64], phi: NDArray[np.float64], model: ShapeModel
          ) -> tuple[float, NDArray[np.float64], tuple | None]:
    """Σ d² and d at (b, φ): what a trial step is judged by (no Jacobian: most trials are not
    taken); with the distances' intermediates when the samples are one block (a taken step's
    Jacobian reuses them)."""
    w_mat = shape_matrix(_shape(phi, model))
    n = xt.shape[1]
    if n <= _BLOCK:
        rows = _distances_rows(xt, b, w_mat)
        return float(rows[0] @ rows[0]), rows[0], rows
    d = np.empty(n)
    for block in _blocks(n):
        d[block] = _distances_rows(xt[:, block], b, w_mat)[0]
    return float(d @ d), d, None


def refine(x: NDArray[np.float64], start: Ellipsoid, model: ShapeModel, max_iter: int = _MAX_ITER, *,
           give_up_rel_std: float | None = None) -> MLFit:
    """Levenberg–Marquardt (:func:`~gcs_magcal.fit.lm.levenberg_marquardt`) on Σ d_i² from
    ``start`` (normalised samples), θ = (b, φ).

    ``give_up_rel_std``: stop early once the predicted relative 1-σ of some parameter
    (:func:`~gcs_magcal.fit.select.worst_relative_std` of σ̂² (JᵀJ)⁻¹, σ̂² = Σd²/(N − p)) is above
    it after :data:`_GIVE_UP_AFTER` steps. Samples that do not determine the model (a ring for a
    full ellipsoid) have their minimum far along a flat valley, and LM walks down it with growing
    uncertainty until its step cap; model selection, which would refuse the result anyway, need
    not wait for that."""
    xt = np.ascontiguousarray(x.T)
    phi0 = model.phi(shape_vector(start.shape))
    work = np.empty((9 + 3 + model.basis.shape[1], min(_BLOCK, max(len(x), 1))))
    d, jtj, jtd, w, lift = _normal_equations(xt, start.offset.copy(), phi0, model, work)
    # what the normal equations at the last accepted θ gave (the loop keeps only N and g)
    at: dict[str, Any] = {"d": d, "jtj": jtj, "w": w, "lift": lift}

    def trial(theta: NDArray[np.float64]) -> tuple[float, tuple]:
        cost_new, d_new, rows_new = _cost(xt, theta[:3], theta[3:], model)
        return cost_new, (d_new, rows_new)

    def normal(theta: NDArray[np.float64], token: tuple) -> tuple[NDArray, NDArray]:
        at["d"], at["jtj"], jtd_new, at["w"], at["lift"] = _normal_equations(xt, theta[:3], theta[3:], model, work,
                                                                          token[1])
        return at["jtj"], jtd_new

    def stop(it: int, theta: NDArray[np.float64], cost: float) -> bool:
        return give_up_rel_std is not None and it >= _GIVE_UP_AFTER and it % _GIVE_UP_EVERY == 0 and \
            _relative_std(theta[:3], at["w"], at["lift"], at["jtj"], cost, len(at["d"]), model) > give_up_rel_std

    out = levenberg_marquardt(np.r_[start.offset, phi0], float(d @ d), (jtj, jtd), trial=trial, normal=normal,
                              max_iter=max_iter, lam=1e-3, lam_min=1e-9, tol=max(_TOL, _STAT_TOL / len(d)),
                              stop=stop)
    b, phi = out.theta[:3], out.theta[3:]
    if out.converged:  # the last step was negligible: its Jacobian is the one before it, to O(step)
        at["d"] = out.trial[0]
        at["w"], at["lift"] = _shape_and_lift(phi, model)
    return MLFit(Ellipsoid(b, shape_matrix(at["w"])), model, at["jtj"], at["lift"], at["d"], out.iterations,
                 out.stopped)


def _relative_std(b: NDArray[np.float64], w: NDArray[np.float64], lift: NDArray[np.float64],
                  jtj: NDArray[np.float64], cost: float, n: int, model: ShapeModel) -> float:
    """The worst predicted relative 1-σ at (b, w) (what model selection judges a candidate by)."""
    cov = lift @ (cost / max(n - model.n_params, 1) * np.linalg.pinv(jtj)) @ lift.T
    try:
        return worst_relative_std(cov, Ellipsoid(b, shape_matrix(w)))
    except NotPositiveDefiniteError:  # a degenerate surface (det W = 0): nothing is determined
        return np.inf


def covariance(fit: MLFit, noise_var: float) -> NDArray[np.float64]:
    """σ² (JᵀJ)⁻¹ for (b, w) (9 × 9); entries of parameters the model does not fit are zero."""
    return fit.lift @ (noise_var * np.linalg.pinv(fit.information)) @ fit.lift.T

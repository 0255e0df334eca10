"""The damped Levenberg–Marquardt loop the fitters share (:mod:`~gcs_magcal.fit.ml`, :mod:`~gcs_magcal.fit.aided`).

Minimises a sum of squares c(θ) = |r(θ)|² from the normal equations of its linearisation at
the current θ, N = J Jᵀ and g = J r (J = ∂r/∂θ, one column per residual). Each iteration solves

    (N + λ diag(N)) δ = −g                     (Marquardt's scaling: :func:`damped_step`)

and tries θ + δ: taken when c(θ + δ) ≤ c(θ) (finite), then λ ← max(λ/10, λ_min) and the
normal equations are formed at the new θ; otherwise λ ← 10 λ and the step is solved again,
until λ reaches :data:`LAMBDA_MAX` (no descent direction left: stop). Large λ is a short
gradient step, small λ the Gauss–Newton step. Converged when a taken step lowered the cost by at
most ``tol`` · c (the caller's tolerance: a relative figure, or a statistical one); the normal
equations at that last θ are then not formed (the ones before it serve, to O(step)).

The caller supplies the cost of a trial θ (``trial``, which may hand back what it computed so
that the normal equations at an accepted θ reuse it) and the normal equations at an accepted θ
(``normal``); ``stop`` may end the loop after an accepted step (a fit that walks off: see
:func:`gcs_magcal.fit.ml.refine`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: λ at which a step that still raises the cost ends the search (no descent direction left)
LAMBDA_MAX = 1e8


def damped_step(jtj: NDArray[np.float64], jtd: NDArray[np.float64], lam: float) -> NDArray[np.float64]:
    """The Levenberg–Marquardt step: (JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀd (Marquardt's scaling)."""
    damped = jtj.copy()
    damped.flat[::len(jtj) + 1] += lam * (jtj.diagonal() + 1e-12)
    try:
        return np.linalg.solve(damped, -jtd)
    except np.linalg.LinAlgError:  # a parameter no sample moves: the least-squares step leaves it
        return np.linalg.lstsq(damped, -jtd, rcond=None)[0]


@dataclass
class Outcome:
    """Where the loop ended: θ, its cost, the iterations run, and why it stopped (``converged``:
    a negligible step; ``stopped``: the caller's ``stop``; neither: no descent or the step cap).
    ``trial`` what the caller's ``trial`` returned for the last accepted θ (None if none was)."""

    theta: NDArray[np.float64]
    cost: float
    iterations: int
    converged: bool = False
    stopped: bool = False
    trial: Any = None


def levenberg_marquardt(theta: NDArray[np.float64], cost: float, normal_at_start: tuple[NDArray, NDArray], *,
                        trial: Callable[[NDArray[np.float64]], tuple[float, Any]],
                        normal: Callable[[NDArray[np.float64], Any], tuple[NDArray, NDArray]],
                        max_iter: int, lam: float, lam_min: float, tol: float,
                        stop: Callable[[int, NDArray[np.float64], float], bool] | None = None) -> Outcome:
    """Run the loop (see the module) from θ with cost ``cost`` and normal equations (N, g)
    ``normal_at_start``; ``trial(θ)`` → (c(θ), anything ``normal`` can reuse), ``normal(θ, that)``
    → (N, g) at an accepted θ, ``stop(iteration, θ, cost)`` after each accepted, unconverged step."""
    info, grad = normal_at_start
    it = 0
    last = None
    for it in range(1, max_iter + 1):
        improved = False
        while lam < LAMBDA_MAX:
            new = theta + damped_step(info, grad, lam)
            cost_new, token = trial(new)
            if np.isfinite(cost_new) and cost_new <= cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        converged = cost - cost_new <= tol * cost
        theta, cost, last = new, cost_new, token
        if converged:
            return Outcome(theta, cost, it, converged=True, trial=last)
        info, grad = normal(theta, token)
        lam = max(lam / 10.0, lam_min)
        if stop is not None and stop(it, theta, cost):
            return Outcome(theta, cost, it, stopped=True, trial=last)
    return Outcome(theta, cost, it, trial=last)

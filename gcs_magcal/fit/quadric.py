"""From a quadric xᵀQx + uᵀx + k = 0 (seed eq. 3.14) to the offset b and a symmetric shape W.

b = −½ Q⁻¹u; c = bᵀQb − k (> 0 for a real ellipsoid); M = Q / c, so (x − b)ᵀ M (x − b) = 1;
W = M^{1/2} = V √Λ Vᵀ, the unique symmetric positive-definite root (px4-gcs-peers.md §6.3): it
adds no rotation relative to the sensor axes, which is what a symmetric firmware slot can hold.
The calibration matrix is then A = H · W, so |A (x − b)| = H on the fitted ellipsoid.

Every estimator in this package produces an :class:`Ellipsoid` ``|W (x − b)| = 1``. They work on
data centred and scaled by :class:`Normalisation` (keeps the quartic moments well conditioned);
:meth:`Normalisation.restore` maps the result back to µT.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit.errors import NotPositiveDefiniteError

_NOT_PD_HINT = "collect samples over more orientations, or use a reduced model (--model diagonal or offset)"


@dataclass(frozen=True)
class Ellipsoid:
    """The surface |W (x − b)| = 1: ``offset`` b (3,), ``shape`` W (3, 3) symmetric PD."""

    offset: NDArray[np.float64]
    shape: NDArray[np.float64]

    @property
    def radius(self) -> float:
        """Geometric mean of the semi-axes, |det W|^(−1/3): the field strength the sensor saw.

        Raises NotPositiveDefiniteError for a degenerate shape (det 0 or not finite, as an early
        live fit on a few samples can give) instead of returning inf/nan with a warning.
        """
        det = abs(float(np.linalg.det(self.shape))) if np.all(np.isfinite(self.shape)) else 0.0
        if not (np.isfinite(det) and det > 0):
            raise NotPositiveDefiniteError("the fitted surface is degenerate (its matrix is singular)", _NOT_PD_HINT)
        return det ** (-1.0 / 3.0)


@dataclass(frozen=True)
class Normalisation:
    """x_n = (x − centre) / scale, with scale the RMS distance from the centre."""

    centre: NDArray[np.float64]
    scale: float

    @classmethod
    def of(cls, x: NDArray[np.float64]) -> Normalisation:
        centre = x.mean(axis=0)
        scale = float(np.sqrt(np.mean(np.sum((x - centre) ** 2, axis=1))))
        return cls(centre, scale if scale > 0 else 1.0)

    def apply(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return (x - self.centre) / self.scale

    def restore(self, e: Ellipsoid) -> Ellipsoid:
        """|W_n (x_n − b_n)| = |(W_n / s)(x − (μ + s b_n))|."""
        return Ellipsoid(self.centre + self.scale * e.offset, e.shape / self.scale)

    def to_normalised(self, e: Ellipsoid) -> Ellipsoid:
        return Ellipsoid((e.offset - self.centre) / self.scale, e.shape * self.scale)


def symmetric_sqrt(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """The SPD square root V √Λ Vᵀ; raises if m is not positive definite."""
    m = 0.5 * (m + m.T)
    lam, v = np.linalg.eigh(m)
    if not np.all(np.isfinite(lam)) or lam[0] <= 1e-12 * max(abs(lam[-1]), 1e-300):
        raise NotPositiveDefiniteError(
            "the fitted surface is not an ellipsoid (its matrix is not positive definite)", _NOT_PD_HINT
        )
    return (v * np.sqrt(lam)) @ v.T


def ellipsoid_from_quadric(q: NDArray[np.float64], u: NDArray[np.float64], k: float) -> Ellipsoid:
    """Offset and SPD shape of xᵀQx + uᵀx + k = 0 (sign of the quadric chosen so Q is PD)."""
    q = 0.5 * (q + q.T)
    if np.trace(q) < 0:
        q, u, k = -q, -u, -k
    try:
        b = -0.5 * np.linalg.solve(q, u)
    except np.linalg.LinAlgError as err:
        raise NotPositiveDefiniteError("the fitted quadric is degenerate (singular matrix)", _NOT_PD_HINT) from err
    c = float(b @ q @ b - k)
    if not np.isfinite(c) or c <= 0:
        raise NotPositiveDefiniteError("the fitted quadric encloses no points (it is not a real ellipsoid)",
                                       _NOT_PD_HINT)
    return Ellipsoid(b, symmetric_sqrt(q / c))

"""Outlier rejection on geometric residuals: iterated median/MAD thresholding.

A passing car or a screwdriver near the sensor moves a few samples off the ellipsoid by many σ.
After each fit the orthogonal distances d_i of *all* samples are recomputed, the scale is
estimated robustly, σ̂ = 1.4826 · median |d_i − median d| over the current inliers, and a sample
is an inlier when |d_i − median d| ≤ k σ̂ (k = 4: a Gaussian sample is wrongly flagged with
probability 6·10⁻⁵). The fit is repeated on the inliers until the set stops changing.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

K_SIGMA = 4.0
MAX_ROUNDS = 5
_MAD_TO_SIGMA = 1.4826


def inlier_mask(residuals: NDArray[np.float64], current: NDArray[np.bool_] | None = None,
                floor: float = 0.0) -> NDArray[np.bool_]:
    """Samples within K_SIGMA robust σ of the median residual (σ from ``current`` inliers)."""
    ref = residuals if current is None else residuals[current]
    centre = float(np.median(ref))
    sigma = _MAD_TO_SIGMA * float(np.median(np.abs(ref - centre)))
    return np.abs(residuals - centre) <= max(K_SIGMA * sigma, floor)

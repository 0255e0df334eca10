"""Per-axis min/max (the seed's reference [83]): a baseline, not a calibration to fly with.

b_i = (max_i + min_i) / 2 and semi-axis r_i = (max_i − min_i) / 2, so W = diag(1/r_i)
("diagonal") or W = I / mean(r_i) ("offset"). Needs every axis swept through both extremes and
is pulled by any outlier; its noise on the extremes biases r_i upward by ~2σ.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit.quadric import Ellipsoid


def fit_minmax(x_n: NDArray[np.float64], model: str = "diagonal") -> Ellipsoid:
    hi, lo = x_n.max(axis=0), x_n.min(axis=0)
    half = 0.5 * (hi - lo)
    scale = np.full(3, 1.0 / half.mean()) if model == "offset" else 1.0 / half
    return Ellipsoid(0.5 * (hi + lo), np.diag(scale))

"""Linear least-squares sphere (offset + radius), the classic hard-iron-only fit.

|x|² = 2 cᵀx + k is linear in (c, k); the offset is b = c and the radius r = √(k + |c|²), so
W = I / r. It minimises an algebraic, not a geometric, error: good as a start, biased when the
sensor is ellipsoidal or the coverage is one-sided.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit.errors import NotPositiveDefiniteError
from gcs_magcal.fit.quadric import Ellipsoid


def fit_sphere(x_n: NDArray[np.float64]) -> Ellipsoid:
    g = np.column_stack([2 * x_n, np.ones(len(x_n))])
    sol = np.linalg.lstsq(g, np.einsum("ij,ij->i", x_n, x_n), rcond=None)[0]
    c = sol[:3]
    r2 = float(sol[3] + c @ c)
    if not np.isfinite(r2) or r2 <= 0:
        raise NotPositiveDefiniteError("the sphere fit has no real radius",
                                       "rotate the vehicle through more directions")
    return Ellipsoid(c, np.eye(3) / np.sqrt(r2))

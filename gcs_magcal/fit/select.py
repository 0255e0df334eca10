"""model="auto": the largest parameter set the samples actually determine.

A full sphere of directions determines all nine parameters; a heavy vehicle that can only be
yawed and tipped a little leaves the vertical offset, the vertical scale and the radius nearly
interchangeable (crlb.md: the bound grows by orders of magnitude), and a full fit there returns
a wild matrix. The candidates are tried from the richest down:

    full → full with the radius held at H → diagonal → diagonal, radius held → offset (sphere)
    → offset, radius held at H

("radius held" only when the field strength H is known). A candidate is accepted when the
predicted 1-σ uncertainty (σ̂² (JᵀJ)⁻¹ at its ML solution) of every parameter it fits is at most
:data:`REL_STD_MAX` of the radius — offsets in µT relative to the radius, matrix entries
relative to the mean scale: 4 % ≈ 2 µT of offset or ~1° of heading at 50 µT. If none qualifies
the coverage is insufficient.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit.quadric import Ellipsoid

REL_STD_MAX = 0.04

MODELS = ("full", "diagonal", "offset")


def candidates(field_known: bool) -> list[tuple[str, bool]]:
    """(model, radius held) in the order auto tries them."""
    out = []
    for name in MODELS:
        out.append((name, False))
        if field_known:
            out.append((name, True))
    return out


def worst_relative_std(cov_n: NDArray[np.float64], e_n: Ellipsoid) -> float:
    """Largest predicted 1-σ of the fitted parameters, relative (normalised (b, w) covariance)."""
    r = e_n.radius
    std = np.sqrt(np.maximum(np.diag(cov_n), 0.0))
    return float(max(std[:3].max() / r, std[3:].max() * r))

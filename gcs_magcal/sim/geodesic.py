"""ArduPilot's 80-section geodesic grid (reference ardupilot.md §1.9), for MAG_CAL_PROGRESS.

An icosahedron with vertices (±g, ±1, 0), (0, ±g, ±1), (±1, 0, ±g), g the golden ratio, in
AP_GeodesicGrid's triangle order (triangles 10..19 are the negation of 0..9). Each triangle
(a, b, c) is split at its edge midpoints (projected onto the sphere) into four: sub 0 =
(ma, mb, mc), 1 = (a, ma, mc), 2 = (ma, b, mb), 3 = (mc, mb, c), with ma = mid(a, b),
mb = mid(b, c), mc = mid(c, a). Section = 4 · triangle + sub. A direction v lies in the
section whose three corner vectors span it with non-negative weights; the completion mask
sets bit ``section % 8`` of byte ``section // 8``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

SECTION_COUNT = 80
MASK_BYTES = 10
_G = (1.0 + 5.0 ** 0.5) / 2.0

_FIRST_HALF = (
    ((-_G, 1, 0), (-1, 0, -_G), (-_G, -1, 0)),
    ((-1, 0, -_G), (-_G, -1, 0), (0, -_G, -1)),
    ((-_G, -1, 0), (0, -_G, -1), (0, -_G, 1)),
    ((-1, 0, -_G), (0, -_G, -1), (1, 0, -_G)),
    ((0, -_G, -1), (0, -_G, 1), (_G, -1, 0)),
    ((0, -_G, -1), (1, 0, -_G), (_G, -1, 0)),
    ((_G, -1, 0), (1, 0, -_G), (_G, 1, 0)),
    ((1, 0, -_G), (_G, 1, 0), (0, _G, -1)),
    ((1, 0, -_G), (0, _G, -1), (-1, 0, -_G)),
    ((0, _G, -1), (-_G, 1, 0), (-1, 0, -_G)),
)


def _section_corners() -> NDArray[np.float64]:
    triangles = [np.array(t, dtype=float) for t in _FIRST_HALF]
    triangles += [-t for t in triangles]
    radius = float(np.linalg.norm(triangles[0][0]))
    corners = []
    for a, b, c in triangles:
        ma, mb, mc = ((p + q) * radius / np.linalg.norm(p + q) for p, q in ((a, b), (b, c), (c, a)))
        corners += [(ma, mb, mc), (a, ma, mc), (ma, b, mb), (mc, mb, c)]
    return np.array(corners)  # (80, 3 corners, 3 axes)


#: per section, the rows whose products with v give v's weights on the three corners, stacked (240, 3)
_WEIGHTS = np.linalg.inv(np.transpose(_section_corners(), (0, 2, 1))).reshape(3 * SECTION_COUNT, 3)


def sections(vectors: ArrayLike) -> NDArray[np.int64]:
    """Section index (0..79) of each direction (N, 3); -1 for a zero vector."""
    v = np.atleast_2d(np.asarray(vectors, dtype=float))
    weights = (v @ _WEIGHTS.T).reshape(len(v), SECTION_COUNT, 3)
    inside = np.all(weights >= 0.0, axis=2)
    found = inside.any(axis=1) & (np.linalg.norm(v, axis=1) > 0.0)
    return np.where(found, inside.argmax(axis=1), -1)


def completion_mask(vectors: ArrayLike) -> list[int]:
    """MAG_CAL_PROGRESS.completion_mask: 10 bytes, bit section % 8 of byte section // 8."""
    mask = [0] * MASK_BYTES
    for s in set(int(s) for s in sections(vectors)) - {-1}:
        mask[s // 8] |= 1 << (s % 8)
    return mask

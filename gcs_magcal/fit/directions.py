"""Which field directions the samples cover, named for a pilot.

The six caps are the sensor axes in the fitting frame (ArduPilot body FRD; PX4 sensor frame):
a cap is *seen* when some corrected sample points within 60° of that axis.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

AXIS_NAMES = ("+X / forward", "-X / back", "+Y / right", "-Y / left", "+Z / down", "-Z / up")
_CAP_COS = 0.5


def missing_directions(unit_vectors: NDArray[np.float64]) -> tuple[str, ...]:
    """Names of the axis caps no sample points into."""
    if len(unit_vectors) == 0:
        return AXIS_NAMES
    # the largest projection on ±axis j is max(u_j) or −min(u_j): no (N, 6) product needed
    hi, lo = unit_vectors.max(axis=0), -unit_vectors.min(axis=0)
    seen = np.array([hi[0], lo[0], hi[1], lo[1], hi[2], lo[2]]) >= _CAP_COS
    return tuple(name for name, ok in zip(AXIS_NAMES, seen, strict=True) if not ok)


def describe(missing: tuple[str, ...]) -> str:
    return ", ".join(missing) if missing else "none (but too little spread between them)"

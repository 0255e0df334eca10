"""Undo what averaging a turning field does to a compass value's length.

ArduPilot logs its compass as the mean of the driver's readings since the previous value (10 Hz,
about ten readings). While the vehicle turns, the field turns within that window: its component
along the turn's axis stays, the perpendicular one v⊥ sweeps an angle φ, and the mean of it is
v⊥ · sin(φ/2)/(φ/2). To second order the mean is shorter than the field by

    δ = |v⊥|² φ² / (24 |v|) = c² / (24 |v|),

c = |v⊥| φ the chord between two consecutive values (each window's sweep). A tumble at 60°/s
(φ = 6°) shortens 50 µT by 0.02 µT, a fifth of the averaged noise, always inwards and more for
some directions than others: a fit that holds the field strength makes A 2σ too large and bends
its shape (benchmarks/calibration_sigma.py). The chord is measured from the samples themselves
(half the distance between a value's two neighbours), so no gyro is needed.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: the correction is left out where a neighbour is further than this many median intervals away
#: (a gap: the chord would span it), where the sweep is above this many radians (140°/s at 10 Hz:
#: not second order, or not a turn), and where the two sides' chords differ by more than this
#: fraction (not a smooth turn: a glitch, a jump between poses)
_MAX_GAP = 1.5
_MAX_SWEEP_RAD = 0.25
_MAX_CHORD_MISMATCH = 0.5


def undo_averaging_shrink(raw_ut: ArrayLike, time_s: ArrayLike, centre_ut: ArrayLike) -> NDArray[np.float64]:
    """Consecutive averaged values ``raw_ut`` (N, 3, in time order, ``time_s`` each) lengthened
    about ``centre_ut`` (the hard-iron offset's estimate) by c²/(24 |v|) each (see the module)."""
    x = np.asarray(raw_ut, dtype=float).reshape(-1, 3)
    t = np.asarray(time_s, dtype=float).reshape(-1)
    if len(x) < 3:
        return x.copy()
    v = x - np.asarray(centre_ut, dtype=float).reshape(3)
    length = np.linalg.norm(v, axis=1)
    chord = np.zeros(len(x))
    chord[1:-1] = 0.5 * np.linalg.norm(v[2:] - v[:-2], axis=1)
    dt = np.diff(t)
    step = float(np.median(dt)) if len(dt) else 0.0
    ok = np.zeros(len(x), dtype=bool)
    if step > 0:
        ok[1:-1] = (dt[:-1] <= _MAX_GAP * step) & (dt[1:] <= _MAX_GAP * step)
    side = np.linalg.norm(np.diff(v, axis=0), axis=1)  # |v_{i+1} − v_i|
    before, after = np.r_[0.0, side], np.r_[side, 0.0]
    smooth = np.abs(after - before) <= _MAX_CHORD_MISMATCH * np.maximum(np.maximum(after, before), 1e-12)
    ok &= (length > 0) & (chord <= _MAX_SWEEP_RAD * length) & smooth
    grow = np.where(ok, chord**2 / (24.0 * np.where(length > 0, length, 1.0) ** 2), 0.0)
    return x + v * grow[:, None]

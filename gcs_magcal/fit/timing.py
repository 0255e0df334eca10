"""σ of a flight fit grown by the motor input's timing (the current's clock and rate).

The fit pairs each compass sample with the current interpolated at its time minus a lag that
:func:`~gcs_magcal.fit.pairing.fit_with_lag` finds on a grid. That lag is known only as well as
the current's timing: a stream read every Δt (a tlog's ~2–5 Hz BATTERY_STATUS / SYS_STATUS,
stamped on the ground station's clock) places a change of current anywhere within Δt, so the
lag carries σ_lag = Δt / √12 (a uniform error over one interval), and at least the grid's
step / √12. The parameters move with the lag: θ(lag) ≈ θ̂ + g δ with g = dθ/dlag by a central
difference of two refits at lag ± h. The covariance gains that term, C' = C + σ_lag² g gᵀ: σ
only grows, and the combinations the lag does not move keep their σ.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit import quality

#: half the spacing of the two refits that give dθ/dlag (seconds)
STEP_S = 0.05
#: a term is named in sigma_notes when it grows some σ by at least this factor
_NOTE_FACTOR = 1.1


def lag_std_s(input_time_s: NDArray[np.float64], grid_step_s: float) -> float:
    """σ of the motor input's lag: its median sample interval / √12, at least the grid's step / √12."""
    dt = np.diff(np.asarray(input_time_s, dtype=float))
    interval = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 0.0
    return max(interval, grid_step_s) / math.sqrt(12.0)


def _theta(res: Any) -> NDArray[np.float64]:
    a = res.calibration.matrix
    k = np.zeros(3) if res.motor_vector is None else res.motor_vector
    return np.r_[res.calibration.offset, a[0, 0], a[1, 1], a[2, 2], a[0, 1], a[0, 2], a[1, 2], k]


def with_timing_term(res: Any, minus: Any, plus: Any, step_s: float, std_s: float) -> Any:
    """``res`` (an AidedFitResult with a motor vector) with C' = C + σ_lag² g gᵀ, g the central
    difference (θ(lag + h) − θ(lag − h)) / 2h of the refits ``plus`` and ``minus``; the stated σ,
    the compensation's σ and the predicted heading error follow; a note says why when it grew."""
    if res.motor_vector is None or res.covariance_all is None or plus.motor_vector is None \
            or minus.motor_vector is None:
        return res
    g = (_theta(plus) - _theta(minus)) / (2.0 * step_s)
    cov = res.covariance_all + std_s**2 * np.outer(g, g)
    old = np.sqrt(np.maximum(np.diag(res.covariance_all), 0.0))
    new = np.sqrt(np.maximum(np.diag(cov), 0.0))
    grown = float(np.max(np.where(old > 0, new / np.where(old > 0, old, 1.0), 1.0)))
    a = res.calibration.matrix
    cov_k = cov[9:, 9:]
    notes = res.sigma_notes
    if grown >= _NOTE_FACTOR:
        notes = (*notes, f"the current's timing (its lag known to ±{1e3 * std_s:.0f} ms from its "
                         f"sample interval): σ up to × {grown:.1f}")
    return dataclasses.replace(
        res, covariance=cov[:9, :9], covariance_all=cov,
        offset_std=np.sqrt(np.maximum(np.diag(cov)[:3], 0.0)),
        motor_std=np.sqrt(np.maximum(np.diag(cov_k), 0.0)), covariance_motor=cov_k,
        compensation_std=np.sqrt(np.maximum(np.diag(a @ cov_k @ a.T), 0.0)),
        heading_error_deg=quality.heading_error_deg(res.calibration, cov, res.inclination_deg,
                                                    motor_input=res.mean_motor_input),
        sigma_notes=notes)

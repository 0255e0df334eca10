"""Pair each compass sample with the attitude and motor input at its own time (flights).

The streams of a flight log are not sampled together: a compass value is the mean of the
driver's readings over its read interval (ArduPilot: 10 Hz, so centred ~50 ms before it is
logged), the battery current is read in its own task and streamed at its own rate, and a tlog
only has the ground station's receive time for messages without a boot time. Attitude (roll,
pitch) is linearly interpolated to the sample time; yaw on the circle. The motor input's
delay relative to the compass is not known a priori, and 0.1 s of it at 30 A/s already costs
a few mG: :func:`fit_with_lag` tries a grid of delays and keeps the one whose fit leaves the
smallest field-norm scatter (the norm equation does not depend on the attitude).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.fit import timing
from gcs_magcal.fit.errors import FitError

#: motor-input delays tried, seconds (input time = sample time − lag)
LAGS_S = tuple(np.round(np.arange(-0.2, 0.2001, 0.025), 3))
#: the lag search fits on at most this many samples (every k-th)
_LAG_SAMPLES = 3_000


@dataclass(frozen=True)
class Series:
    """A time series: times (s, increasing) and values (N,) or (N, k)."""

    time_s: NDArray[np.float64]
    values: NDArray[np.float64]

    @classmethod
    def of(cls, time_s: ArrayLike, values: ArrayLike) -> Series:
        t = np.asarray(time_s, dtype=float)
        v = np.asarray(values, dtype=float)
        order = np.argsort(t, kind="stable")
        return cls(t[order], v[order])

    def at(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """Linear interpolation (held at the ends)."""
        if self.values.ndim == 1:
            return np.interp(t, self.time_s, self.values)
        return np.column_stack([np.interp(t, self.time_s, col) for col in self.values.T])

    def age(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distance (s) from each t to the nearest sample of the series."""
        i = np.clip(np.searchsorted(self.time_s, t), 1, max(len(self.time_s) - 1, 1))
        return np.minimum(np.abs(t - self.time_s[i - 1]), np.abs(self.time_s[np.minimum(i, len(self.time_s) - 1)] - t))

    def covers(self, t: NDArray[np.float64]) -> NDArray[np.bool_]:
        return (t >= self.time_s[0]) & (t <= self.time_s[-1])


def angle_at(series: Series, t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Interpolate an angle (rad) on the circle."""
    c = np.interp(t, series.time_s, np.cos(series.values))
    s = np.interp(t, series.time_s, np.sin(series.values))
    return np.arctan2(s, c)


def fit_with_lag(time_s: NDArray[np.float64], motor: Series, fit_at: Callable[[NDArray, NDArray], tuple[float, object]],
                 lags_s: tuple[float, ...] = LAGS_S,
                 score_at: Callable[[NDArray, NDArray], float] | None = None) -> tuple[float, object]:
    """(best lag, its fit): ``fit_at(indices, motor_input)`` returns (norm scatter, fit) for the
    samples ``indices`` with the motor input interpolated at their time minus the lag;
    ``score_at`` (default: ``fit_at``'s scatter) scores a lag in the search, which may be a
    cheaper fit. The scatter is smooth in the lag: every other lag of the grid is scored, then
    the two beside the best."""
    step = max(1, len(time_s) // _LAG_SAMPLES)
    sub = np.arange(0, len(time_s), step)
    scores: dict[int, float] = {}

    def score(i: int) -> float:
        if i not in scores:
            motor_input = motor.at(time_s[sub] - lags_s[i])
            try:
                scores[i] = score_at(sub, motor_input) if score_at is not None else fit_at(sub, motor_input)[0]
            except FitError:  # refused at this lag
                scores[i] = np.inf
        return scores[i]

    coarse = min(range(0, len(lags_s), 2), key=score)
    best = min((i for i in (coarse - 1, coarse, coarse + 1) if 0 <= i < len(lags_s)), key=score)
    lag = float(lags_s[best])
    full = np.arange(len(time_s))
    result = fit_at(full, motor.at(time_s - lag))[1]
    if getattr(result, "covariance_all", None) is None or getattr(result, "motor_vector", None) is None:
        return lag, result
    # σ grown by the lag's own uncertainty (fit.timing): two refits beside it give dθ/dlag
    try:
        minus = fit_at(full, motor.at(time_s - lag + timing.STEP_S))[1]
        plus = fit_at(full, motor.at(time_s - lag - timing.STEP_S))[1]
    except FitError:
        return lag, result
    grid = float(np.min(np.diff(lags_s))) if len(lags_s) > 1 else 0.0
    return lag, timing.with_timing_term(result, minus, plus, timing.STEP_S, timing.lag_std_s(motor.time_s, grid))


def gyro_heading(time_s: ArrayLike, body_rate_rad_s: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike) -> Series:
    """The heading the gyros alone give, up to a constant (rad, unwrapped): the integral of the
    Euler yaw rate ψ̇ = (q sin φ + r cos φ) / cos θ (body rates p, q, r; ZYX angles), by the
    trapezoid rule. It never sees the compass, unlike the EKF's yaw, whose compass fusion moves
    it by tens of degrees within seconds on a badly calibrated vehicle (SITL flight_box_B)."""
    t = np.asarray(time_s, dtype=float)
    w = np.asarray(body_rate_rad_s, dtype=float).reshape(-1, 3)
    roll, pitch = np.asarray(roll_rad, dtype=float), np.asarray(pitch_rad, dtype=float)
    order = np.argsort(t, kind="stable")
    t, w, roll, pitch = t[order], w[order], roll[order], pitch[order]
    rate = (w[:, 1] * np.sin(roll) + w[:, 2] * np.cos(roll)) / np.maximum(np.cos(pitch), 0.1)
    heading = np.r_[0.0, np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))]
    return Series(t, heading)

"""How the simulated vehicle is turned: still, scripted tumbles, or a pilot following advice.

Every motion answers ``attitude(t_s) -> q`` (body → NED, [w, x, y, z]) for sim time t_s;
the scripted ones are closed-form in t so a recording is the same whatever the loop timing.

* still: level, nose 30° east of north.
* tumble: q = q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ) with φ = 60 °/s · t, θ = 85° · sin(2π t / 80 s),
  ψ = 11 °/s · t: a spiral whose body-frame field direction covers the whole sphere (no point
  farther than ~20° from a sample) within the first 60 s.
* yaw: a heavy vehicle that can only be yawed: ψ = 20 °/s · t, roll/pitch within ±8°.
* sides: PX4's six sides (level, upside down, nose down, nose up, left, right side down):
  2 s to turn onto a side, then 8 s turning about the vertical at 45 °/s.
* follow: a hand-held vehicle turned toward ``set_target`` at a human 30–90 °/s (drawn per
  target) with a little hand jitter (±1.5°, 0.7 Hz and 1.9 Hz).
* heavy: "follow" for a vehicle that cannot be turned over: its tilt from level never exceeds
  :data:`HEAVY_MAX_TILT_DEG`, whatever it is asked (a target beyond is taken back to the limit
  about the horizontal axis it leans on, keeping its heading; so is the jittered attitude).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.sim.frames import (
    quat_angle_between,
    quat_from_axis_angle,
    quat_from_euler,
    quat_multiply,
    quat_normalize,
    quat_slerp,
    quat_to_dcm,
)

Quat = NDArray[np.float64]
MOTIONS = ("still", "tumble", "yaw", "sides", "follow", "heavy")
#: the most a "heavy" vehicle tilts from level, degrees
HEAVY_MAX_TILT_DEG = 30.0

# PX4 side order (calibration_routines detect_orientation): roll, pitch in degrees
_SIDES_DEG = ((0, 0), (180, 0), (0, -90), (0, 90), (-90, 0), (90, 0))
_SIDE_TURN_S, _SIDE_HOLD_S, _SIDE_YAW_RATE_DEG = 2.0, 8.0, 45.0


class Motion:
    """Base: a closed-form attitude of sim time."""

    def attitude(self, t_s: float) -> Quat:
        raise NotImplementedError


class Still(Motion):
    def attitude(self, t_s: float) -> Quat:
        return quat_from_euler(0.0, 0.0, math.radians(30.0))


class Tumble(Motion):
    def attitude(self, t_s: float) -> Quat:
        return quat_from_euler(math.radians(60.0 * t_s), math.radians(85.0) * math.sin(2 * math.pi * t_s / 80.0),
                               math.radians(11.0 * t_s))


class YawOnly(Motion):
    def attitude(self, t_s: float) -> Quat:
        return quat_from_euler(math.radians(8.0) * math.sin(2 * math.pi * t_s / 11.0),
                               math.radians(8.0) * math.sin(2 * math.pi * t_s / 7.0 + 1.0),
                               math.radians(20.0 * t_s))


class Sides(Motion):
    def attitude(self, t_s: float) -> Quat:
        period = _SIDE_TURN_S + _SIDE_HOLD_S
        n = int(t_s // period)
        into = t_s - n * period
        side = self._side(n % 6)
        if into < _SIDE_TURN_S:
            prev = quat_multiply(quat_from_axis_angle((0, 0, 1), math.radians(_SIDE_YAW_RATE_DEG * _SIDE_HOLD_S)),
                                 self._side((n - 1) % 6)) if n > 0 else side
            return quat_slerp(prev, side, into / _SIDE_TURN_S)
        yaw = math.radians(_SIDE_YAW_RATE_DEG * (into - _SIDE_TURN_S))
        return quat_multiply(quat_from_axis_angle((0, 0, 1), yaw), side)  # about the vertical (NED z)

    @staticmethod
    def _side(k: int) -> Quat:
        roll, pitch = _SIDES_DEG[k]
        return quat_from_euler(math.radians(roll), math.radians(pitch), 0.0)


def limit_tilt(q_wxyz: ArrayLike, max_tilt_deg: float) -> Quat:
    """The attitude nearest to q whose tilt from level (angle of the body z axis from NED down)
    is at most ``max_tilt_deg``: q rotated back about the horizontal axis z_body × down."""
    q = quat_normalize(q_wxyz)
    z_ned = quat_to_dcm(q)[:, 2]
    tilt = math.acos(max(-1.0, min(1.0, float(z_ned[2]))))
    excess = tilt - math.radians(max_tilt_deg)
    if excess <= 0.0:
        return q
    axis = np.cross(z_ned, (0.0, 0.0, 1.0))
    if np.linalg.norm(axis) < 1e-9:  # upside down exactly: lean back over the nose
        axis = quat_to_dcm(q)[:, 1]
    return quat_normalize(quat_multiply(quat_from_axis_angle(axis, excess), q))


class Follow(Motion):
    """A pilot turning the vehicle toward the latest target attitude (the coach's advice);
    ``max_tilt_deg``: a vehicle that cannot tilt further from level (None: no limit)."""

    def __init__(self, seed: int = 0, max_tilt_deg: float | None = None) -> None:
        self._rng = np.random.default_rng(seed)
        self._max_tilt_deg = max_tilt_deg
        self._q = Still().attitude(0.0)
        self._target: Quat | None = None
        self._rate_rad_s = math.radians(60.0)
        self._t_s = 0.0

    def set_target(self, q_wxyz: ArrayLike) -> None:
        q = quat_normalize(np.asarray(q_wxyz, dtype=float).reshape(4))
        if self._max_tilt_deg is not None:
            q = limit_tilt(q, self._max_tilt_deg)
        if self._target is None or quat_angle_between(q, self._target) > 1e-3:
            self._rate_rad_s = math.radians(float(self._rng.uniform(30.0, 90.0)))
        self._target = q

    def attitude(self, t_s: float) -> Quat:
        dt = max(0.0, t_s - self._t_s)
        self._t_s = t_s
        if self._target is not None and dt > 0.0:
            remaining = quat_angle_between(self._q, self._target)
            if remaining > 1e-6:
                self._q = quat_slerp(self._q, self._target, min(1.0, self._rate_rad_s * dt / remaining))
        jitter = math.radians(1.5)
        wobble = (jitter * math.sin(2 * math.pi * 0.7 * t_s), jitter * math.sin(2 * math.pi * 1.9 * t_s + 0.5), 0.0)
        q = quat_multiply(self._q, quat_from_euler(*wobble))
        return q if self._max_tilt_deg is None else limit_tilt(q, self._max_tilt_deg)


def make_motion(name: str, seed: int = 0) -> Motion:
    classes = {"still": Still, "tumble": Tumble, "yaw": YawOnly, "sides": Sides}
    if name == "follow":
        return Follow(seed)
    if name == "heavy":
        return Follow(seed, max_tilt_deg=HEAVY_MAX_TILT_DEG)
    if name not in classes:
        raise ValueError(f"motion must be one of {', '.join(MOTIONS)}, not {name!r}")
    return classes[name]()

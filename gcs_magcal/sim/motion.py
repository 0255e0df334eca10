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
* flight: a quadcopter flight (:class:`Flight`): armed on the ground, take-off to 20 m, a 100 m
  box at 12 m/s with the nose turned onto each leg, a figure eight of two banked 30 m circles
  at 8 m/s (right, then left), a climb to 67 m at 8 m/s, a descent at 5 m/s, landing, disarm.

Besides the attitude, a motion gives the kinematics the telemetry reports (position from home,
velocity, acceleration, all NED) and the power train: throttle (0..1), battery current (A) and
whether the vehicle is armed. Only "flight" moves; the others stay at home, disarmed, drawing
the avionics' :data:`IDLE_CURRENT_A`.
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
    quats_from_dcms,
)

Quat = NDArray[np.float64]
MOTIONS = ("still", "tumble", "yaw", "sides", "follow", "heavy", "flight")
#: battery current of a disarmed vehicle (avionics), A
IDLE_CURRENT_A = 0.5
#: the most a "heavy" vehicle tilts from level, degrees
HEAVY_MAX_TILT_DEG = 30.0

# PX4 side order (calibration_routines detect_orientation): roll, pitch in degrees
_SIDES_DEG = ((0, 0), (180, 0), (0, -90), (0, 90), (-90, 0), (90, 0))
_SIDE_TURN_S, _SIDE_HOLD_S, _SIDE_YAW_RATE_DEG = 2.0, 8.0, 45.0


class Motion:
    """Base: a closed-form attitude of sim time; a vehicle that stays at home, disarmed."""

    def attitude(self, t_s: float) -> Quat:
        raise NotImplementedError

    def kinematics(self, t_s: float) -> Kinematics:
        """Where the vehicle is and what its power train does at t_s."""
        return Kinematics()


class Kinematics:
    """Position from home, velocity and acceleration (NED, m, m/s, m/s²) and the power train."""

    __slots__ = ("accel_ned_m_s2", "armed", "current_a", "position_ned_m", "throttle", "velocity_ned_m_s")

    def __init__(self, position_ned_m: NDArray[np.float64] | None = None,
                 velocity_ned_m_s: NDArray[np.float64] | None = None, accel_ned_m_s2: NDArray[np.float64] | None = None,
                 throttle: float = 0.0, current_a: float = IDLE_CURRENT_A, armed: bool = False) -> None:
        self.position_ned_m = np.zeros(3) if position_ned_m is None else position_ned_m
        self.velocity_ned_m_s = np.zeros(3) if velocity_ned_m_s is None else velocity_ned_m_s
        self.accel_ned_m_s2 = np.zeros(3) if accel_ned_m_s2 is None else accel_ned_m_s2
        self.throttle = throttle
        self.current_a = current_a
        self.armed = armed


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


GRAVITY_M_S2 = 9.80665
FLIGHT_RATE_HZ = 50.0
HOVER_THROTTLE = 0.4
HOVER_CURRENT_A = 28.0  # motors at hover, on top of the avionics
ARMED_IDLE = (0.1, 2.0)  # throttle, current on the ground with the motors spinning (MOT_SPIN_ARM)
_DRAG_H, _DRAG_V = 0.15, 0.3  # 1/s: aerodynamic drag per unit mass and speed
_RAMP_S = 2.0


def _smoothstep(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3.0 - 2.0 * x)


class Flight(Motion):
    """A scripted quadcopter flight, computed once on a 50 Hz grid and interpolated.

    Commanded velocity and heading per phase (ramps of 2 s), smoothed over 1 s, integrated to
    position and differentiated to acceleration. The attitude is the one that points the thrust
    where it must go: thrust/mass f = a − g + drag (drag = k_h v_h + k_v v_z), body z = −f̂, the
    nose along the heading as far as the tilt allows. Throttle = hover · |f| / g; current =
    avionics + hover current · (throttle / hover)^1.5 (rotor power ∝ thrust^1.5).
    """

    def __init__(self) -> None:
        rows = list(self._commands())
        n = len(rows)
        dt = 1.0 / FLIGHT_RATE_HZ
        self.t_s = np.arange(n) * dt
        v_cmd = np.array([r[0] for r in rows])
        kernel = np.ones(int(FLIGHT_RATE_HZ)) / FLIGHT_RATE_HZ
        pad = len(kernel) // 2
        padded = np.vstack([np.repeat(v_cmd[:1], pad, 0), v_cmd, np.repeat(v_cmd[-1:], pad, 0)])
        vel = np.column_stack([np.convolve(padded[:, i], kernel, mode="same")[pad:pad + n] for i in range(3)])
        on_ground = np.array([r[2] for r in rows])
        vel[on_ground] = 0.0
        pos = np.cumsum(vel, axis=0) * dt
        pos[:, 2] = np.minimum(pos[:, 2], 0.0)  # never below the ground
        acc = np.gradient(vel, dt, axis=0)
        drag = np.column_stack([_DRAG_H * vel[:, 0], _DRAG_H * vel[:, 1], _DRAG_V * vel[:, 2]])
        thrust = acc + drag - np.array([0.0, 0.0, GRAVITY_M_S2])  # f = a − g + drag, NED
        yaw = np.array([r[1] for r in rows])
        self.q = _attitudes_for(thrust, yaw)
        armed = np.array([r[3] for r in rows])
        throttle = HOVER_THROTTLE * np.linalg.norm(thrust, axis=1) / GRAVITY_M_S2
        current = IDLE_CURRENT_A + HOVER_CURRENT_A * (throttle / HOVER_THROTTLE) ** 1.5
        grounded_armed = on_ground & armed
        throttle[grounded_armed], current[grounded_armed] = ARMED_IDLE
        throttle[~armed], current[~armed] = 0.0, IDLE_CURRENT_A
        self.position_ned_m, self.velocity_ned_m_s, self.accel_ned_m_s2 = pos, vel, acc
        self.throttle, self.current_a, self.armed = throttle, current, armed
        self.duration_s = float(self.t_s[-1])

    @staticmethod
    def _commands():
        """(commanded velocity NED, heading rad, on the ground, armed) per 50 Hz step."""
        dt = 1.0 / FLIGHT_RATE_HZ
        state = {"yaw": 0.0, "alt": 0.0}

        def hold(duration_s: float, *, ground: bool = False, armed: bool = True, v=(0.0, 0.0, 0.0)):
            for _ in range(int(duration_s * FLIGHT_RATE_HZ)):
                yield np.array(v, dtype=float), state["yaw"], ground, armed

        def vertical(target_alt_m: float, speed_m_s: float):
            dist = target_alt_m - state["alt"]
            duration = abs(dist) / speed_m_s + _RAMP_S
            for i in range(int(duration * FLIGHT_RATE_HZ)):
                t = i * dt
                ramp = _smoothstep(t / _RAMP_S) * _smoothstep((duration - t) / _RAMP_S)
                yield np.array([0.0, 0.0, -np.sign(dist) * speed_m_s * ramp]), state["yaw"], False, True
            state["alt"] = target_alt_m

        def turn(to_yaw: float, duration_s: float = 3.0):
            start = state["yaw"]
            delta = (to_yaw - start + math.pi) % (2 * math.pi) - math.pi
            for i in range(int(duration_s * FLIGHT_RATE_HZ)):
                yield np.zeros(3), start + delta * _smoothstep(i * dt / duration_s), False, True
            state["yaw"] = start + delta

        def leg(distance_m: float, speed_m_s: float, ramp_s: float = 4.0):
            duration = distance_m / speed_m_s + ramp_s
            direction = np.array([math.cos(state["yaw"]), math.sin(state["yaw"]), 0.0])
            for i in range(int(duration * FLIGHT_RATE_HZ)):
                t = i * dt
                ramp = _smoothstep(t / ramp_s) * _smoothstep((duration - t) / ramp_s)
                yield direction * speed_m_s * ramp, state["yaw"], False, True

        def figure_eight(radius_m: float, speed_m_s: float):
            """Two full banked circles, nose forward: right (yaw rising), then left."""
            yaw = state["yaw"]
            speed = 0.0
            for sign in (+1.0, -1.0):
                turned = 0.0
                while turned < 2 * math.pi:
                    speed = min(speed_m_s, speed + speed_m_s / _RAMP_S * dt)
                    step = speed / radius_m * dt
                    yaw += sign * step
                    turned += step
                    yield np.array([math.cos(yaw), math.sin(yaw), 0.0]) * speed, yaw, False, True
            for i in range(int(_RAMP_S * FLIGHT_RATE_HZ)):
                yield np.array([math.cos(yaw), math.sin(yaw), 0.0]) * speed * (1 - _smoothstep(i * dt / _RAMP_S)), \
                    yaw, False, True
            state["yaw"] = yaw

        yield from hold(4.0, ground=True, armed=False)
        yield from hold(3.0, ground=True)  # armed, motors at MOT_SPIN_ARM
        yield from vertical(20.0, 2.0)  # take-off
        yield from hold(2.0)
        for heading_deg in (0.0, 90.0, 180.0, 270.0):  # the box, nose onto each leg
            yield from turn(math.radians(heading_deg))
            yield from leg(100.0, 12.0)
            yield from hold(1.0)
        yield from figure_eight(30.0, 8.0)
        yield from hold(2.0)
        yield from vertical(67.0, 8.0)  # climb at high throttle
        yield from hold(2.0)
        yield from vertical(20.0, 5.0)
        yield from hold(1.0)
        yield from vertical(0.0, 1.5)  # land
        yield from hold(2.0, ground=True)
        yield from hold(6.0, ground=True, armed=False)  # auto-disarm

    def _index(self, t_s: float) -> tuple[int, float]:
        x = min(max(t_s, 0.0), self.duration_s) * FLIGHT_RATE_HZ
        i = min(int(x), len(self.t_s) - 2)
        return i, x - i

    def attitude(self, t_s: float) -> Quat:
        i, frac = self._index(t_s)
        a, b = self.q[i], self.q[i + 1]
        return quat_normalize(a + frac * ((b if np.dot(a, b) >= 0 else -b) - a))

    def kinematics(self, t_s: float) -> Kinematics:
        i, frac = self._index(t_s)
        lerp = lambda arr: arr[i] + frac * (arr[i + 1] - arr[i])  # noqa: E731
        return Kinematics(lerp(self.position_ned_m), lerp(self.velocity_ned_m_s), lerp(self.accel_ned_m_s2),
                          float(lerp(self.throttle)), float(lerp(self.current_a)), bool(self.armed[i]))


def _attitudes_for(thrust_ned: NDArray[np.float64], yaw_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per row, the attitude whose body −z points along the thrust and whose nose is as near the
    heading as that allows, as [w, x, y, z] (from the rotation matrix, largest pivot first)."""
    z = -thrust_ned / np.linalg.norm(thrust_ned, axis=1)[:, None]
    heading = np.column_stack([np.cos(yaw_rad), np.sin(yaw_rad), np.zeros(len(yaw_rad))])
    x = heading - np.sum(heading * z, axis=1)[:, None] * z
    x /= np.linalg.norm(x, axis=1)[:, None]
    y = np.cross(z, x)
    m = np.stack([x, y, z], axis=2)  # columns: body axes in NED
    return quats_from_dcms(m)


def make_motion(name: str, seed: int = 0) -> Motion:
    classes = {"still": Still, "tumble": Tumble, "yaw": YawOnly, "sides": Sides, "flight": Flight}
    if name == "follow":
        return Follow(seed)
    if name == "heavy":
        return Follow(seed, max_tilt_deg=HEAVY_MAX_TILT_DEG)
    if name not in classes:
        raise ValueError(f"motion must be one of {', '.join(MOTIONS)}, not {name!r}")
    return classes[name]()

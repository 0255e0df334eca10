"""Rotations for the simulated vehicle: quaternions, Euler angles and sensor mountings.

Conventions (team brief): quaternions are [w, x, y, z], Hamilton, rotating body → NED, so a
vector in body axes is v_ned = R(q) · v_body and the field a body-fixed sensor sees is
h_body = R(q)ᵀ · h_ned. Euler angles are roll/pitch/yaw, ZYX, as MAVLink ATTITUDE.

Sensor mountings use the MAVLink/ArduPilot ``Rotation`` enum (COMPASS_ORIENTn, and PX4's
CAL_MAGn_ROT with the same first values): the firmware rotates a sensor-frame reading by
R_mount to get body axes, ``v_body = R_mount · v_sensor``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Vec = NDArray[np.float64]


def quat_multiply(a: ArrayLike, b: ArrayLike) -> Vec:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    aw, ax, ay, az = np.asarray(a, dtype=float)
    bw, bx, by, bz = np.asarray(b, dtype=float)
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_normalize(q: ArrayLike) -> Vec:
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_from_axis_angle(axis: ArrayLike, angle_rad: float) -> Vec:
    axis = np.asarray(axis, dtype=float)
    norm = np.linalg.norm(axis)
    if norm == 0.0 or angle_rad == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    half = 0.5 * angle_rad
    return np.concatenate([[math.cos(half)], math.sin(half) * axis / norm])


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Vec:
    """ZYX Euler (radians) → quaternion: q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll)."""
    qz = quat_from_axis_angle((0, 0, 1), yaw)
    qy = quat_from_axis_angle((0, 1, 0), pitch)
    qx = quat_from_axis_angle((1, 0, 0), roll)
    return quat_multiply(quat_multiply(qz, qy), qx)


def quat_to_dcm(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix R with v_ned = R · v_body."""
    w, x, y, z = quat_normalize(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quats_from_dcms(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices (N, 3, 3), v_ned = R · v_body → quaternions (N, 4) [w, x, y, z], w ≥ 0
    (Shepperd: of the four pivots the largest is used per row)."""
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    pivots = np.stack([1 + tr, 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], 1 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2],
                       1 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1]], axis=1)
    k = np.argmax(pivots, axis=1)
    s = 2.0 * np.sqrt(np.maximum(pivots[np.arange(len(m)), k], 1e-12))
    a, b, c = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    d, e, f = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    q = np.select([k[:, None] == 0, k[:, None] == 1, k[:, None] == 2], [
        np.column_stack([s / 4, a / s, b / s, c / s]), np.column_stack([a / s, s / 4, d / s, e / s]),
        np.column_stack([b / s, d / s, s / 4, f / s])], np.column_stack([c / s, e / s, f / s, s / 4]))
    q /= np.linalg.norm(q, axis=1)[:, None]
    return np.where(q[:, :1] < 0, -q, q)


def quat_to_euler(q: ArrayLike) -> tuple[float, float, float]:
    """Quaternion → (roll, pitch, yaw) radians, ZYX."""
    r = quat_to_dcm(q)
    roll = math.atan2(r[2, 1], r[2, 2])
    pitch = -math.asin(max(-1.0, min(1.0, r[2, 0])))
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw


def quat_angle_between(a: ArrayLike, b: ArrayLike) -> float:
    """Smallest rotation angle (radians) taking attitude a to attitude b."""
    dot = abs(float(np.dot(quat_normalize(a), quat_normalize(b))))
    return 2.0 * math.acos(min(1.0, dot))


def quat_slerp(a: ArrayLike, b: ArrayLike, fraction: float) -> Vec:
    """Spherical interpolation from a (fraction 0) to b (fraction 1), the short way round."""
    a = quat_normalize(a)
    b = quat_normalize(b)
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:
        return quat_normalize(a + fraction * (b - a))
    theta = math.acos(dot)
    return quat_normalize((math.sin((1 - fraction) * theta) * a + math.sin(fraction * theta) * b) / math.sin(theta))


def body_rate(q_prev: ArrayLike, q_next: ArrayLike, dt_s: float) -> Vec:
    """Body-frame angular rate (rad/s) that turns q_prev into q_next in dt_s: q_next = q_prev ⊗ δq."""
    if dt_s <= 0.0:
        return np.zeros(3)
    conj = np.asarray(q_prev, dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])
    dq = quat_normalize(quat_multiply(conj, q_next))
    angle = 2.0 * math.acos(min(1.0, dq[0]))
    sin_half = math.sqrt(max(0.0, 1.0 - dq[0] ** 2))
    if sin_half < 1e-12:
        return np.zeros(3)
    return dq[1:] / sin_half * angle / dt_s


def _rot_x(deg: float) -> NDArray[np.float64]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(deg: float) -> NDArray[np.float64]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(deg: float) -> NDArray[np.float64]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


#: ArduPilot Rotation (libraries/AP_Math/rotations.h, COMPASS_ORIENTn / AHRS_ORIENTATION): value →
#: (roll, pitch, yaw) degrees, applied as R = Rz(yaw) · Ry(pitch) · Rx(roll) (Vector3::rotate:
#: roll first, then pitch, then yaw). 38 is a literal matrix there (below).
SENSOR_ROTATIONS_DEG: dict[int, tuple[float, float, float]] = {
    0: (0, 0, 0), 1: (0, 0, 45), 2: (0, 0, 90), 3: (0, 0, 135), 4: (0, 0, 180), 5: (0, 0, 225),
    6: (0, 0, 270), 7: (0, 0, 315), 8: (180, 0, 0), 9: (180, 0, 45), 10: (180, 0, 90),
    11: (180, 0, 135), 12: (0, 180, 0), 13: (180, 0, 225), 14: (180, 0, 270), 15: (180, 0, 315),
    16: (90, 0, 0), 17: (90, 0, 45), 18: (90, 0, 90), 19: (90, 0, 135), 20: (270, 0, 0),
    21: (270, 0, 45), 22: (270, 0, 90), 23: (270, 0, 135), 24: (0, 90, 0), 25: (0, 270, 0),
    26: (0, 180, 90), 27: (0, 180, 270), 28: (90, 90, 0), 29: (180, 90, 0), 30: (270, 90, 0),
    31: (90, 180, 0), 32: (270, 180, 0), 33: (90, 270, 0), 34: (180, 270, 0), 35: (270, 270, 0),
    36: (90, 180, 90), 37: (90, 0, 270), 39: (0, 315, 0), 40: (90, 315, 0), 41: (0, 7, 0),
    42: (45, 0, 0), 43: (315, 0, 0),
}
#: ArduPilot ROTATION_ROLL_90_PITCH_68_YAW_293, as rotate() writes it out
_AP_ROLL_90_PITCH_68_YAW_293 = np.array([
    [0.143038972312237, 0.368776486503204, -0.918446381343087],
    [-0.332132777796647, -0.856289421466419, -0.395545502562965],
    [-0.932323801215512, 0.361624570082092, 0.0],
])
#: PX4 rot_lookup (src/lib/conversion/rotation.h, CAL_MAGn_ROT / SENS_BOARD_ROT): 0..40 as
#: ArduPilot (38 with the integer angles 90/68/293), then PX4's own; applied as Dcm(Euler).
PX4_ROTATIONS_DEG: dict[int, tuple[float, float, float]] = {
    **{k: v for k, v in SENSOR_ROTATIONS_DEG.items() if k <= 40}, 38: (90, 68, 293),
    41: (270, 0, 180), 42: (270, 0, 270), 43: (0, 90, 180), 44: (0, 9, 180), 45: (0, 45, 0),
    46: (270, 0, 225), 47: (270, 0, 315),
}


def sensor_rotation(value: int, autopilot: str = "ardupilot") -> NDArray[np.float64]:
    """R_mount for a rotation enum value of ``autopilot``; −1 (PX4 "internal") is the identity."""
    if value == -1:
        return np.eye(3)
    if autopilot == "ardupilot" and int(value) == 38:
        return _AP_ROLL_90_PITCH_68_YAW_293.copy()
    table = SENSOR_ROTATIONS_DEG if autopilot == "ardupilot" else PX4_ROTATIONS_DEG
    try:
        roll, pitch, yaw = table[int(value)]
    except KeyError:
        raise ValueError(f"sensor rotation {value} is not in {autopilot}'s enum") from None
    return _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)

"""Attitude quaternions: [w, x, y, z], Hamilton, rotating body → NED (as MAVLink ATTITUDE_QUATERNION).

With R = R(q) the attitude, a vector measured in the body frame is v_ned = R v_body, so the earth
field seen by the body is Rᵀ f_ned. Euler angles are MAVLink ATTITUDE's roll, pitch, yaw in radians,
ZYX order: q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll). One set of helpers for the whole tool (the
simulated vehicle keeps its own in :mod:`gcs_magcal.sim.frames`, so that a convention error in one
cannot hide in the other).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def q_mul(p: ArrayLike, q: ArrayLike) -> NDArray[np.float64]:
    """Hamilton product p ⊗ q, [w, x, y, z]."""
    pw, px, py, pz = np.asarray(p, dtype=float)
    qw, qx, qy, qz = np.asarray(q, dtype=float)
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def q_to_matrix(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix of a quaternion (body → NED when q is the attitude)."""
    return q_to_matrices(np.asarray(q, dtype=float).reshape(1, 4))[0]


def q_to_matrices(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrices (N, 3, 3) of quaternions (N, 4)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def q_from_axis_angle(axis: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    a = np.asarray(axis, dtype=float)
    n = np.linalg.norm(a)
    if n == 0:
        return np.array([1.0, 0, 0, 0])
    return np.r_[math.cos(angle_rad / 2), math.sin(angle_rad / 2) * a / n]


def q_from_euler(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> NDArray[np.float64]:
    """ZYX Euler angles (radians, as MAVLink ATTITUDE) → quaternion body → NED, q = q_z ⊗ q_y ⊗ q_x.

    Scalars give (4,); arrays broadcast and give (..., 4).
    """
    r, p, y = (np.asarray(a, dtype=float) / 2 for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def q_to_euler(q: ArrayLike) -> tuple[float, float, float]:
    """Quaternion → ZYX (roll, pitch, yaw) radians."""
    R = q_to_matrix(q)
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def q_angle_deg(p: ArrayLike, q: ArrayLike) -> float:
    """Angle of the rotation between two attitudes, degrees (0..180)."""
    d = abs(float(np.dot(np.asarray(p, float) / np.linalg.norm(p), np.asarray(q, float) / np.linalg.norm(q))))
    return math.degrees(2 * math.acos(min(1.0, d)))

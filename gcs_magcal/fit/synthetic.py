"""Synthetic magnetometer samples for tests and benchmarks: m = D u + b + e (crlb.md's model).

u is the unit Earth field in the body frame (FRD) for a set of attitudes, D a symmetric
distortion whose scale is the field strength as the sensor sees it, b the combined bias, and
e ~ N(0, σ²I). Nothing here touches a vehicle; the simulator has its own, richer model.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def field_direction_ned(inclination_deg: float) -> NDArray[np.float64]:
    """Unit Earth field pointing north and down by the inclination (declination 0)."""
    inc = np.radians(inclination_deg)
    return np.array([np.cos(inc), 0.0, np.sin(inc)])


def body_directions(rng: np.random.Generator, n: int, tilt_max_deg: float | None = None,
                    inclination_deg: float = 64.0) -> NDArray[np.float64]:
    """(n, 3) unit field vectors in the body frame.

    ``tilt_max_deg=None``: attitudes uniform over the rotation group (a full sphere of field
    directions). Otherwise yaw is uniform and the tilt from level is uniform in area up to the
    limit (a heavy vehicle that can be turned but only tipped a little).
    """
    if tilt_max_deg is None:
        u = rng.normal(size=(n, 3))
        return u / np.linalg.norm(u, axis=1)[:, None]
    f = field_direction_ned(inclination_deg)
    yaw = rng.uniform(0, 2 * np.pi, n)
    cos_tilt = rng.uniform(np.cos(np.radians(tilt_max_deg)), 1.0, n)
    tilt = np.arccos(cos_tilt)
    axis_az = rng.uniform(0, 2 * np.pi, n)
    # body → NED rotation R = Rz(yaw) · Rot(axis in the horizontal plane, tilt); body field = Rᵀ f
    c, s = np.cos(yaw), np.sin(yaw)
    f_yawed = np.column_stack([c * f[0] + s * f[1], -s * f[0] + c * f[1], np.full(n, f[2])])
    k = np.column_stack([np.cos(axis_az), np.sin(axis_az), np.zeros(n)])
    ct, st = np.cos(tilt)[:, None], np.sin(tilt)[:, None]
    # Rodrigues for the inverse rotation (angle −tilt about k)
    return f_yawed * ct - np.cross(k, f_yawed) * st + k * np.sum(k * f_yawed, axis=1)[:, None] * (1 - ct)


def random_distortion(rng: np.random.Generator, field_ut: float = 50.0, spread: float = 0.15,
                      bias_max_ratio: float = 1.5) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A symmetric PD D (eigenvalues field·(1 ± spread), random axes) and a bias up to ratio × field."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    d = (q * (field_ut * (1 + rng.uniform(-spread, spread, 3)))) @ q.T
    b_dir = rng.normal(size=3)
    b = b_dir / np.linalg.norm(b_dir) * rng.uniform(0, bias_max_ratio * field_ut)
    return d, b


def samples(rng: np.random.Generator, directions: NDArray[np.float64], distortion: NDArray[np.float64],
            bias_ut: NDArray[np.float64], noise_std_ut: float) -> NDArray[np.float64]:
    """Raw readings m = D u + b + e (µT)."""
    return directions @ distortion.T + bias_ut + rng.normal(scale=noise_std_ut, size=directions.shape)


def level_turn_headings(n: int = 360) -> NDArray[np.float64]:
    """Headings (rad) of a level vehicle turning once around."""
    return np.linspace(0, 2 * np.pi, n, endpoint=False)


def level_turn_directions(headings_rad: NDArray[np.float64], inclination_deg: float) -> NDArray[np.float64]:
    """Body-frame unit field of a level vehicle at each heading: (cos I cos ψ, −cos I sin ψ, sin I)."""
    inc = np.radians(inclination_deg)
    return np.column_stack([np.cos(inc) * np.cos(headings_rad), -np.cos(inc) * np.sin(headings_rad),
                            np.full(len(headings_rad), np.sin(inc))])


def heading_rad(corrected: NDArray[np.float64]) -> NDArray[np.float64]:
    """Magnetic heading of a level vehicle from the corrected body field (FRD): atan2(−y, x)."""
    return np.arctan2(-corrected[:, 1], corrected[:, 0])


def flight_history(rng: np.random.Generator, duration_s: float = 180.0, rate_hz: float = 10.0,
                   hover_current_a: float = 28.0) -> dict[str, NDArray[np.float64]]:
    """A multicopter-like flight (radians, amps): four box legs (nose on each leg, pitched
    forward while cruising), two banked circles, a climb at high and a descent at low current.

    Current follows thrust: hover current / (cos roll cos pitch), 1.6× in the climb, 0.5× in
    the descent, with ±5 % noise. Yaw is continuous (turns at 45°/s, circles at 20°/s). The
    schedule is scaled to ``duration_s``; returns time_s, roll, pitch, yaw, current_a.
    """
    n = int(duration_s * rate_hz)
    s = np.linspace(0.0, 1.0, n, endpoint=False)  # fraction of the flight
    roll = np.zeros(n)
    pitch = np.zeros(n)
    yaw = np.zeros(n)
    thrust = np.ones(n)
    legs = s < 0.4  # four legs with 90° turns
    leg = np.floor(s / 0.1)
    frac = s / 0.1 - leg
    yaw[legs] = np.radians(90.0) * (leg[legs] + np.clip((frac[legs] - 0.9) / 0.1, 0, 1))
    pitch[legs] = np.radians(-12.0) * np.sin(np.pi * np.clip(frac[legs] / 0.9, 0, 1)) ** 0.3
    circ = (s >= 0.4) & (s < 0.75)
    cf = (s[circ] - 0.4) / 0.35
    yaw[circ] = 2 * np.pi * 2 * cf
    roll[circ] = np.radians(15.0) * np.sign(np.sin(2 * np.pi * cf) + 1e-9)  # bank both ways
    climb = (s >= 0.75) & (s < 0.85)
    thrust[climb] = 1.6
    pitch[climb] = np.radians(4.0) * np.sin(2 * np.pi * 3 * (s[climb] - 0.75) / 0.1)
    descent = s >= 0.85
    thrust[descent] = 0.5
    roll[descent] = np.radians(6.0) * np.sin(2 * np.pi * 2 * (s[descent] - 0.85) / 0.15)
    yaw[climb | descent] = np.radians(45.0)
    # gusts: small attitude noise
    roll += np.radians(1.5) * rng.standard_normal(n)
    pitch += np.radians(1.5) * rng.standard_normal(n)
    current = hover_current_a * thrust / (np.cos(roll) * np.cos(pitch)) * (1 + 0.05 * rng.standard_normal(n))
    return {"time_s": np.arange(n) / rate_hz, "roll": roll, "pitch": pitch, "yaw": yaw, "current_a": current}


def random_attitudes(rng: np.random.Generator, n: int, tilt_max_deg: float | None = None) -> NDArray[np.float64]:
    """(n, 4) attitude quaternions [w, x, y, z] (body → NED): uniform over the rotation group
    (a tumble) for ``tilt_max_deg=None``, else uniform yaw and a tilt from level uniform in area
    up to the limit, about a random horizontal axis (as :func:`body_directions`)."""
    if tilt_max_deg is None:
        q = rng.normal(size=(n, 4))
        return q / np.linalg.norm(q, axis=1, keepdims=True)
    yaw = rng.uniform(0, 2 * np.pi, n)
    tilt = np.arccos(rng.uniform(np.cos(np.radians(tilt_max_deg)), 1.0, n))
    axis_az = rng.uniform(0, 2 * np.pi, n)
    q_yaw = np.column_stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)])
    q_tilt = np.column_stack([np.cos(tilt / 2), np.sin(tilt / 2) * np.cos(axis_az),
                              np.sin(tilt / 2) * np.sin(axis_az), np.zeros(n)])
    w1, x1, y1, z1 = q_yaw.T
    w2, x2, y2, z2 = q_tilt.T
    return np.column_stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])

"""How much of the sphere a calibration must cover: the one rule the coach and the gate share.

Coverage is counted on ArduPilot's 80-section grid of body-field directions
(:mod:`gcs_magcal.coach.coverage`). A vehicle turned freely reaches all 80 sections. One that can only
be yawed and tipped (a heavy vehicle) reaches only the directions the earth field f takes in the
body under those attitudes: with R = R_z(ψ) · R_k(θ) (yaw ψ, then a tilt θ ≤ θ_max about a
horizontal axis k), the body field is Rᵀ f; θ is the angle between the body's down axis and the
vertical, so "30°" means 30° whichever way the vehicle leans.

PX4's onboard calibration (``calibrate --onboard``) has the pilot hold the vehicle on each of its
six sides and turn it about the vertical there: the reachable directions are then six cones about
the body axes, R = R_z(ψ) · R_side (:func:`six_sides`, 36 of 80 sections at 60° inclination).

A calibration needs :data:`COVERAGE_FRACTION` (75 %) of the *reachable* sections lit. The gate
refuses less; the coach asks for a small margin more, because the final fit moves the centre a
little and a sample near a section edge may cross it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.coach.coverage import NUM_SECTIONS, sections_of

#: fraction of the reachable sections a calibration must light
COVERAGE_FRACTION = 0.75
#: sections the coaches ask for beyond the need (the final fit moves the centre a little)
MARGIN_SECTIONS = 2
# Where the field points when the session does not know (mid-northern latitudes, 60° down).
DEFAULT_FIELD_NED = np.array([math.cos(math.radians(60)), 0.0, math.sin(math.radians(60))])


@dataclass(frozen=True, eq=False)
class CoverageNeed:
    """``reachable`` (80 bools): the sections the vehicle can reach; ``fraction`` of them needed.

    ``max_tilt_deg`` is None for a vehicle that can be turned every way.
    """

    reachable: NDArray[np.bool_]
    fraction: float = COVERAGE_FRACTION
    max_tilt_deg: float | None = None
    motion: str = ""  # the motion that bounds ``reachable`` in the pilot's words, when not a tilt limit

    @property
    def n_reachable(self) -> int:
        return int(np.count_nonzero(self.reachable))

    @property
    def n_needed(self) -> int:
        """Sections to light: ⌈fraction · reachable⌉ (60 of 80 for a full sphere)."""
        return math.ceil(self.fraction * self.n_reachable - 1e-9)

    def n_lit(self, mask: ArrayLike) -> int:
        """Reachable sections lit in ``mask`` (80 bools)."""
        return int(np.count_nonzero(np.asarray(mask, dtype=bool) & self.reachable))

    def met(self, mask: ArrayLike) -> bool:
        return self.n_lit(mask) >= self.n_needed

    def n_coached(self, margin: int = MARGIN_SECTIONS) -> int:
        """Sections a coach asks for before it says done: the need plus a margin, at most all
        reachable (so "done" always means :meth:`met` with room to spare)."""
        return min(self.n_reachable, self.n_needed + margin)

    def describe(self) -> str:
        """The vehicle's freedom in the pilot's words."""
        if self.motion:
            return self.motion
        if self.max_tilt_deg is None:
            return "every orientation"
        return f"yaw with tilts up to {self.max_tilt_deg:.0f}°"


def full_sphere(fraction: float = COVERAGE_FRACTION) -> CoverageNeed:
    """A vehicle turned every way: all 80 sections reachable."""
    return CoverageNeed(np.ones(NUM_SECTIONS, dtype=bool), fraction)


def tilted_attitudes(max_tilt_deg: float, *, yaw_step_deg: float = 3.0, n_tilts: int = 7,
                     n_azimuths: int = 16) -> NDArray[np.float64]:
    """Attitudes q = q_z(ψ) ⊗ q_k(θ) (body → NED, [w, x, y, z]) on a grid: ψ every ``yaw_step_deg``,
    θ in ``n_tilts`` steps from 0 to ``max_tilt_deg``, the tilt axis k = (cos a, sin a, 0) at
    ``n_azimuths`` azimuths a. (N, 4)."""
    yaw = np.radians(np.arange(0.0, 360.0, yaw_step_deg))
    tilt = np.radians(np.linspace(0.0, max_tilt_deg, n_tilts))
    az = np.linspace(0.0, 2 * np.pi, n_azimuths, endpoint=False)
    y, t, a = (g.ravel() for g in np.meshgrid(yaw, tilt, az, indexing="ij"))
    cy, sy, ct, st = np.cos(y / 2), np.sin(y / 2), np.cos(t / 2), np.sin(t / 2)
    kx, ky = np.cos(a), np.sin(a)
    # Hamilton product (cy, 0, 0, sy) ⊗ (ct, st·kx, st·ky, 0)
    return np.column_stack([cy * ct, st * (cy * kx - sy * ky), st * (cy * ky + sy * kx), sy * ct])


def body_field_directions(q_wxyz: ArrayLike, field_ned: ArrayLike) -> NDArray[np.float64]:
    """Unit body-frame field Rᵀ f̂ for each attitude (N, 4) → (N, 3)."""
    q = np.asarray(q_wxyz, dtype=float).reshape(-1, 4)
    f = np.asarray(field_ned, dtype=float)
    f = f / np.linalg.norm(f)
    w, v = q[:, :1], q[:, 1:]
    # Rᵀ f is f rotated by the conjugate (w, −v): f − 2w (v × f) + 2 v × (v × f)
    vxf = np.cross(v, f)
    return f - 2 * w * vxf + 2 * np.cross(v, vxf)


def yaw_and_tilt(field_ned_ut: ArrayLike | None, max_tilt_deg: float, *, frame_to_body: ArrayLike | None = None,
                 fraction: float = COVERAGE_FRACTION) -> CoverageNeed:
    """The need of a vehicle yawed freely and tilted at most ``max_tilt_deg`` in a field
    ``field_ned_ut`` (None: :data:`DEFAULT_FIELD_NED`). ``frame_to_body``: rotation from the
    fitting frame (where coverage is counted) to the body, identity by default. The same
    arguments give the same need (cached: the coach and the gate ask for it often)."""
    reachable = _reachable("tilt", _key(field_ned_ut), float(max_tilt_deg), _key(frame_to_body))
    return CoverageNeed(reachable, fraction, float(max_tilt_deg))


#: the coverage the gate asks of a flight (``calibrate --flight``): every heading of level flight,
#: the sections the field sweeps at tilt 0; what tilt must add is judged by the fit itself
FLIGHT_TILT_DEG = 0.0


def flight(field_ned_ut: ArrayLike | None, fraction: float = COVERAGE_FRACTION) -> CoverageNeed:
    """The need of a flight: :func:`yaw_and_tilt` at :data:`FLIGHT_TILT_DEG` (the gate and the
    flight coach both count it)."""
    return yaw_and_tilt(field_ned_ut, FLIGHT_TILT_DEG, fraction=fraction)


def _key(array: ArrayLike | None) -> tuple[float, ...] | None:
    return None if array is None else tuple(np.round(np.asarray(array, dtype=float).ravel(), 6).tolist())


@lru_cache(maxsize=64)
def _reachable(kind: str, field: tuple[float, ...] | None, degrees: float,
               frame_to_body: tuple[float, ...] | None) -> NDArray[np.bool_]:
    """The sections reachable (read-only, shared) for :func:`yaw_and_tilt` (``degrees``: the
    tilt limit) / :func:`six_sides` (``degrees``: the yaw step)."""
    f = DEFAULT_FIELD_NED if field is None else np.asarray(field, dtype=float)
    q = tilted_attitudes(degrees) if kind == "tilt" else _six_sides_attitudes(degrees)
    u_body = body_field_directions(q, f)
    u_fit = u_body if frame_to_body is None else u_body @ np.asarray(frame_to_body, dtype=float).reshape(3, 3)
    reachable = np.zeros(NUM_SECTIONS, dtype=bool)
    sections = sections_of(u_fit)
    reachable[sections[sections >= 0]] = True
    reachable.setflags(write=False)
    return reachable


#: the six sides PX4 asks for (detect_orientation), as ZYX roll and pitch in degrees: level, upside
#: down, nose down, nose up (tail down), left side down, right side down
_SIX_SIDES_DEG = ((0.0, 0.0), (180.0, 0.0), (0.0, -90.0), (0.0, 90.0), (-90.0, 0.0), (90.0, 0.0))


def six_sides(field_ned_ut: ArrayLike | None, *, frame_to_body: ArrayLike | None = None,
              fraction: float = COVERAGE_FRACTION, yaw_step_deg: float = 3.0) -> CoverageNeed:
    """The need of PX4's six-sides motion: each side down, turned through a full circle about the
    vertical (q = q_z(ψ) ⊗ q_side), in a field ``field_ned_ut`` (None: :data:`DEFAULT_FIELD_NED`)."""
    reachable = _reachable("sides", _key(field_ned_ut), float(yaw_step_deg), _key(frame_to_body))
    return CoverageNeed(reachable, fraction, None, "the six sides PX4 asks for, each turned about the vertical")


def _six_sides_attitudes(yaw_step_deg: float = 3.0) -> NDArray[np.float64]:
    """Each of PX4's six sides down, turned through a full circle about the vertical."""
    yaw = np.radians(np.arange(0.0, 360.0, yaw_step_deg))
    qs = []
    for roll_deg, pitch_deg in _SIX_SIDES_DEG:
        r, p = math.radians(roll_deg) / 2, math.radians(pitch_deg) / 2
        side = np.array([math.cos(r) * math.cos(p), math.sin(r) * math.cos(p), math.cos(r) * math.sin(p),
                         -math.sin(r) * math.sin(p)])  # q_y(pitch) ⊗ q_x(roll)
        cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
        w, x, y, z = side  # (cy, 0, 0, sy) ⊗ side
        qs.append(np.column_stack([cy * w - sy * z, cy * x - sy * y, cy * y + sy * x, cy * z + sy * w]))
    return np.vstack(qs)

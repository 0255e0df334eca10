"""The coach in flight mode (``calibrate --flight``): what the flight still lacks for the flight fit.

The flight fit (:mod:`gcs_magcal.fit.aided`) rests on two yaw-free equations per sample,
``|A(raw − b − k·t)| = |B|`` and ``A(raw − b − k·t)·ĝ = B_down``. What they need of the motion:

- **every heading in level flight** ("fly a full circle"): the horizontal offsets and the soft
  iron are seen only as the body turns under the horizontal field; every 30° sector of 12;
- **roll both ways** ("bank both ways": left and right): the vertical offset and scale are separated from
  the inclination only by tilting the body's z axis both sides of the vertical;
- **the motor input at both ends of its range** ("climb at high throttle", "descend slowly"):
  ``b`` and ``k·t`` are separable only where t changes. With the hover value t₀ (the median
  airborne value), k rests on Δt: its 1σ is ≈ σ_noise / (Δt·√n). Asking for ≥ 2 s above
  1.25·t₀ and ≥ 2 s below 0.75·t₀ gives Δt ≥ 0.5·t₀, so k is determined to a few % of the
  interference at hover whenever that interference stands out of the noise at all.

Headings and banks are counted by :func:`gcs_magcal.coach.tumble.flight_missing` (the words of the
replay report's "next flight" advice). Only what the fit will use is counted: airborne
samples (armed, at least :data:`MIN_HEIGHT_M` above the take-off point) turning slower than
:data:`MAX_RATE_DPS`, the limits of :func:`gcs_magcal.fit.aided.flight_mask`. The heading is
the autopilot's yaw: it may carry the bad compass's error, but a heading error that changes
slowly only shifts which sector a sample lands in, not whether a full circle was flown — the
fit itself never uses it. Pure: attitudes and motor values in, advice out.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from gcs_magcal.coach import coverage_need
from gcs_magcal.coach.coverage import NUM_SECTIONS, sections_lit
from gcs_magcal.coach.tumble import _FLIGHT_BANK_DEG, _FLIGHT_SECTOR_SAMPLES, Advice, flight_missing

#: below this height above the take-off point samples are left out (fit.aided.flight_mask)
MIN_HEIGHT_M = 3.0
#: faster turns are left out (fit.aided.flight_mask)
MAX_RATE_DPS = 30.0
#: the motor input counts as high / low this far above / below its hover (median) value
MOTOR_SPREAD = 0.25
#: … for at least this long (vehicle time) each
MOTOR_HOLD_S = 2.0
#: a throttle range this small (0..1) is no change at all, whatever the hover value
_MIN_THROTTLE_SPAN = 0.05
#: … nor is a current range this small (A)
_MIN_CURRENT_SPAN_A = 1.0


class FlightCoach:
    """Accumulates one flight's airborne attitudes and motor input; says what is missing.

    ``observe_attitude(time_s, q_wxyz, airborne)`` per attitude message and
    ``observe_motor(time_s, value, airborne)`` per current (A) or throttle (0..1) value, in
    vehicle time; :meth:`missing`, :meth:`progress` and :meth:`advice` at any time.
    """

    def __init__(self, motor_kind: str | None = "current") -> None:
        self.motor_kind = motor_kind
        self._yaw: list[float] = []
        self._roll: list[float] = []
        self._motor_t: list[float] = []
        self._motor: list[float] = []
        self._last: tuple[float, np.ndarray] | None = None
        self._q: list[np.ndarray] = []  # the counted attitudes (the level circle's coverage)

    def observe_attitude(self, time_s: float, q_wxyz: ArrayLike, airborne: bool) -> None:
        q = np.asarray(q_wxyz, dtype=float)
        q = q / np.linalg.norm(q)
        last, self._last = self._last, (float(time_s), q)
        if not airborne or last is None or time_s <= last[0]:
            return
        # angular rate from consecutive attitudes, 2·acos|q₁·q₂| / Δt (as the fit's pre-filter)
        rate = math.degrees(2 * math.acos(min(1.0, abs(float(q @ last[1]))))) / (time_s - last[0])
        if rate > MAX_RATE_DPS:
            return
        self._q.append(q)
        w, x, y, z = q
        self._yaw.append(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        self._roll.append(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))

    def observe_motor(self, time_s: float, value: float, airborne: bool) -> None:
        if airborne and math.isfinite(value):
            self._motor_t.append(float(time_s))
            self._motor.append(float(value))

    @property
    def n_attitudes(self) -> int:
        """Airborne attitudes counted so far."""
        return len(self._yaw)

    def _motor_held_s(self) -> tuple[float, float]:
        """(time above 1.25·hover, time below 0.75·hover), seconds; (0, 0) without a change."""
        if len(self._motor) < 3:
            return 0.0, 0.0
        t, v = np.asarray(self._motor_t), np.asarray(self._motor)
        hover = float(np.median(v))
        span = max(MOTOR_SPREAD * abs(hover),
                   _MIN_THROTTLE_SPAN if self.motor_kind == "throttle" else _MIN_CURRENT_SPAN_A)
        dt = np.minimum(np.diff(t, append=t[-1]), 1.0)  # a gap in the stream holds for at most 1 s
        return float(dt[v >= hover + span].sum()), float(dt[v <= hover - span].sum())

    def coverage_mask(self, field_ned_ut: ArrayLike | None = None) -> np.ndarray:
        """80 bools: the sections the field lights at the counted attitudes (Rᵀ f, in the body),
        in ``field_ned_ut`` (None: the default field, as the gate then uses). A section counts
        with :data:`_FLIGHT_SECTOR_SAMPLES` attitudes in it, as a heading sector does: the gate
        (``session.flight``) lights one with a single sample of the fit, so one the coach counts
        is lit for the gate too."""
        if not self._q:
            return np.zeros(NUM_SECTIONS, dtype=bool)
        f = coverage_need.DEFAULT_FIELD_NED if field_ned_ut is None else field_ned_ut
        return sections_lit(coverage_need.body_field_directions(np.asarray(self._q), f), _FLIGHT_SECTOR_SAMPLES)

    def missing(self, field_ned_ut: ArrayLike | None = None) -> list[str]:
        """What the flight still lacks, in the pilot's words (empty when it has everything).
        Besides the headings and banks, the gate's own coverage rule
        (``coverage_need.flight``, the need plus the coaches' margin) on the counted attitudes,
        so that the flight is never "done" while the gate would refuse it for coverage."""
        out = flight_missing(self._yaw, self._roll, motor_determined=True)
        need = coverage_need.flight(field_ned_ut)
        # no margin: the level circle has only about 6 sections, and the gate's 75 % of them is
        # what a full circle flown with banks lights (the sections count 5 attitudes each instead)
        lit, wanted = need.n_lit(self.coverage_mask(field_ned_ut)), need.n_coached(margin=0)
        if self._q and lit < wanted and not any(m.startswith("fly a full circle") for m in out):
            out.insert(0, f"fly more headings, level: {lit} of the {need.n_reachable} sections of the "
                          f"level circle covered ({wanted} wanted)")
        if self.motor_kind is None:
            return out
        high_s, low_s = self._motor_held_s()
        if high_s < MOTOR_HOLD_S:
            out.append(f"climb at high throttle (the {self.motor_kind} well above hover for {MOTOR_HOLD_S:g} s)")
        if low_s < MOTOR_HOLD_S:
            out.append(f"descend at low throttle (the {self.motor_kind} well below hover for {MOTOR_HOLD_S:g} s)")
        return out

    def progress(self) -> float:
        """0..1: the share of heading sectors flown, banks (each way) and motor ends (each) held."""
        sectors = np.bincount((np.mod(np.asarray(self._yaw), 2 * np.pi) / (np.pi / 6)).astype(int) % 12,
                              minlength=12) if self._yaw else np.zeros(12)
        roll = np.degrees(np.asarray(self._roll)) if self._roll else np.zeros(0)
        parts = [float(np.mean(np.minimum(sectors / _FLIGHT_SECTOR_SAMPLES, 1.0))),
                 0.5 * min(1.0, np.sum(roll > _FLIGHT_BANK_DEG) / _FLIGHT_SECTOR_SAMPLES)
                 + 0.5 * min(1.0, np.sum(roll < -_FLIGHT_BANK_DEG) / _FLIGHT_SECTOR_SAMPLES)]
        if self.motor_kind is not None:
            high_s, low_s = self._motor_held_s()
            parts.append(0.5 * min(1.0, high_s / MOTOR_HOLD_S) + 0.5 * min(1.0, low_s / MOTOR_HOLD_S))
        return float(np.mean(parts))

    def advice(self, field_ned_ut: ArrayLike | None = None) -> Advice:
        """The screen's advice: what is missing (no target attitude: the pilot flies)."""
        missing = self.missing(field_ned_ut)
        if not missing:
            return Advice(None, "the flight has what the fit needs: fitting now; land and disarm to write",
                          0.0, True, progress=1.0)
        if not self._yaw:
            missing = [f"take off and climb above {MIN_HEIGHT_M:g} m", *missing]
        return Advice(None, "; ".join(missing), 0.0, False, progress=self.progress())

"""The rotation coach: where to turn the vehicle next, and when to stop.

Geometry. With R the attitude (body → NED, quaternion [w, x, y, z]) and f the earth field in
NED, the field seen in the body (fitting) frame is b = Rᵀ f. Coverage is kept on the directions
of the corrected samples (:mod:`gcs_magcal.coach.coverage`), so the pilot has to bring b onto the
directions still missing. The coach picks a target direction u in the emptiest region (largest
angle to every kept direction, within 20 % of the emptiest), the nearest one to the current b,
and the rotation nearest to the current attitude that brings the field there: R_t = R Δ with
Δ the shortest body-frame rotation taking u onto b (then R_tᵀ f = Δᵀ b = u). ``remaining_deg``
is the angle of Δ. The instruction describes R_t as the pilot sees it: where gravity falls in the
target body frame (g = R_tᵀ [0, 0, 1]: "nose down 45°", "roll onto the left side", "upside
down"), plus the change of heading.

Completion is decided by what the fit needs, not a sample count (all three): enough sections
lit (the :class:`~gcs_magcal.coach.coverage_need.CoverageNeed` the gate also judges by — 60 of 80 —
plus a margin of two, each of the six half-spheres at least half lit so the fit is not
one-sided; or nothing reachable left empty at the thinning spacing), the fit's predicted
heading uncertainty ``FitResult.heading_error_deg`` below a threshold (default 0.5°), and the
residual steady (the last fits' RMS residuals agree within 15 % + 0.05 µT).

Yaw-and-tilt mode, for a vehicle that cannot be turned over: the candidates are attitudes
tilted at most ``max_tilt_deg`` from level (any direction, any heading); only the sections those
attitudes can reach count (``coverage_need.yaw_and_tilt``). Which parameters the data then
determine is the fit's own model selection (the session fits relative to the current
calibration, :func:`gcs_magcal.fit.fit_from_current`); the advice repeats the fit's model and
the parameters it keeps (``FitResult.kept_parameters``), and completion follows the same
heading uncertainty of that fit.

When everything reachable is covered at the thinning spacing but the heading uncertainty is
still too high (a noisy sensor), ``advise`` refines the coverage's thinning (``CoverageMap.refine``,
half the area per sample, down to 1°) so that turning on keeps adding samples.

Warnings come from the sample and attitude streams (vehicle timestamps only): turning too fast
(attitude rate, or more than 12° between samples), not turning for 3 s, a field-strength jump of
more than 15 % (a magnetic disturbance; judged once 24 sections are lit), an axis saturating
(int16 limits of the stream, or flat-topped values), a compass silent for 2 s.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.attitude import q_angle_deg, q_from_axis_angle, q_mul, q_to_euler, q_to_matrix
from gcs_magcal.coach.coverage import DISPLAY_CENTRES, NUM_SECTIONS, SECTION_CENTRES, CoverageMap, sections_of
from gcs_magcal.coach.coverage_need import (
    DEFAULT_FIELD_NED,
    MARGIN_SECTIONS,
    CoverageNeed,
    body_field_directions,
    full_sphere,
    tilted_attitudes,
    yaw_and_tilt,
)
from gcs_magcal.fit import FitResult

_COS_5DEG = math.cos(math.radians(5))
# The six half-spheres of body-field directions, named by the side of the vehicle the field
# enters through (as the terminal's maps are labelled).
_HALVES = [
    (name, SECTION_CENTRES[:, axis] * sign > 0.3)
    for name, axis, sign in [
        ("belly", 2, 1),
        ("top", 2, -1),
        ("nose", 0, 1),
        ("tail", 0, -1),
        ("right", 1, 1),
        ("left", 1, -1),
    ]
]
# int16 milligauss, the range of RAW_IMU / SCALED_IMU* (ArduPilot and PX4).
INT16_LIMIT_UT = 32767 * 0.1
_FLAT_TOL_UT = 0.05
_MIN_SECTIONS_FOR_FIELD_CHECK = 24
_START = object()  # no estimate seen yet


def _rotation_between(u: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Shortest rotation (quaternion) taking unit u onto unit b."""
    axis = np.cross(u, b)
    s, c = np.linalg.norm(axis), float(np.dot(u, b))
    if s < 1e-9:
        if c > 0:
            return np.array([1.0, 0, 0, 0])
        # Opposite: any axis perpendicular to u.
        axis = np.cross(u, [1.0, 0, 0]) if abs(u[0]) < 0.9 else np.cross(u, [0, 1.0, 0])
    return q_from_axis_angle(axis, math.atan2(s, c))


def _unit(v: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------- phrasing
def describe_attitude(q: ArrayLike) -> str:
    """An attitude in the pilot's words, from where gravity falls in the body frame."""
    g = q_to_matrix(q).T @ np.array([0.0, 0.0, 1.0])  # down, in body axes
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, g[2]))))
    if tilt < 20:
        return "level"
    if tilt > 160:
        return "upside down"
    horiz = math.degrees(math.atan2(g[1], g[0]))  # which body side is lowest
    sides = [(0, "nose"), (90, "right side"), (180, "tail"), (-90, "left side"), (-180, "tail")]
    side = min(sides, key=lambda s: abs(horiz - s[0]))[1]
    if tilt > 120:
        return f"upside down, {side} down {round((180 - tilt) / 5) * 5:.0f}°"
    if 70 <= tilt <= 120:
        return {"nose": "nose straight down", "tail": "nose straight up"}.get(side, f"roll onto the {side}")
    if side == "tail":
        return f"nose up {round(tilt / 5) * 5:.0f}°"
    return f"{side} down {round(tilt / 5) * 5:.0f}°"


def _yaw_phrase(q_from: ArrayLike, q_to: ArrayLike) -> str:
    """Change of heading between two attitudes, when it is meaningful (not pointing vertically)."""
    g_to = q_to_matrix(q_to).T @ np.array([0.0, 0.0, 1.0])
    if abs(g_to[0]) > 0.85:  # nose (or tail) near vertical: heading undefined
        return ""
    d = math.degrees(q_to_euler(q_to)[2] - q_to_euler(q_from)[2])
    d = (d + 180) % 360 - 180
    if abs(d) < 30:
        return ""
    return f", yaw {'right' if d > 0 else 'left'} {round(abs(d) / 15) * 15:.0f}°"


# ---------------------------------------------------------------------------- advice
@dataclass(frozen=True)
class Advice:
    """What the pilot should do next.

    ``target_q``: attitude to reach (body → NED), None without an attitude stream;
    ``remaining_deg``: rotation still to go; ``progress`` 0..1 toward ``done``;
    ``target_direction``: unit field direction wanted in the body frame; ``fit_model`` and
    ``kept_parameters``: in yaw-and-tilt mode, the live fit's model and what it keeps from the
    current calibration ("auto" and nothing before the first fit).
    """

    target_q: NDArray[np.float64] | None
    instruction: str
    remaining_deg: float
    done: bool
    warnings: list[str] = field(default_factory=list)
    progress: float = 0.0
    target_direction: NDArray[np.float64] | None = None
    sections_lit: int = 0
    sections_needed: int = NUM_SECTIONS
    fit_model: str = "auto"
    kept_parameters: tuple[str, ...] = ()
    reasons_not_done: tuple[str, ...] = ()


def most_needed(advices: Sequence[Advice]) -> Advice:
    """Of several compasses' advice, the one to show: the least advanced not yet done."""
    if not advices:
        raise ValueError("no advice to choose from")
    pending = [a for a in advices if not a.done]
    return min(pending or advices, key=lambda a: a.progress)

_OTHER_AXES = ((1, 2), (0, 2), (0, 1))  # per axis, the other two
_EXTREMES = (("hi", "at_hi", 1.0), ("lo", "at_lo", -1.0))  # an axis's two extremes, and the sign above each

class Coach:
    """Coaches one compass. Feed it samples and attitudes (vehicle timestamps), then ``advise``.

    mode "full": every orientation is reachable; "tilt": yaw plus a tilt of at most
    ``max_tilt_deg`` from level (a vehicle that cannot be turned over). ``margin_sections``: lit
    sections asked for beyond the coverage the gate needs.
    ``frame_to_body``: rotation from the fitting frame to the body (default identity, as for
    ArduPilot; for a PX4 sensor mounted rotated, the matrix of its CAL_MAGn_ROT).
    """

    def __init__(
        self,
        mode: str = "full",
        *,
        heading_threshold_deg: float = 0.5,
        margin_sections: int = MARGIN_SECTIONS,
        min_half_fraction: float = 0.5,
        max_tilt_deg: float = 30.0,
        max_rate_deg_s: float = 180.0,
        still_timeout_s: float = 3.0,
        silence_timeout_s: float = 2.0,
        frame_to_body: ArrayLike | None = None,
    ):
        if mode not in ("full", "tilt"):
            raise ValueError(f"unknown coach mode {mode!r} (full or tilt)")
        if not 0 < max_tilt_deg < 90:
            raise ValueError(f"max_tilt_deg must be between 0 and 90°, not {max_tilt_deg!r}")
        self.mode = mode
        self.heading_threshold_deg = heading_threshold_deg
        self.margin_sections = margin_sections
        self.min_half_fraction = min_half_fraction
        self.max_tilt_deg = max_tilt_deg
        self.max_rate_deg_s = max_rate_deg_s
        self.still_timeout_s = still_timeout_s
        self.silence_timeout_s = silence_timeout_s
        # Rotation from the fitting frame (where samples and coverage live) to the body frame:
        # identity for ArduPilot (it fits in body axes); a PX4 external sensor's CAL_MAGn_ROT.
        self._R_fb = np.eye(3) if frame_to_body is None else np.asarray(frame_to_body, dtype=float).reshape(3, 3)
        self._residuals: deque[float] = deque(maxlen=4)
        self._last_fit_id: int | None = None
        self._last_sample_us: int | None = None
        self._last_dir: NDArray[np.float64] | None = None
        self._spacing_deg: deque[float] = deque(maxlen=25)
        self._sample_dt_s: deque[float] = deque(maxlen=25)
        self._last_att: tuple[int, NDArray[np.float64]] | None = None
        self._att_rate_deg_s = 0.0
        self._now_us: int | None = None
        self._bad_field_run = 0
        self._field_ratio = 1.0
        self._estimate: object = _START  # the coverage's estimate last seen, and the sections lit when it came
        self._estimate_lit: int | None = None
        self._saturated: set[str] = set()
        self._extreme: list[dict[str, object]] = [
            {"hi": -np.inf, "lo": np.inf, "at_hi": [], "at_lo": []} for _ in range(3)
        ]
        # Last time the vehicle was seen turning: an anchor moves on once it is 5° away.
        self._moved_us: int | None = None
        self._anchor_dir: NDArray[np.float64] | None = None
        self._anchor_q: NDArray[np.float64] | None = None
        self._need: tuple[bytes, CoverageNeed] | None = None
        self._refined_at_n = 0
        self._tilt_cand: tuple[bytes, NDArray[np.float64], NDArray[np.float64]] | None = None
        self._fine: tuple | None = None  # the need's attitude grid and its sections (_unlit_targets)

    def _to_fit(self, v_body: NDArray[np.float64]) -> NDArray[np.float64]:
        return v_body @ self._R_fb  # rows: R_fbᵀ v

    def _to_body(self, v_fit: NDArray[np.float64]) -> NDArray[np.float64]:
        return v_fit @ self._R_fb.T

    # -- streams -----------------------------------------------------------------------------
    def observe_sample(
        self,
        time_us: int,
        raw_ut: ArrayLike,
        coverage: CoverageMap,
        *,
        streamed_ut: ArrayLike | None = None,
    ) -> None:
        """Note one sample (raw, fitting frame; ``streamed_ut`` as sent, for the int16 limit)."""
        x = np.asarray(raw_ut, dtype=float).reshape(3)
        if not all(map(math.isfinite, x.tolist())):  # plain floats: this runs for every sample
            return
        if self._last_sample_us is not None and time_us > self._last_sample_us:
            self._sample_dt_s.append((time_us - self._last_sample_us) * 1e-6)
        self._last_sample_us = time_us
        self._now_us = max(self._now_us or 0, time_us)
        # the corrected field c = A (x − b) with the coverage's estimate, computed once: its direction
        # (CoverageMap.direction's arithmetic) for the turning checks, its length for the field check
        cal = coverage.calibration
        c = cal.correct(x) if cal is not None else x
        strength = math.sqrt(float(c @ c))
        d = c / strength if strength > 0 else np.zeros(3)
        if self._anchor_dir is None or float(d @ self._anchor_dir) < _COS_5DEG:
            self._anchor_dir, self._moved_us = d, time_us
        if self._last_dir is not None:
            self._spacing_deg.append(math.degrees(math.acos(max(-1.0, min(1.0, float(d @ self._last_dir))))))
        self._last_dir = d
        # The field strength is judged only once the estimate rests on a fair part of the sphere:
        # an early fit on a few sections is itself off by tens of per cent in places. What counts
        # is the sections lit when a fit's estimate arrived (what it was fitted on), not those lit
        # since; the estimate the map started with (the calibration in force) counts those seen.
        if cal is not self._estimate:
            self._estimate_lit = None if self._estimate is _START else coverage.n_lit
            self._estimate = cal
        if cal is not None and (coverage.n_lit if self._estimate_lit is None
                                else self._estimate_lit) >= _MIN_SECTIONS_FOR_FIELD_CHECK:
            self._field_ratio = strength / cal.field_strength
            self._bad_field_run = self._bad_field_run + 1 if abs(self._field_ratio - 1) > 0.15 else 0
        s = x if streamed_ut is None else np.asarray(streamed_ut, dtype=float).reshape(3)
        self._check_saturation(s.tolist(), coverage.radius_ut)

    def observe_attitude(self, time_us: int, q: ArrayLike) -> None:
        """Note one attitude (ATTITUDE_QUATERNION, body → NED) for the turn rate."""
        qa = _unit(q)
        if self._last_att is not None and time_us > self._last_att[0]:
            dt = (time_us - self._last_att[0]) * 1e-6
            rate = q_angle_deg(self._last_att[1], qa) / dt
            a = min(1.0, dt / 0.3)  # ~0.3 s smoothing
            self._att_rate_deg_s += a * (rate - self._att_rate_deg_s)
        self._last_att = (time_us, qa)
        if self._anchor_q is None or q_angle_deg(self._anchor_q, qa) > 5.0:
            self._anchor_q, self._moved_us = qa, time_us
        self._now_us = max(self._now_us or 0, time_us)

    def _check_saturation(self, values: list[float], radius_ut: float) -> None:
        """``values``: the reading as streamed (µT), plain floats: this runs for every sample."""
        for i, name in enumerate("XYZ"):
            v = values[i]
            if abs(v) >= INT16_LIMIT_UT - 0.1:
                self._saturated.add(f"{name} axis at the int16 limit ({v:.0f} µT): the sensor saturates")
            # Flat top: many samples at an axis extreme (within half a milligauss step) while the
            # other axes move a lot, impossible for a real peak (there the field lies along the
            # axis and the others are still); judged only once the axis has swung.
            ext = self._extreme[i]
            for key, at_key, sign in _EXTREMES:
                at = ext[at_key]
                if sign * (v - ext[key]) > _FLAT_TOL_UT:
                    ext[key] = v
                    at.clear()
                if abs(v - ext[key]) <= _FLAT_TOL_UT:
                    at.append([values[j] for j in _OTHER_AXES[i]])
                    swept = ext["hi"] - ext["lo"] > 1.2 * radius_ut
                    if swept and len(at) >= 8 and np.ptp(np.array(at), axis=0).max() > 0.3 * radius_ut:
                        self._saturated.add(f"{name} axis flat-topped at {ext[key]:.1f} µT: the sensor saturates")
                    del at[:-50]

    # -- warnings ----------------------------------------------------------------------------
    def warnings(self, now_us: int | None = None) -> list[str]:
        out: list[str] = []
        now = now_us if now_us is not None else self._now_us
        if self._last_sample_us is None:
            return out
        if now is not None and (now - self._last_sample_us) * 1e-6 > self.silence_timeout_s:
            out.append(f"Compass stopped sending: no sample for {(now - self._last_sample_us) * 1e-6:.0f} s")
        if self._att_rate_deg_s > self.max_rate_deg_s:
            out.append(f"Turning too fast ({self._att_rate_deg_s:.0f}°/s): slow down")
        elif len(self._spacing_deg) >= 10 and self._sample_dt_s:
            step = float(np.median(self._spacing_deg))
            rate_hz = 1.0 / max(1e-3, float(np.median(self._sample_dt_s)))
            if step > 12.0:  # twice the thinning angle: gaps between samples
                out.append(f"Turning too fast for a {rate_hz:.0f} Hz compass ({step:.0f}° per sample): slow down")
        if now is not None and self._moved_us is not None:
            idle = (now - self._moved_us) * 1e-6
            if idle > self.still_timeout_s:
                out.append(f"Not turning for {idle:.0f} s: keep the vehicle moving")
        if self._bad_field_run >= 3:
            out.append(
                f"Field strength {self._field_ratio * 100:.0f}% of expected: magnetic disturbance nearby,"
                " move away from metal and electronics"
            )
        out.extend(sorted(self._saturated))
        return out

    # -- reachability (tilt mode) ------------------------------------------------------------
    def _tilt_candidates(self, f: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Attitudes tilted at most ``max_tilt_deg`` (every 15° of heading; level, half and full
        tilt toward 8 sides) and the body field direction of each."""
        key = np.round(f, 3).tobytes()
        if self._tilt_cand is None or self._tilt_cand[0] != key:
            q = tilted_attitudes(self.max_tilt_deg, yaw_step_deg=15.0, n_tilts=3, n_azimuths=8)
            self._tilt_cand = (key, q, self._to_fit(body_field_directions(q, f)))
        return self._tilt_cand[1], self._tilt_cand[2]

    def coverage_need(self, field_ned_ut: ArrayLike | None = None) -> CoverageNeed:
        """The coverage this mode must reach — the same the gate judges by (all 80 sections in full
        mode; in tilt mode those reachable in the field ``field_ned_ut``, None: a default field)."""
        if self.mode == "full":
            return full_sphere()
        f = _unit(DEFAULT_FIELD_NED if field_ned_ut is None else field_ned_ut)
        key = np.round(f, 3).tobytes()
        if self._need is None or self._need[0] != key:
            self._need = (key, yaw_and_tilt(f, self.max_tilt_deg, frame_to_body=self._R_fb))
        return self._need[1]

    def _unlit_targets(self, need: CoverageNeed, mask: NDArray[np.bool_], f: NDArray[np.float64]
                       ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64]]:
        """Candidates inside the reachable sections not lit yet: in tilt mode the attitudes of the
        need's own grid (``tilted_attitudes``, the one ``yaw_and_tilt`` counts) whose field falls
        there, else the display cells of those sections."""
        dark = need.reachable & ~np.asarray(mask, dtype=bool)
        if self.mode == "tilt":
            key = (np.round(f, 3).tobytes(), self.max_tilt_deg)
            if self._fine is None or self._fine[0] != key:
                q = tilted_attitudes(self.max_tilt_deg)
                u = self._to_fit(body_field_directions(q, f))
                self._fine = (key, q, u, sections_of(u))
            _, q, u, sections = self._fine
            pick = (sections >= 0) & dark[np.maximum(sections, 0)]
            if pick.any():
                return q[pick], u[pick]
            return self._tilt_candidates(f)
        pick = dark[np.arange(len(DISPLAY_CENTRES)) // 4]
        return None, DISPLAY_CENTRES[pick] if pick.any() else DISPLAY_CENTRES

    def reachable_sections(self, field_ned_ut: ArrayLike | None = None) -> NDArray[np.bool_]:
        """80 bools: sections the mode can reach (all in full mode)."""
        return self.coverage_need(field_ned_ut).reachable

    # -- the decision ------------------------------------------------------------------------
    def _completion(
        self,
        mask: NDArray[np.bool_],
        fit_result: FitResult | None,
        needed: int,
        lit: int,
        saturated: bool,
        reachable: NDArray[np.bool_] | None = None,
    ) -> tuple[bool, float, tuple[str, ...]]:
        """(done, progress 0..1, reasons not done). ``saturated``: nothing reachable is left empty
        at the thinning spacing. The sections needed are asked for even then: the gate counts
        sections, and a sliver of a reachable section at the tilt limit can lie farther than
        the spacing from every sample the pilot brought (issue 19: "covered", then refused for
        16 of 22 sections); the advice then aims at those sections (:meth:`_unlit_targets`)."""
        reasons: list[str] = []
        if lit < needed:
            reasons.append(f"{needed - lit} more sections to cover")
        if self.mode == "full" and not saturated:
            # each half of what can be reached (PX4's six sides reach only part of each half)
            for name, whole_half in _HALVES:
                half = whole_half if reachable is None else whole_half & reachable
                if np.count_nonzero(mask & half) < self.min_half_fraction * np.count_nonzero(half):
                    reasons.append(f"the {name} half of the sphere is thin")
        herr = None if fit_result is None else fit_result.heading_error_deg
        if fit_result is not None and id(fit_result) != self._last_fit_id:
            self._last_fit_id = id(fit_result)
            self._residuals.append(float(fit_result.residual_rms))
        if herr is None or not math.isfinite(herr):
            reasons.append("no fit yet")
        elif herr > self.heading_threshold_deg:
            reasons.append(f"heading uncertainty {herr:.2f}° > {self.heading_threshold_deg:.2f}°")
        steady = len(self._residuals) >= 3 and (
            max(self._residuals) - min(self._residuals) <= 0.15 * max(self._residuals) + 0.05
        )
        if not steady:
            reasons.append("residual not steady yet")
        p_cov = min(1.0, lit / max(1, needed))
        p_head = 0.0
        if herr is not None and math.isfinite(herr):
            p_head = min(1.0, self.heading_threshold_deg / max(herr, 1e-9))
        progress = 0.6 * p_cov + 0.3 * p_head + 0.1 * steady
        return not reasons, progress, tuple(reasons)

    def advise(
        self,
        coverage: CoverageMap,
        fit_result: FitResult | None = None,
        attitude_q: ArrayLike | None = None,
        field_ned_ut: ArrayLike | None = None,
        *,
        now_us: int | None = None,
        need: CoverageNeed | None = None,
    ) -> Advice:
        """The next target and instruction for this compass (pure given the observed streams).
        ``need``: the coverage the session's gate will judge by (``CalibrationSession.coverage_need``:
        PX4's six sides with ``--onboard``), so that "done" is never said while the gate would
        refuse for coverage; None: this mode's own (:meth:`coverage_need`)."""
        f = _unit(DEFAULT_FIELD_NED if field_ned_ut is None else field_ned_ut)
        q_now = None if attitude_q is None else _unit(attitude_q)
        mask = coverage.mask
        need = self.coverage_need(field_ned_ut) if need is None else need
        needed = need.n_coached(self.margin_sections)
        lit = need.n_lit(mask)
        # Candidate targets: body-field directions (and, in tilt mode, the attitudes giving them).
        if self.mode == "tilt":
            cand_q, cand = self._tilt_candidates(f)
        else:
            cand_q, cand = None, DISPLAY_CENTRES
        empt = _emptiness(cand, coverage.directions())
        saturated = coverage.n_kept > 0 and math.degrees(empt.max()) <= 2 * coverage.min_angle_deg
        done, progress, reasons = self._completion(mask, fit_result, needed, lit, saturated, need.reachable)
        if saturated and lit < needed:  # aim at the reachable sections still dark
            cand_q, cand = self._unlit_targets(need, mask, f)
            empt = _emptiness(cand, coverage.directions())
        # Everything reachable is covered at this spacing but the fit is still too uncertain (a
        # noisy sensor): thin more finely so that turning on adds samples (again only once the
        # finer spacing has filled up: half as many samples more).
        if (
            saturated
            and not done
            and all(r.startswith(("heading", "residual")) for r in reasons)
            and coverage.n_kept >= 1.5 * self._refined_at_n
            and coverage.refine()
        ):
            self._refined_at_n = coverage.n_kept
        if self._refined_at_n:
            reasons = (*reasons, f"noisy sensor: collecting more samples ({coverage.min_angle_deg:.1f}° apart)")
        tilt_fit = fit_result if self.mode == "tilt" else None
        common = dict(
            warnings=self.warnings(now_us),
            progress=1.0 if done else progress,
            sections_lit=lit,
            sections_needed=needed,
            fit_model="auto" if tilt_fit is None else tilt_fit.model,
            kept_parameters=() if tilt_fit is None else tuple(tilt_fit.kept_parameters),
            reasons_not_done=reasons,
        )
        if done:
            return Advice(q_now, "Done: hold still", 0.0, True, **common)
        if cand_q is not None:
            return self._advise_tilt(cand_q, cand, empt, q_now, f, mask, common)
        return self._toward(coverage, cand, empt, q_now, f, mask, common)

    def advise_onboard(
        self,
        coverage: CoverageMap,
        onboard_mask: ArrayLike,
        attitude_q: ArrayLike | None = None,
        field_ned_ut: ArrayLike | None = None,
        *,
        progress: float = 0.0,
        done: bool = False,
        now_us: int | None = None,
    ) -> Advice:
        """Advice toward the sections another calibrator still lacks: ``onboard_mask`` (80 bools)
        is the autopilot's MAG_CAL_PROGRESS completion mask, the same geodesic grid in the same
        frame (ArduPilot: body, M·(s + o), ``ardupilot.md`` §1.9). The target is the nearest
        display cell of a section it has not lit; with every section lit (ArduPilot finishes on
        300 spaced samples, not on the mask) the emptiest place of our own samples. ``progress``
        and ``done`` are the autopilot's (completion_pct / 100, a result reported)."""
        f = _unit(DEFAULT_FIELD_NED if field_ned_ut is None else field_ned_ut)
        q_now = None if attitude_q is None else _unit(attitude_q)
        mask = np.asarray(onboard_mask, dtype=bool).reshape(NUM_SECTIONS)
        empt = _emptiness(DISPLAY_CENTRES, coverage.directions())
        if not mask.all():  # every cell of a section the autopilot lacks comes before any other
            empt = np.where(mask[np.arange(len(DISPLAY_CENTRES)) // 4], 0.0, empt + math.pi)
        lit = int(np.count_nonzero(mask))
        common = dict(warnings=self.warnings(now_us), progress=1.0 if done else float(progress), sections_lit=lit,
                      sections_needed=NUM_SECTIONS,
                      reasons_not_done=() if done else (f"the autopilot's calibrator is at {progress * 100:.0f}%",))
        if done:
            return Advice(q_now, "Done: hold still", 0.0, True, **common)
        return self._toward(coverage, DISPLAY_CENTRES, empt, q_now, f, mask, common)

    def _toward(self, coverage, cand, empt, q_now, f, mask, common) -> Advice:
        """Full mode: the advice toward the chosen candidate direction (``_choose`` on ``empt``)."""
        # Current body-frame field direction: from the samples once a fit exists (consistent with
        # the map), else from the attitude and the expected field.
        if coverage.calibration is not None and self._last_dir is not None:
            b = self._last_dir
        elif q_now is not None:
            b = self._to_fit(q_to_matrix(q_now).T @ f)
        else:
            b = self._last_dir
        if b is None:
            u = cand[int(np.argmax(empt))]
            return Advice(
                None, "Turn the vehicle slowly in every direction", 180.0, False, target_direction=u, **common
            )
        u = cand[_choose(empt, np.degrees(np.arccos(np.clip(cand @ b, -1, 1))))]
        dq = _rotation_between(self._to_body(u), self._to_body(b))
        remaining = q_angle_deg(dq, [1, 0, 0, 0])
        if q_now is None:
            # No attitude: assume the field is mostly vertical, so direction u should face down
            # (north of the magnetic equator) or up.
            g = self._to_body(u) if f[2] >= 0 else -self._to_body(u)
            q_like = _rotation_between(g, np.array([0.0, 0, 1]))
            instr = f"{_capital(describe_attitude(q_like))} (approximate: no attitude stream)"
            return Advice(None, instr, remaining, False, target_direction=u, **common)
        q_t = q_mul(q_now, dq)
        instr = self._phrase(q_now, q_t, remaining, f, mask)
        return Advice(q_t, instr, remaining, False, target_direction=u, **common)

    def _advise_tilt(self, qs, us, empt, q_now, f, mask, common) -> Advice:
        if q_now is None:
            i = int(np.argmax(empt))
            instr = f"{_capital(describe_attitude(qs[i]))}, then yaw slowly through a full turn"
            return Advice(None, instr, 180.0, False, target_direction=us[i], **common)
        travel = np.degrees(2 * np.arccos(np.clip(np.abs(qs @ q_now), 0, 1)))
        i = _choose(empt, travel)
        instr = self._phrase(q_now, qs[i], float(travel[i]), f, mask)
        return Advice(qs[i], instr, float(travel[i]), False, target_direction=us[i], **common)

    def _phrase(self, q_now, q_t, remaining, f, mask) -> str:
        if remaining < 10:
            return "Hold it like this, turning slowly"
        text = _capital(describe_attitude(q_t)) + _yaw_phrase(q_now, q_t)
        # If a slow yaw at that tilt sweeps through several empty sections, say so. A yaw ψ about
        # the vertical first: the body sees R(q_z(ψ) ⊗ q_t)ᵀ f = R_tᵀ R_z(ψ)ᵀ f (rows: v @ R_t).
        c, s = _YAW_COS, _YAW_SIN
        turned = np.stack([c * f[0] + s * f[1], c * f[1] - s * f[0], np.full_like(c, f[2])], axis=1)
        swept = set(sections_of(self._to_fit(turned @ q_to_matrix(q_t))).tolist())
        if sum(not mask[s] for s in swept if s >= 0) >= 4:
            text += ", then yaw slowly"
        return f"{text} ({remaining:.0f}° to go)"


_YAW_STEPS = np.radians(np.arange(0, 360, 15))
_YAW_COS, _YAW_SIN = np.cos(_YAW_STEPS), np.sin(_YAW_STEPS)


def _capital(s: str) -> str:
    return s[:1].upper() + s[1:]


def _choose(emptiness: NDArray[np.float64], travel_deg: NDArray[np.float64]) -> int:
    """Index of the target: among candidates within 20 % of the emptiest, the nearest one at least
    15° away (so that reaching it means turning), else the nearest."""
    ok = emptiness >= 0.8 * emptiness.max()
    far = ok & (travel_deg >= 15)
    pool = np.flatnonzero(far if far.any() else ok)
    return int(pool[np.argmin(travel_deg[pool])])


def _emptiness(candidates: NDArray[np.float64], dirs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle (rad) from each candidate direction to the nearest kept direction (π if none)."""
    if len(dirs) == 0:
        return np.full(len(candidates), math.pi)
    return np.arccos(np.clip((candidates @ dirs.T).max(axis=1), -1, 1))


#: flight mode: a heading sector (of 12) counts as flown with this many samples in it
_FLIGHT_SECTOR_SAMPLES = 5
#: a bank counts when the roll passes this, each way
_FLIGHT_BANK_DEG = 5.0


def flight_missing(yaw_rad: ArrayLike, roll_rad: ArrayLike, motor_determined: bool,
                   motor_kind: str | None = "current") -> list[str]:
    """Flight mode: what the flight still lacks, in the pilot's words (empty when nothing).

    A full circle: every 30° heading sector flown (the horizontal offsets and the soft iron
    need every heading). Banks both ways: roll past ±5° (the vertical offset and scale need
    tilt both ways). A climb at high throttle: the motor term needs the current (or throttle)
    to change, which the fit says it did not (``motor_determined`` False).
    """
    yaw = np.mod(np.asarray(yaw_rad, dtype=float), 2 * np.pi)
    roll = np.degrees(np.asarray(roll_rad, dtype=float))
    out = []
    sectors = np.bincount((yaw / (np.pi / 6)).astype(int) % 12, minlength=12)
    empty = int(np.sum(sectors < _FLIGHT_SECTOR_SAMPLES))
    if empty:
        out.append(f"fly a full circle ({empty} of 12 heading sectors not flown)")
    if not (np.sum(roll > _FLIGHT_BANK_DEG) >= _FLIGHT_SECTOR_SAMPLES
            and np.sum(roll < -_FLIGHT_BANK_DEG) >= _FLIGHT_SECTOR_SAMPLES):
        out.append(f"bank both ways (roll past ±{_FLIGHT_BANK_DEG:.0f}°, a circle each way)")
    if not motor_determined and motor_kind is not None:
        out.append("climb at high throttle, then descend: the motor term needs the "
                   f"{motor_kind} to change")
    return out

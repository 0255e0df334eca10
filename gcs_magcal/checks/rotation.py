"""Mount rotation check: which of the firmware's rotations makes the corrected field point the
way the attitude and the IGRF field say it must.

An ellipsoid fit only sees the magnitude |A (raw − b)|, so it is blind to how the sensor is
mounted; the attitude is not. Let ``c_i`` be the corrected field of sample i (after our fit) in
the fitting frame, ``T`` the rotation that took the sensor's axes into that frame (ArduPilot:
the COMPASS_ORIENTn in force; PX4: none, the fit is in the sensor frame), ``Q_i`` the attitude
(body → NED) paired with the sample, ``f`` the IGRF field (NED) and ``R`` a candidate mount
rotation (sensor → body). The candidate predicts the body field ``R T⁻¹ c_i``, so

* inclination residual (needs only roll and pitch, which the accelerometers reference):
  ``δ_i(R) = asin(g_i · R T⁻¹ c_i / |R T⁻¹ c_i|) − I``, with ``g_i = Q_iᵀ (0, 0, 1)`` the
  down direction in body axes and ``I`` the IGRF inclination;
* with a heading reference (attitudes ``H_i`` whose yaw does not come from this compass: GPS
  yaw, another compass through :func:`triad_attitudes`, the simulator's truth), the full residual
  ``δ_i(R) = ∠(H_i R T⁻¹ c_i, f)``, which also sees the declination.

Each candidate's score is the RMS of ``δ_i`` (degrees) over its 90 % smallest (a burst of
disturbed samples cannot decide; a wrong rotation is wrong on every sample). Decision (one rule):

* σ is the robust spread (1.4826 · MAD) of the best candidate's residuals; the candidates
  *fitting* are those with ``RMS² ≤ RMS_best² + (k σ)²``, k = 3, with σ floored at
  ``min_sigma_deg`` (attitude error of a real AHRS, ~0.5°). A wrong rotation by ≥ 7° (the
  smallest step in the enum, ArduPilot's PITCH_7) leaves a systematic residual of that size
  on a tumble, well above 3σ of noise.
* ``no_fit``: even the best RMS exceeds ``max_rms_deg`` (5°; the residual of a correct
  rotation is attitude error plus field noise, ~1°) — disturbance, a bad AHRS or a custom
  mounting: refuse, never pick one.
* ``confirmed``: the in-force rotation is the only one fitting (duplicates of it aside).
* ``ambiguous``: several fit (roll/pitch-only data from a level-ish vehicle cannot tell
  rotations that differ by a yaw about the vertical; a heading reference would): keep the
  in-force one if it is among them, else refuse with the set.
* ``found``: exactly one rotation fits and it is not the one in force.

A rotation change R_old → R_new of an ArduPilot compass re-expresses the calibration in the
new body frame (:func:`reexpress`): with ``P = R_new R_old⁻¹``, raw'_body = P raw_body, and
``A (raw − b) = P⁻¹ A' (P raw − P b)`` gives ``b' = P b``, ``A' = P A Pᵀ`` (P orthogonal).
PX4 applies CAL_MAGn_ROT after its offsets and scales, so its calibration stays as it is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.attitude import q_to_matrices
from gcs_magcal.calibration import Calibration
from gcs_magcal.firmware.rotations import Rotation, candidates, canonical, same_rotation
from gcs_magcal.numbers import fmt

K_SIGMA = 3.0
MAX_RMS_DEG = 5.0
MIN_SIGMA_DEG = 0.5
MIN_SAMPLES = 30
MAX_ATTITUDE_GAP_US = 100_000
TRIM_FRACTION = 0.1  # the largest 10 % of residuals are left out of each score (trimmed_rms)
MAX_LAG_US = 300_000  # the widest timestamp skew between the magnetometer and attitude streams searched
MAX_MAGNITUDE_ERROR = 0.05  # |corrected| off the fitted sphere by more: the fit's outliers (a disturbance)
_ADVANCE_STEPS = 8  # attitudes stepped over between two lags before a fresh search (≥ 1 at 50 Hz and 20 ms)
_BOUND_MARGIN_DEG = 1e-4  # rounding allowance of the lag search's bound (asin near ±1 loses ~1e-6°)


@dataclass(frozen=True)
class CandidateScore:
    rotation: Rotation
    rms_deg: float
    mean_deg: float


@dataclass
class RotationCheck:
    """The outcome for one compass (see the module docstring for the rule)."""

    status: str  # confirmed | found | ambiguous | no_fit | not_checked
    in_force: Rotation | None
    found: Rotation | None = None  # the one rotation that fits (None: none or several)
    fitting: list[Rotation] = field(default_factory=list)
    scores: list[CandidateScore] = field(default_factory=list)  # best first
    sigma_deg: float | None = None
    threshold_rms_deg: float | None = None
    samples: int = 0
    stale_attitude: int = 0  # samples without an attitude within the freshness bound
    off_sphere: int = 0  # samples left out because |corrected| is off the fitted sphere (disturbed)
    attitude_lag_ms: float = 0.0  # samples paired with the attitude this much later (check_rotation_timed)
    heading_reference: bool = False
    heading_source: str = ""  # what the heading reference was ("compass 1", "the attitude"), if any
    reason: str = ""

    @property
    def checked(self) -> bool:
        return self.status != "not_checked"

    @property
    def changes(self) -> bool:
        """The check found a different rotation (a change to write, or a mismatch to report)."""
        return self.status == "found"

    @property
    def contradicts_in_force(self) -> bool:
        """The attitude says the rotation in force is wrong (found another, ambiguous without it, or none fits)."""
        if self.status in ("found", "no_fit"):
            return True
        return self.status == "ambiguous" and not any(same_rotation(r, self.in_force) for r in self.fitting
                                                      if self.in_force is not None)

    def allows(self, rotation: Rotation) -> bool:
        """Whether writing ``rotation`` is consistent with what the check saw."""
        if not self.checked:
            return True
        return any(same_rotation(rotation, r) for r in self.fitting) and self.status != "no_fit"

    def best_rms_deg(self) -> float | None:
        return self.scores[0].rms_deg if self.scores else None

    def score_of(self, rotation: Rotation) -> float | None:
        for s in self.scores:
            if same_rotation(s.rotation, rotation):
                return s.rms_deg
        return None


def not_checked(in_force: Rotation | None, reason: str, *, stale: int = 0, samples: int = 0) -> RotationCheck:
    return RotationCheck("not_checked", in_force, reason=reason, stale_attitude=stale, samples=samples)


def pair_attitudes(sample_time_us: ArrayLike, attitude_time_us: ArrayLike, attitude_q: ArrayLike,
                   max_gap_us: int = MAX_ATTITUDE_GAP_US, *,
                   time_ordered: bool = False) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Attitude at each sample time: interpolated (normalised lerp, the short way) between the
    two attitudes around it when both are within ``max_gap_us``, else the nearest one within
    it; ``ok`` is False where none is (a stale attitude). ``time_ordered``: the attitudes are
    already in time order (a caller pairing many times with one long stream sorts it once)."""
    t = np.asarray(sample_time_us, dtype=float).reshape(-1)
    ta = np.asarray(attitude_time_us, dtype=float).reshape(-1)
    qa = np.asarray(attitude_q, dtype=float).reshape(-1, 4)
    if len(ta) == 0 or len(t) == 0:
        return np.zeros((len(t), 4)), np.zeros(len(t), dtype=bool)
    if not time_ordered:
        order = np.argsort(ta, kind="stable")
        ta, qa = ta[order], qa[order]
    return _pair_at(t, ta, qa, np.searchsorted(ta, t), max_gap_us)


def _pair_at(t: NDArray[np.float64], ta: NDArray[np.float64], qa: NDArray[np.float64], insert: NDArray[np.int64],
             max_gap_us: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """:func:`pair_attitudes` given ``insert`` = ``searchsorted(ta, t)`` (attitudes in time order)."""
    hi = np.clip(insert, 1, max(1, len(ta) - 1))
    lo = hi - 1
    if len(ta) == 1:
        lo = hi = np.zeros(len(t), dtype=int)
    t_lo, t_hi, q_lo, q_hi = ta[lo], ta[hi], qa[lo], qa[hi]
    d_lo, d_hi = np.abs(t - t_lo), np.abs(t_hi - t)
    rising = t_hi > t_lo
    both = (d_lo <= max_gap_us) & (d_hi <= max_gap_us) & rising & (t >= t_lo) & (t <= t_hi)
    frac = np.clip((t - t_lo) / np.where(rising, t_hi - t_lo, 1.0), 0.0, 1.0)[:, None]
    q_interp = (1 - frac) * q_lo + frac * (q_hi * np.sign(np.sum(q_lo * q_hi, axis=1, keepdims=True) + 1e-300))
    q = np.where(both[:, None], q_interp, np.where((d_lo <= d_hi)[:, None], q_lo, q_hi))
    ok = both | (np.minimum(d_lo, d_hi) <= max_gap_us)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.where(norm > 0, norm, 1.0), q)
    return q, ok


def _advance(ta: NDArray[np.float64], insert: NDArray[np.int64], t: NDArray[np.float64],
             steps: int = _ADVANCE_STEPS) -> NDArray[np.int64]:
    """``searchsorted(ta, t)`` from insertion points ``insert`` of earlier times (≤ the answer):
    up to ``steps`` steps forward each, where a fresh binary search into a long log misses the
    cache; a search for those still behind."""
    last = len(ta) - 1
    for _ in range(steps):
        move = (insert <= last) & (ta[np.minimum(insert, last)] < t)
        if not move.any():
            return insert
        insert = insert + move
    behind = np.flatnonzero((insert <= last) & (ta[np.minimum(insert, last)] < t))
    insert = insert.copy()
    insert[behind] = np.searchsorted(ta, t[behind])  # a burst of attitudes between two lags
    return insert


def _as_matrices(attitude: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(attitude, dtype=float)
    return a.reshape(-1, 3, 3) if a.ndim == 3 else q_to_matrices(a.reshape(-1, 4))


def triad_attitudes(down_body: ArrayLike, field_body_ut: ArrayLike,
                    field_ned_ut: ArrayLike) -> NDArray[np.float64]:
    """Full attitudes (N, 3, 3, body → NED) from gravity and another compass (TRIAD): the
    down direction in body axes (from the AHRS's roll and pitch) and the field another compass
    measures in body axes, matched to (0, 0, 1) and the IGRF field. That compass's heading
    becomes the reference: ``H = [w₁ w₂ w₃] [v₁ v₂ v₃]ᵀ`` with v₁ = down, v₂ = v₁ × m / |…|,
    v₃ = v₁ × v₂ (w the same in NED)."""
    v1 = np.asarray(down_body, dtype=float).reshape(-1, 3)
    v1 = v1 / np.linalg.norm(v1, axis=1, keepdims=True)
    v2 = np.cross(v1, np.asarray(field_body_ut, dtype=float).reshape(-1, 3))
    v2 /= np.linalg.norm(v2, axis=1, keepdims=True)
    body = np.stack([v1, v2, np.cross(v1, v2)], axis=2)  # columns v1 v2 v3
    w1 = np.array([0.0, 0.0, 1.0])
    w2 = np.cross(w1, np.asarray(field_ned_ut, dtype=float))
    w2 /= np.linalg.norm(w2)
    earth = np.stack([w1, w2, np.cross(w1, w2)], axis=1)
    return np.einsum("ij,nkj->nik", earth, body)


def residuals_deg(corrected_ut: ArrayLike, q_wxyz: ArrayLike, field_ned_ut: ArrayLike,
                  rotations: Sequence[NDArray[np.float64]], frame_rotation: ArrayLike | None = None,
                  heading_attitude: ArrayLike | None = None) -> NDArray[np.float64]:
    """δ_i(R) of the module docstring for every candidate: array (K, N), degrees."""
    body = _body_rows(corrected_ut, rotations, frame_rotation)
    f = np.asarray(field_ned_ut, dtype=float).reshape(3)
    if heading_attitude is not None:
        h = _as_matrices(heading_attitude)
        earth = np.einsum("nij,kjn->kni", h, body)
        cosang = np.clip(earth @ (f / np.linalg.norm(f)), -1.0, 1.0)
        return np.degrees(np.arccos(cosang))
    return _dip_residuals_deg(body, _down_body(q_wxyz), f)


def _body_rows(corrected_ut: ArrayLike, rotations: Sequence[NDArray[np.float64]],
               frame_rotation: ArrayLike | None) -> NDArray[np.float64]:
    """The unit body-frame field ``R T⁻¹ c_i / |…|`` each candidate predicts, on component rows
    (K, 3, N): one (3, 3) × (3, N) product per candidate, and the dot products below run on
    unit strides."""
    c = np.asarray(corrected_ut, dtype=float).reshape(-1, 3)
    t = np.eye(3) if frame_rotation is None else np.asarray(frame_rotation, dtype=float)
    sensor = np.linalg.inv(t) @ c.T  # T⁻¹ c_i
    body = np.asarray(rotations, dtype=float).reshape(-1, 3, 3) @ sensor
    body /= np.sqrt(body[:, 0] ** 2 + body[:, 1] ** 2 + body[:, 2] ** 2)[:, None, :]
    return body


def _down_body(q_wxyz: ArrayLike) -> NDArray[np.float64]:
    """Qᵢᵀ ẑ, the down direction in body axes (the last row of :func:`q_to_matrices`), (N, 3)."""
    q = np.asarray(q_wxyz, dtype=float).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)


def _dip_residuals_deg(body_rows: NDArray[np.float64], down_body: NDArray[np.float64],
                       field_ned_ut: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each candidate's dip of the field below the horizontal minus IGRF's inclination, (K, N);
    ``body_rows`` the candidates' unit body-frame fields as (K, 3, N)."""
    f = field_ned_ut
    d = down_body
    sin_dip = body_rows[:, 0] * d[:, 0] + body_rows[:, 1] * d[:, 1] + body_rows[:, 2] * d[:, 2]
    dip = np.degrees(np.arcsin(np.clip(sin_dip, -1.0, 1.0, out=sin_dip)))
    inclination = np.degrees(np.arctan2(f[2], np.hypot(f[0], f[1])))
    return dip - inclination


def check_rotation(corrected_ut: ArrayLike, q_wxyz: ArrayLike, field_ned_ut: ArrayLike, *,
                   firmware: str, in_force: Rotation | None, frame_rotation: ArrayLike | None = None,
                   heading_attitude: ArrayLike | None = None, stale_attitude: int = 0,
                   field_strength_ut: float | None = None, k_sigma: float = K_SIGMA, max_rms_deg: float = MAX_RMS_DEG,
                   min_sigma_deg: float = MIN_SIGMA_DEG) -> RotationCheck:
    """Score every rotation of ``firmware``'s enum on samples in body or sensor frame (see the
    module docstring): ``corrected_ut`` (N, 3) after the fit, in the frame ``frame_rotation``
    (sensor → that frame; None = the in-force rotation's, i.e. the body frame, or the sensor
    frame when nothing is in force), ``q_wxyz`` (N, 4) the attitude per sample, ``field_ned_ut``
    IGRF at the vehicle, ``heading_attitude`` an independent full attitude per sample, if any
    (quaternions (N, 4) or body → NED matrices (N, 3, 3)).
    With ``field_strength_ut`` (the fit's H), samples whose |corrected| is more than 5 % off it
    are left out first: a disturbance the fit treated as outliers must not decide the mount.

    Works alike for tumbles and flights (the caller pairs samples and attitudes).
    """
    c = np.asarray(corrected_ut, dtype=float).reshape(-1, 3)
    q = np.asarray(q_wxyz, dtype=float).reshape(-1, 4)
    off_sphere = 0
    if field_strength_ut:
        on = np.abs(np.linalg.norm(c, axis=1) / field_strength_ut - 1.0) <= MAX_MAGNITUDE_ERROR
        off_sphere = int(np.count_nonzero(~on))
        c, q = c[on], q[on]
        if heading_attitude is not None:
            heading_attitude = _as_matrices(heading_attitude)[on]
    if in_force is not None and in_force.matrix is None:
        return not_checked(in_force, in_force.reason or "the rotation in force is not a fixed one",
                           stale=stale_attitude, samples=len(c))
    if len(c) < MIN_SAMPLES:
        return not_checked(in_force, f"only {len(c)} samples with a fresh attitude (at least {MIN_SAMPLES} needed)",
                           stale=stale_attitude, samples=len(c))
    if frame_rotation is None:
        frame_rotation = np.eye(3) if in_force is None else in_force.matrix
    cands = candidates(firmware)
    res = residuals_deg(c, q, field_ned_ut, [r.matrix for r in cands], frame_rotation, heading_attitude)
    rms = trimmed_rms(res)
    order = np.argsort(rms, kind="stable")
    scores = [CandidateScore(cands[i], float(rms[i]), float(np.mean(res[i]))) for i in order]
    best = order[0]
    spread = 1.4826 * float(np.median(np.abs(res[best] - np.median(res[best]))))
    sigma = max(spread, min_sigma_deg)
    threshold = float(np.sqrt(rms[best] ** 2 + (k_sigma * sigma) ** 2))
    fitting = [cands[i] for i in order if rms[i] <= threshold]
    out = RotationCheck("confirmed", in_force, fitting=fitting, scores=scores, sigma_deg=sigma,
                        threshold_rms_deg=threshold, samples=len(c), stale_attitude=stale_attitude,
                        off_sphere=off_sphere, heading_reference=heading_attitude is not None)
    what = "field direction" if heading_attitude is not None else "inclination"
    if rms[best] > max_rms_deg:
        out.status, out.fitting = "no_fit", []
        out.reason = (f"no rotation makes the field's {what} agree with the attitude and IGRF (best "
                      f"{cands[best].describe()}: {fmt(rms[best], 1)}° RMS, more than {max_rms_deg:g}°): a magnetic "
                      f"disturbance, a bad attitude, or a mounting the enum does not have")
        return out
    in_set = in_force is not None and any(same_rotation(r, in_force) for r in fitting)
    if len(fitting) == 1:
        found = canonical(fitting[0])
        if in_set:
            out.reason = f"the rotation in force {in_force.describe()} fits ({fmt(rms[best], 1)}° RMS {what} residual)"
            return out
        out.status, out.found = "found", found
        in_force_rms = out.score_of(in_force) if in_force is not None else None
        out.reason = (f"the field's {what} fits rotation {found.describe()} ({fmt(rms[best], 1)}° RMS)"
                      + (f", not {in_force.describe()} in force ({fmt(in_force_rms, 1)}° RMS)"
                         if in_force_rms is not None else ""))
        return out
    out.status = "ambiguous"
    names = ", ".join(r.describe() for r in fitting[:6]) + (" …" if len(fitting) > 6 else "")
    if in_set:
        out.reason = (f"{len(fitting)} rotations fit the {what} equally ({names}); the one in force is among "
                      f"them and is kept (a heading reference would tell them apart)")
    else:
        out.reason = (f"the rotation in force {in_force.describe() if in_force else '(none)'} does not fit, and "
                      f"{len(fitting)} rotations fit the {what} equally ({names}): tilt the vehicle more, or "
                      f"give a heading reference")
    return out


def trimmed_rms(residuals: ArrayLike, trim: float = TRIM_FRACTION) -> NDArray[np.float64]:
    """RMS per row over the ``1 − trim`` smallest |residuals|: a burst of disturbed samples (a
    tool near the compass for a few seconds) cannot decide the mount, while a wrong rotation,
    whose residual is systematic over the whole session, keeps its size."""
    r = np.abs(np.asarray(residuals, dtype=float))
    n = max(1, round(r.shape[-1] * (1.0 - trim)))
    if n < r.shape[-1]:  # the n smallest, in any order: a partition, not a sort
        r = np.partition(r, n - 1, axis=-1)
    return np.sqrt(np.mean(r[..., :n] ** 2, axis=-1))


def check_rotation_timed(sample_time_us: ArrayLike, corrected_ut: ArrayLike, attitude_time_us: ArrayLike,
                         attitude_q: ArrayLike, field_ned_ut: ArrayLike, *, max_lag_us: int = MAX_LAG_US,
                         step_us: int = 20_000, pairings: dict | None = None, **kw: Any) -> RotationCheck:
    """:func:`check_rotation` on samples and an attitude stream with their own timestamps.

    The two streams' clocks may be skewed (ArduPilot SITL's RAW_IMU trails ATTITUDE by 50–100
    ms: 6° at 60°/s, more than the tolerance), so each sample at time t is paired with the
    attitude at t + τ, τ in ±``max_lag_us``, and τ is the one giving the smallest score of any
    candidate: a free time shift cannot make a wrong mount fit a tumble, whose residual is
    systematic, but it removes the skew from the right one. Samples with no attitude within
    100 ms of t + τ are counted as stale. ``pairings``: a dict shared by calls with the same
    attitude stream, where the lag search keeps its pairings: compasses sampled at the same
    instants (ArduPilot's SCALED_IMU2 and 3) are paired once.
    """
    t = np.asarray(sample_time_us, dtype=float).reshape(-1)
    c = np.asarray(corrected_ut, dtype=float).reshape(-1, 3)
    ta, qa = np.asarray(attitude_time_us, dtype=float).reshape(-1), np.asarray(attitude_q, dtype=float).reshape(-1, 4)
    if np.any(ta[1:] < ta[:-1]):  # once, not for every lag tried (a session's log is in order already)
        order = np.argsort(ta, kind="stable")
        ta, qa = ta[order], qa[order]
    firmware, in_force = kw["firmware"], kw.get("in_force")
    frame = kw.get("frame_rotation")
    if frame is None:
        frame = np.eye(3) if in_force is None or in_force.matrix is None else in_force.matrix
    best_lag = 0
    if in_force is None or in_force.matrix is not None:
        body = _body_rows(c, [r.matrix for r in candidates(firmware)], frame)  # every lag's
        best_lag = _best_lag(t, body, ta, qa, np.asarray(field_ned_ut, dtype=float).reshape(3),
                             np.arange(-max_lag_us, max_lag_us + 1, step_us), pairings)
    q, ok = pair_attitudes(t + best_lag, ta, qa, time_ordered=True)
    if kw.get("heading_attitude") is not None:
        kw["heading_attitude"] = _as_matrices(kw["heading_attitude"])[ok]
    check = check_rotation(c[ok], q[ok], field_ned_ut, stale_attitude=int(np.count_nonzero(~ok)), **kw)
    check.attitude_lag_ms = best_lag / 1000.0
    return check


def _best_lag(t: NDArray[np.float64], body: NDArray[np.float64], ta: NDArray[np.float64], qa: NDArray[np.float64],
              field_ned_ut: NDArray[np.float64], lags: NDArray[np.int64], pairings: dict | None = None) -> int:
    """The lag τ (µs, one of ``lags``, ascending) whose pairing gives the smallest score of any
    candidate (``body`` their unit fields, (K, 3, N)); a tie (within 1e-9°) goes to the smaller |τ|.

    Exhaustive over lags, pruned over candidates. Shifting the attitude turns each sample's down
    direction by some angle a_i, which changes every candidate's dip residual by at most a_i
    (both are angles to the same unit vector). With S_j the sum of a candidate's j smallest
    squared residuals at τ = 0, a score over n samples at τ, j of them among those paired at 0,
    is at least (√S_j − √Σa_i²)/√n (triangle inequality on those j). A candidate whose bound is
    above the best score already seen cannot be the best at τ, so only the few near the best
    (the mount in force and its look-alikes) are scored at each lag, not all ~40. ``pairings``
    (see :func:`check_rotation_timed`) keeps each lag's down directions by sample times.
    """
    def paired(lag: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        nonlocal insert, dense
        if lag in memo:
            return memo[lag]
        if lag == 0:
            at = np.searchsorted(ta, t)
        elif insert is None:
            insert = at = np.searchsorted(ta, t + lag)
        else:  # from the last lag paired here (a lower bound of the answer: the lags ascend)
            moved = insert
            insert = at = _advance(ta, insert, t + lag, 0 if dense else _ADVANCE_STEPS)
            dense = dense or int((insert - moved).max(initial=0)) > _ADVANCE_STEPS
        q, ok = _pair_at(t + lag, ta, qa, at, MAX_ATTITUDE_GAP_US)
        memo[lag] = _down_body(q), ok
        return memo[lag]

    def residuals(down: NDArray[np.float64], ok: NDArray[np.bool_], which: NDArray[np.int64] | None = None
                  ) -> NDArray[np.float64]:
        rows = body if which is None else body[which]
        if not ok.all():
            rows, down = rows[:, :, ok], down[ok]
        return _dip_residuals_deg(rows, down, field_ned_ut)

    if len(ta) == 0 or len(t) == 0:
        return 0
    if np.any(t[1:] < t[:-1]):  # scores do not depend on the samples' order; the searches do
        order = np.argsort(t, kind="stable")
        t, body = t[order], body[:, :, order]
    memo: dict = {} if pairings is None else pairings.setdefault(t.tobytes(), {})
    insert: NDArray[np.int64] | None = None  # where the last lag's times go in the attitude log
    dense = False  # more attitudes between two lags than _advance steps over: search each time
    down_0, ok_0 = paired(0)
    ref = None
    if np.count_nonzero(ok_0) >= MIN_SAMPLES:
        res_0 = residuals(down_0, ok_0)
        score_0 = float(trimmed_rms(res_0).min())
        # S_j for every j, each candidate: cumulative sums of its sorted squared residuals
        ref = np.concatenate([np.zeros((len(res_0), 1)), np.cumsum(np.sort(res_0 * res_0, axis=1), axis=1)], axis=1)
        root_ref = np.sqrt(ref)
    seen = np.inf if ref is None else score_0  # the best score known so far, at any lag
    best_lag, best_score = 0, np.inf
    for lag in lags.tolist():
        if lag == 0 and ref is not None:
            score = score_0
        else:
            down, ok = paired(lag)
            n_ok = np.count_nonzero(ok)
            if n_ok < MIN_SAMPLES:
                continue
            which = None
            if ref is not None:
                n = max(1, round(n_ok * (1.0 - TRIM_FRACTION)))  # trimmed_rms's count
                common = ok & ok_0
                j = n - int(np.count_nonzero(ok & ~ok_0))  # of the n kept, at least j were paired at 0
                if j > 0:
                    chord = np.linalg.norm(down[common] - down_0[common], axis=1)
                    turn = np.degrees(np.sqrt(np.sum((2.0 * np.arcsin(np.minimum(0.5 * chord, 1.0))) ** 2)))
                    bound = np.maximum(root_ref[:, j] - turn, 0.0) / np.sqrt(n)
                    which = np.flatnonzero(bound - _BOUND_MARGIN_DEG <= seen)
                    if not len(which):
                        continue  # every candidate here scores above one already seen: not the best lag
            score = float(trimmed_rms(residuals(down, ok, which)).min())
        seen = min(seen, score)
        if score < best_score - 1e-9 or (abs(score - best_score) <= 1e-9 and abs(lag) < abs(best_lag)):
            best_lag, best_score = lag, score
    return best_lag


def check_with_reference(sample_time_us: ArrayLike, corrected_ut: ArrayLike, attitude_time_us: ArrayLike,
                         attitude_q: ArrayLike, field_ned_ut: ArrayLike, *, lag_us: float,
                         reference_time_us: ArrayLike, reference_body_ut: ArrayLike, reference_lag_us: float,
                         reference_name: str, **kw: Any) -> RotationCheck:
    """:func:`check_rotation` with another compass as the heading reference (the declination).

    Roll and pitch alone cannot tell rotations that differ by a yaw about the vertical (a heavy
    vehicle that is only yawed); an internal compass, whose rotation is the board's (it turns
    the accelerometers too, so the attitude cannot contradict it), gives the heading: each
    sample at t is paired with the attitude at t + ``lag_us`` and with the reference's body-frame
    field nearest to the same instant (its own lag; within 100 ms), and
    :func:`triad_attitudes` turns gravity and that field into a full attitude.
    """
    t = np.asarray(sample_time_us, dtype=float).reshape(-1)
    c = np.asarray(corrected_ut, dtype=float).reshape(-1, 3)
    q, ok = pair_attitudes(t + lag_us, attitude_time_us, attitude_q)
    tr = np.asarray(reference_time_us, dtype=float).reshape(-1) + reference_lag_us
    order = np.argsort(tr, kind="stable")
    tr, ref = tr[order], np.asarray(reference_body_ut, dtype=float).reshape(-1, 3)[order]
    j = np.clip(np.searchsorted(tr, t + lag_us), 1, max(1, len(tr) - 1))
    j = np.where(np.abs(tr[j - 1] - (t + lag_us)) <= np.abs(tr[j] - (t + lag_us)), j - 1, j)
    ok &= np.abs(tr[j] - (t + lag_us)) <= MAX_ATTITUDE_GAP_US
    heading = triad_attitudes(q_to_matrices(np.where(ok[:, None], q, [1.0, 0, 0, 0]))[:, 2, :], ref[j],
                              field_ned_ut)
    check = check_rotation(c[ok], q[ok], field_ned_ut, heading_attitude=heading[ok],
                           stale_attitude=int(np.count_nonzero(~ok)), **kw)
    check.attitude_lag_ms = lag_us / 1000.0
    check.heading_source = reference_name
    if check.checked:
        check.reason += f" (heading from {reference_name})"
    return check


def reexpress(calibration: Calibration, old: ArrayLike, new: ArrayLike) -> Calibration:
    """The calibration ``A (raw − b)`` fitted in the body frame of mount ``old`` (sensor → body),
    in the body frame of mount ``new``: ``P = new · old⁻¹``, ``b' = P b``, ``A' = P A P⁻¹``
    (= P A Pᵀ for an orthogonal P), so that ``A' (P raw − b') = P A (raw − b)``."""
    p = np.asarray(new, dtype=float) @ np.linalg.inv(np.asarray(old, dtype=float))
    a = p @ calibration.matrix @ np.linalg.inv(p)
    return Calibration(p @ calibration.offset, 0.5 * (a + a.T), calibration.field_strength)


def to_json(check: RotationCheck | None) -> dict[str, Any] | None:
    """The report's ``"rotation"`` entry (enum numbers plus words)."""
    if check is None:
        return None

    def ent(r: Rotation | None) -> dict[str, Any] | None:
        return None if r is None else {"value": r.value, "name": r.name, "words": r.words}

    return {"checked": check.checked, "status": check.status, "in_force": ent(check.in_force),
            "found": ent(check.found), "changed": False, "fitting": [ent(r) for r in check.fitting[:12]],
            "n_fitting": len(check.fitting),
            "best_rms_deg": check.best_rms_deg(), "threshold_rms_deg": check.threshold_rms_deg,
            "sigma_deg": check.sigma_deg, "samples": check.samples,
            "stale_attitude": check.stale_attitude, "off_sphere": check.off_sphere,
            "attitude_lag_ms": check.attitude_lag_ms,
            "heading_reference": check.heading_source or check.heading_reference, "reason": check.reason}


@dataclass(frozen=True)
class Mount:
    """How the firmware rotates one compass into the body frame, from its parameters.

    ``rotation``: the rotation applied (external: the compass's own parameter; internal: the
    board's); ``param``: the parameter that sets it for this compass alone (COMPASS_ORIENTn /
    CAL_MAGn_ROT; None for an internal compass, whose rotation is the board's ``board_param``);
    ``frame_rotation``: sensor → the frame the fit works in (ArduPilot: the rotation; PX4: none).
    """

    firmware: str
    rotation: Rotation | None
    external: bool | None  # None: the parameters do not say (ArduPilot COMPASS_EXTERNn not read)
    param: str | None
    board_param: str | None
    frame_rotation: NDArray[np.float64]


_BOARD_PARAM = {"ardupilot": "AHRS_ORIENTATION", "px4": "SENS_BOARD_ROT"}


def mount_in_force(firmware: Any, params: Any, stream_index: int, mounts: Any = None) -> Mount:
    """The :class:`Mount` of compass ``stream_index`` as ``params`` say (ardupilot.md §2.1:
    external → COMPASS_ORIENTn, internal → AHRS_ORIENTATION, then OFS in the body frame;
    px4-gcs-peers.md §2.1: CAL_MAGn_ROT after the offsets and scales, −1 = internal → the board
    rotation SENS_BOARD_ROT). A missing parameter reads as its default, 0 (none). ``mounts``: the
    session's :class:`~gcs_magcal.firmware.mounts.MountLog`, whose evidence (the onboard
    calibrator's fix) says whether a compass is external when COMPASS_EXTERNn is not known."""
    from gcs_magcal.firmware.rotations import PX4_INTERNAL, lookup

    name = firmware.name
    slot = next((s for s in firmware.compass_slots(params) if s.stream_index == stream_index), None)
    names = getattr(slot, "names", {}) or {}
    board = _BOARD_PARAM[name]
    board_rot = lookup(name, int(params.get(board, 0) or 0))
    if name == "ardupilot":
        external = None if slot is None else slot.external
        if external is None and mounts is not None:
            external = mounts.external(firmware, params, stream_index).external
        param = names.get("orientation") if external else None
        rotation = lookup(name, int(params.get(param, 0) or 0)) if param else board_rot
        frame = rotation.matrix if rotation.matrix is not None else np.eye(3)
        return Mount(name, rotation, external, param, board, frame)
    param = names.get("rotation")
    value = params.get(param) if param else None
    external = value is not None and int(value) != PX4_INTERNAL
    rotation = lookup(name, int(value)) if external else board_rot
    return Mount(name, rotation, external, param if external else None, board, np.eye(3))

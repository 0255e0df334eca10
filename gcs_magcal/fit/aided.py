"""Attitude-aided (gravity-referenced) fit with motor interference, for flights and heavy vehicles.

Measurement model (body frame the firmware calibrates in, µT)::

    raw_i = A⁻¹ Rᵢᵀ B_ned + b + k tᵢ + εᵢ,     εᵢ ~ N(0, σ² I)

with A symmetric (the firmware's soft-iron slot), b the hard-iron offset, k the motor
interference per unit of tᵢ (battery current in A, ArduPilot COMPASS_MOTCT 2, or throttle
0..1, MOTCT 1) and Rᵢ the attitude. The yaw in Rᵢ is not used: on a vehicle with a bad
calibration it comes from the very compass being fitted. Only gravity is trusted: with
ĝᵢ = Rᵢᵀ e_down, the body-frame down direction from roll and pitch, the corrected field
cᵢ = A (rawᵢ − b − k tᵢ) must satisfy two yaw-free equations,

    r_n,i = |cᵢ| − H = 0              (the norm: needs no attitude at all)
    r_v,i = cᵢ · ĝᵢ − H sin I = 0     (the vertical component: roll and pitch only)

Each is measured in raw-sensor units (Sampson): d = r/|∇_raw r|, with |∇_raw r_n| = |A ĉ|
and |∇_raw r_v| = |A ĝ|; in corrected units a smaller A would shrink the noise and bias the
fit towards it. θ = (b, A's free entries, k, [β,] I) minimises Σ (d_n/σ_n)² + (d_v/σ_v,i)² +
((I − I₀)/σ_I)² by Levenberg–Marquardt with the exact Jacobian (u = ĉ or ĝ, v = raw − b − k t,
w = 1/(gσ), ∂d = w ∂r − d ∂g/g):

    ∂r/∂b = −A u,   ∂r/∂k = −t A u,   ∂r/∂A_jk = uᵀ E_jk v,   ∂r_v/∂I = −H cos I,
    ∂g_n = q̂ᵀ dA ĉ + pᵀ dA v − (A p)ᵀ (db + t dk),  q̂ = Aĉ/g_n,  p = (I − ĉĉᵀ) A q̂ / |c|,
    g_v ∂g_v = (Aĝ)ᵀ dA ĝ + κ (Pc)ᵀ (dA v − A (db + t dk)).

The vertical and heading equations also carry the tilt error δ of ĝ: r_v moves by (P c)·δ
(P = I − ĝĝᵀ: the horizontal field, B_h per radian) and r_h by −(c·ĝ)(p̂·δ) (B_down per
radian). Its white part σ_t enters their g as noise does, g_v² = |Aĝ|² + κ|Pc|² and
g_h² = |Ap̂|² + κ(c·ĝ)², κ = σ_t²/σ_n² estimated from the data (:func:`_sigma`). g must depend
on θ: held, a noisy ĝ makes the fit shrink what multiplies it (errors in variables), and the
offset along the down axis, weakly determined on a level flight, follows it (−0.15 µT mean on
the benchmark's simulated flights with 0.2° of tilt noise; −0.03 µT with κ, −0.01 µT
without tilt noise).

σ_n is the sensor's noise; σ_v,i is estimated per window of consecutive samples and never
below σ_n: what the vertical's scatter has beyond the white tilt error is the attitude's error
that an EKF makes in stretches (after a wrong heading, during accelerations). Each equation
type's σ is then scaled by √τ, τ its whitened residuals' integrated autocorrelation time
(:func:`correlation_time`): errors correlated over τ samples carry the information of 1/τ as
many independent ones, so a log whose tilt error comes in stretches leans less on the
vertical and heading equations (and says so in Cov), while white errors keep τ = 1 and the
full weight. All are re-estimated between rounds of the robust loop (median/MAD outliers of
any equation).

With the gyros' heading Δᵢ (their integral, :func:`~gcs_magcal.fit.pairing.gyro_heading`: it
never sees the compass) a third equation uses the horizontal components, the heading free per
segment of :data:`SEGMENT_S` (declination included) and the gyros' rate bias β fitted:

    r_h,i = cᵢ · p̂ᵢ = 0,   p̂ = sin ψ f̂ + cos ψ ŷ,   ψᵢ = ψ_s + Δᵢ + β τᵢ

(f̂, ŷ the level axes: the nose projected on the horizontal plane and ĝ × f̂; τ the time from
the segment's mean). ψ_s is profiled out (Σ_s r_h = 0, :func:`_heading_axes`), so the
Jacobian is the vertical one with ĝ → p̂, less each segment's projection on ∂r/∂ψ_s
(variable projection); its σ_h is estimated per segment like σ_v (the gyros' drift), and its g
carries the tilt error, through B_down (tan I times the vertical's).

H is held at the prior field strength (IGRF): an overall gain common to A and the field is
not observable from a magnetometer, and ArduPilot's own calibrator anchors it the same way.
The inclination I is estimated, with the IGRF value I₀ as a prior of σ_I (local fields and a
simulator's model differ from IGRF by a few %): tilt in the data determines it, a level flight
leaves it at the prior. The raw radius H / det(A)^(1/3) is the field strength the sensor saw.
Cov(θ) = (JᵀJ)⁻¹ of the whitened system at the solution, σ and τ re-estimated there.

The model (full / diagonal / offset = A a multiple of I) is chosen as in
:mod:`~gcs_magcal.fit.select`: the richest whose every parameter has a predicted 1-σ within
REL_STD_MAX. k is fitted only when the current varies enough to separate it from b
(σ_k · rms(t) ≤ REL_STD_MAX · H); otherwise it is reported undetermined and b absorbs k·t̄.

ArduPilot's compensation is added after the correction (``corrected = A (raw − b) + MOT·t``),
so the firmware's COMPASS_MOT is ``compensation = −A k``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.fit import quality, select
from gcs_magcal.fit.errors import FitError, InsufficientCoverageError, NotPositiveDefiniteError, TooFewSamplesError
from gcs_magcal.fit.lm import levenberg_marquardt
from gcs_magcal.fit.ml import shape_matrix
from gcs_magcal.fit.result import FitResult
from gcs_magcal.fit.robust import MAX_ROUNDS, inlier_mask

MOTOR_KINDS = ("current", "throttle")
#: prior 1-σ of the inclination around IGRF, degrees (about 2 % of the field's direction)
INCLINATION_PRIOR_STD_DEG = 1.0
#: the inclination counts as measured when the data shrink its prior σ by at least this factor
_MEASURED_RATIO = 0.5
#: Levenberg–Marquardt iterates on at most this many samples, then takes one Gauss–Newton step on all
_SUBSAMPLE = 10_000
_MAX_ITER = 50
#: LM stops when an iteration lowers the cost by less than this fraction (about 1 % of a σ in θ)
_TOL = 1e-9
#: reweighting rounds at least (σ per sample depends on θ through A's gain)
_MIN_ROUNDS = 3
_MIN_SAMPLES = {"offset": 10, "diagonal": 16, "full": 24}
_BASES = {"full": np.eye(6), "diagonal": np.eye(6)[:, :3], "offset": np.array([[1.0, 1, 1, 0, 0, 0]]).T}
#: consecutive samples over which the vertical equation's scatter is estimated (a few seconds)
_ATTITUDE_WINDOW = 40
#: the heading equation's segment length, seconds: its heading is a free parameter, the change
#: within it comes from the gyros (whose drift over it stays well below a degree)
SEGMENT_S = 10.0
#: prior 1-σ of the gyros' heading-rate bias (rad/s; 1°/s: a weak one, the turns determine it)
_GYRO_BIAS_PRIOR = math.radians(1.0)
_COVERAGE_HINT = "fly a full circle, bank both ways and climb at high throttle"


@dataclass(frozen=True, eq=False)
class AidedFitResult(FitResult):
    """A :class:`FitResult` plus the motor term and the field the data determined.

    ``motor_vector`` k (µT per A or per unit throttle, raw frame) and ``motor_std`` its 1-σ,
    None when not fitted (``motor_note`` says why); ``compensation`` = −A k, what ArduPilot adds
    after the correction (COMPASS_MOT in µT per unit). ``covariance_motor`` 3 × 3 of k.
    ``inclination_deg`` ± ``inclination_std_deg`` fitted, ``inclination_prior_deg`` the IGRF
    value, ``field_measured`` whether the data (not the prior) determined it.
    ``excluded`` counts samples left out before the fit, by reason; ``mean_motor_input`` t̄.
    """

    motor_kind: str | None = None
    motor_vector: NDArray[np.float64] | None = None
    motor_std: NDArray[np.float64] | None = None
    covariance_motor: NDArray[np.float64] | None = None
    compensation: NDArray[np.float64] | None = None
    compensation_std: NDArray[np.float64] | None = None
    motor_note: str = ""
    mean_motor_input: float = 0.0
    inclination_deg: float = float("nan")
    inclination_std_deg: float = float("nan")
    inclination_prior_deg: float = float("nan")
    field_measured: bool = False
    excluded: dict[str, int] = field(default_factory=dict)
    sigma_notes: tuple[str, ...] = ()
    covariance_all: NDArray[np.float64] | None = None  # 12 × 12: (b, A's six entries, k)

    def effective_calibration(self, motor_input: float | None = None) -> Calibration:
        """The plain calibration at a fixed current/throttle: b absorbs k·t (t̄ by default)."""
        t = self.mean_motor_input if motor_input is None else motor_input
        k = np.zeros(3) if self.motor_vector is None else self.motor_vector
        c = self.calibration
        return Calibration(c.offset + k * t, c.matrix, c.field_strength)

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        out["motor"] = {
            "type": self.motor_kind,
            "vector": None if self.motor_vector is None else self.motor_vector.tolist(),
            "std": None if self.motor_std is None else self.motor_std.tolist(),
            "compensation": None if self.compensation is None else self.compensation.tolist(),
            "note": self.motor_note,
        }
        out["field"] = {
            "inclination_deg": self.inclination_deg,
            "inclination_std_deg": self.inclination_std_deg,
            "inclination_igrf_deg": self.inclination_prior_deg,
            "raw_radius_ut": self.fitted_radius,
            "measured": self.field_measured,
        }
        out["excluded"] = dict(self.excluded)
        out["sigma_notes"] = list(self.sigma_notes)
        return out


def down_in_body(roll_rad: ArrayLike, pitch_rad: ArrayLike) -> NDArray[np.float64]:
    """ĝ = Rᵀ e_down for ZYX Euler angles (yaw drops out): (−sin θ, sin φ cos θ, cos φ cos θ)."""
    r, p = np.asarray(roll_rad, dtype=float), np.asarray(pitch_rad, dtype=float)
    return np.stack([-np.sin(p), np.sin(r) * np.cos(p), np.cos(r) * np.cos(p)], axis=-1)


def flight_mask(n: int, *, rate_dps: ArrayLike | None = None, height_m: ArrayLike | None = None,
                gps_ok: ArrayLike | None = None, attitude_age_s: ArrayLike | None = None,
                max_rate_dps: float = 30.0, min_height_m: float = 3.0,
                max_attitude_age_s: float = 0.15) -> tuple[NDArray[np.bool_], dict[str, int]]:
    """Samples fit to use and the count left out per reason (a sample counts under its first).

    High angular rate (the compass averages over its read interval and the attitude lags),
    near the ground (take-off and landing pads are magnetic anomalies), GPS not usable (no
    position for the field, and EKF attitude degrades), stale attitude.
    """
    keep = np.ones(n, dtype=bool)
    counts: dict[str, int] = {}
    tests = (
        ("angular rate", rate_dps, lambda v: np.abs(v) <= max_rate_dps),
        ("near the ground", height_m, lambda v: v >= min_height_m),
        ("GPS glitch", gps_ok, lambda v: v.astype(bool)),
        ("stale attitude", attitude_age_s, lambda v: np.abs(v) <= max_attitude_age_s),
    )
    for reason, values, ok in tests:
        if values is None:
            continue
        v = np.asarray(values)
        good = ok(v) & (~np.isnan(v) if v.dtype.kind == "f" else True)
        counts[reason] = int((keep & ~good).sum())
        keep &= good
    return keep, counts


def heading_segments(time_s: ArrayLike, length_s: float = SEGMENT_S, max_gap_s: float = 1.0) -> NDArray[np.int64]:
    """Segment id per sample (times increasing): a new one after every gap longer than
    ``max_gap_s`` (a stretch left out) and every ``length_s`` after that (the gyros' heading is
    trusted over what a segment spans)."""
    t = np.asarray(time_s, dtype=float).reshape(-1)
    if not len(t):
        return np.zeros(0, dtype=np.int64)
    run = np.r_[0, np.cumsum(np.diff(t) > max_gap_s)]
    run_start = t[np.r_[0, np.flatnonzero(np.diff(run)) + 1]][run]
    piece = np.floor((t - run_start) / length_s).astype(np.int64)
    key = np.r_[True, (np.diff(run) != 0) | (np.diff(piece) != 0)]
    return np.cumsum(key) - 1


@dataclass
class _Data:
    """The samples of one fit, columns per sample: raw ``x`` (3, N), down ``g`` (3, N), motor input
    ``t`` (N,), and for the heading equation (None without it) the level axes ``f``, ``y`` (3, N)
    (body x projected on the horizontal plane, ĝ × f̂), cos/sin of the relative heading Δ (N,) and
    the segment id (N,, non-decreasing)."""

    x: NDArray[np.float64]
    g: NDArray[np.float64]
    t: NDArray[np.float64]
    f: NDArray[np.float64] | None = None
    y: NDArray[np.float64] | None = None
    cd: NDArray[np.float64] | None = None
    sd: NDArray[np.float64] | None = None
    seg: NDArray[np.int64] | None = None
    tau: NDArray[np.float64] | None = None  # time from the segment's mean time, s
    _starts: NDArray[np.int64] | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return self.x.shape[1]

    @property
    def heading(self) -> bool:
        return self.seg is not None

    def take(self, idx: NDArray[Any] | slice) -> _Data:
        def cols(a: NDArray | None) -> NDArray | None:
            return None if a is None else np.ascontiguousarray(a[..., idx])

        return _Data(cols(self.x), cols(self.g), self.t[idx], cols(self.f), cols(self.y), cols(self.cd),
                     cols(self.sd), cols(self.seg), cols(self.tau))

    def segment_starts(self) -> NDArray[np.int64]:
        assert self.seg is not None
        if self._starts is None:
            self._starts = np.flatnonzero(np.r_[True, np.diff(self.seg) != 0])
        return self._starts


@dataclass
class _Forward:
    """Per sample at one θ (:meth:`_Problem.forward`): A, v = raw − b − k t, c = A v, |c|, ĉ, A ĉ,
    A ĝ, c·ĝ, P c; each equation's numerator r and its G's parts: r_n, G_n = |A ĉ|; r_v,
    |A ĝ|², |P c|²; with the heading, p̂, ê, r_h, |A p̂|², (c·ĝ)² (G² = first + κ second)."""

    a: NDArray[np.float64]
    v: NDArray[np.float64]
    c: NDArray[np.float64]
    nc: NDArray[np.float64]
    u_n: NDArray[np.float64]
    au_n: NDArray[np.float64]
    au_v: NDArray[np.float64]
    c_down: NDArray[np.float64]
    pc: NDArray[np.float64]
    r_n: NDArray[np.float64]
    g_n: NDArray[np.float64]
    r_v: NDArray[np.float64]
    g_v2: NDArray[np.float64]
    lever_v: NDArray[np.float64]
    p_h: Any = None
    e_h: Any = None
    r_h: Any = None
    g_h2: Any = None
    lever_h: Any = None

    def residuals(self, kappa: Any) -> tuple[NDArray[np.float64], ...]:
        """d = r / G of each equation (raw-sensor units, µT) at the tilt term κ."""
        out = (self.r_n / self.g_n, self.r_v / np.sqrt(self.g_v2 + kappa * self.lever_v))
        return out if self.r_h is None else (*out, self.r_h / np.sqrt(self.g_h2 + kappa * self.lever_h))


@dataclass
class _Problem:
    """Whitened residuals and Jacobian of the yaw-free equations for one model."""

    model: str
    fit_motor: bool
    h_ut: float
    inc0: float  # rad
    inc_std: float  # rad
    heading: bool = False  # the heading equation too, with the gyros' heading-rate bias β before I

    @property
    def basis(self) -> NDArray[np.float64]:
        return _BASES[self.model]

    @property
    def n_params(self) -> int:
        return 3 + self.basis.shape[1] + (3 if self.fit_motor else 0) + (1 if self.heading else 0) + 1

    def unpack(self, theta: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray, float]:
        ns = self.basis.shape[1]
        b = theta[:3]
        a = shape_matrix(self.basis @ theta[3:3 + ns])
        k = theta[3 + ns:6 + ns] if self.fit_motor else np.zeros(3)
        return b, a, k, float(theta[-1])

    def forward(self, theta: NDArray[np.float64], d: _Data) -> _Forward:
        """The corrected field and the equations' numerators and gradient norms at θ (no σ)."""
        b, a, k, inc = self.unpack(theta)
        gt = d.g
        v = d.x - b[:, None] - k[:, None] * d.t
        c = _mat(a, v)
        nc = np.sqrt(np.einsum("in,in->n", c, c))
        u_n = c / nc
        au_n, au_v = _mat(a, u_n), _mat(a, gt)  # A symmetric: ∂(uᵀ A v)/∂b = −A u
        c_down = np.einsum("in,in->n", c, gt)
        pc = c - c_down * gt  # the horizontal part of the corrected field
        fw = _Forward(a, v, c, nc, u_n, au_n, au_v, c_down, pc, nc - self.h_ut,
                      np.sqrt(np.einsum("in,in->n", au_n, au_n)), c_down - self.h_ut * math.sin(inc),
                      np.einsum("in,in->n", au_v, au_v), np.einsum("in,in->n", pc, pc))
        if d.heading:
            fw.p_h, fw.e_h, _starts = _heading_axes(c, d, float(theta[-2]))
            au_h = _mat(a, fw.p_h)
            fw.r_h = np.einsum("in,in->n", c, fw.p_h)
            fw.g_h2 = np.einsum("in,in->n", au_h, au_h)
            fw.lever_h = c_down**2
        return fw

    def system(self, theta: NDArray[np.float64], d: _Data, sigma: tuple[Any, ...], jacobian: bool = True,
               fw: _Forward | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Residuals [d_n/σ_n, d_v/σ_v, (d_h/σ_h), prior] (2N + 1 or 3N + 1,) and, if asked, their
        Jacobian (p, ·). ``sigma`` = (σ_n, σ_v, (σ_h,) κ), held (:func:`_sigma` re-estimates them);
        ``fw`` the :meth:`forward` of the same θ and samples when the caller has it.

        d = r / G is each equation's residual in raw-sensor units (Sampson): G = |∇_raw r| for the
        norm (|A ĉ|); for the vertical and the heading G also carries the tilt error δ of ĝ (per
        axis σ_t, as sensor noise: κ = σ_t²/σ_n²), which moves r_v by (P c)·δ (P = I − ĝĝᵀ, the
        horizontal field) and r_h by −(c·ĝ)(p̂·δ):

            G_v² = |A ĝ|² + κ |P c|²,    G_h² = |A p̂|² + κ (c·ĝ)².

        G depends on θ: with G held, a noisy ĝ would make the fit shrink what multiplies it (the
        horizontal field for r_v, the vertical for r_h: errors in variables; see the module). In
        corrected units a smaller A would shrink the noise likewise (by 6 % on a flight's
        near-planar samples)."""
        fw = self.forward(theta, d) if fw is None else fw
        a, v, c, nc, u_n, au_n, au_v, c_down, pc = fw.a, fw.v, fw.c, fw.nc, fw.u_n, fw.au_n, fw.au_v, fw.c_down, fw.pc
        inc = float(theta[-1])
        kappa = sigma[-1]
        gt, t = d.g, d.t
        g_v = np.sqrt(fw.g_v2 + kappa * fw.lever_v)
        w_n = 1.0 / (fw.g_n * sigma[0])
        w_v = 1.0 / (g_v * sigma[1])
        n = d.n
        rows = 3 if d.heading else 2
        r = np.empty(rows * n + 1 + (1 if d.heading else 0))
        r[:n] = fw.r_n * w_n
        r[n:2 * n] = fw.r_v * w_v
        r[-1] = (inc - self.inc0) / self.inc_std
        if d.heading:
            r[-2] = float(theta[-2]) / _GYRO_BIAS_PRIOR
            p_h, e_h, starts = fw.p_h, fw.e_h, d.segment_starts()
            g_h = np.sqrt(fw.g_h2 + kappa * fw.lever_h)
            w_h = 1.0 / (g_h * sigma[2])
            r[2 * n:3 * n] = fw.r_h * w_h
        if not jacobian:
            return r, None
        # d = f w, w = 1/(G σ): ∂d = w ∂f − d ∂G/G. Norm: G = |q|, q = A ĉ, q̂ = q/G,
        # p = (I − ĉĉᵀ) A q̂ / |c|: ∂G = q̂ᵀ dA ĉ + pᵀ dA v − (A p)ᵀ (db + t dk). Vertical:
        # G ∂G = (Aĝ)ᵀ dA ĝ + κ (Pc)ᵀ (dA v − A (db + t dk)). Without ∂G a flight's flat valley
        # (offset z, A's scale, inclination) pulls the solution towards a smaller A.
        q_n = au_n * (w_n * sigma[0])
        aq_n = _mat(a, q_n)
        p_n = (aq_n - u_n * np.einsum("in,in->n", u_n, aq_n)) / nc
        d_n = r[:n] * (w_n * sigma[0])  # d/G
        dv_g2 = r[n:2 * n] / g_v**2  # d/G²
        kpc = kappa * pc
        ap_n = _mat(a, p_n)
        jac = np.zeros((self.n_params, len(r)))
        ns = self.basis.shape[1]
        jac[:3, :n] = -au_n * w_n + d_n * ap_n
        jac[:3, n:2 * n] = -au_v * w_v + dv_g2 * _mat(a, kpc)
        # sym(·, ·) is bilinear: w sym(ĉ, v) − d (sym(q̂, ĉ) + sym(p, v)) = sym(wĉ − dp, v) − sym(dq̂, ĉ)
        shape = (_sym(u_n * w_n - d_n * p_n, v) - _sym(d_n * q_n, u_n),
                 _sym(gt * w_v - dv_g2 * kpc, v) - _sym(dv_g2 * au_v, gt))
        for cols, entries in zip((slice(0, n), slice(n, 2 * n)), shape, strict=True):
            jac[3:3 + ns, cols] = entries if ns == 6 else self.basis.T @ entries
        if self.fit_motor:
            jac[3 + ns:6 + ns, :n] = jac[:3, :n] * t
            jac[3 + ns:6 + ns, n:2 * n] = jac[:3, n:2 * n] * t
        jac[-1, n:2 * n] = -self.h_ut * math.cos(inc) * w_v
        jac[-1, -1] = 1.0 / self.inc_std
        if d.heading:
            assert d.tau is not None
            jac[:-1, 2 * n:3 * n] = self._heading_jacobian(a, v, t, d.tau, c, p_h, e_h, starts, w_h, g_h,
                                                           r[2 * n:3 * n], kappa * c_down, au_v, gt)
            jac[-2, -2] = 1.0 / _GYRO_BIAS_PRIOR
        return r, jac

    def _heading_jacobian(self, a: NDArray, v: NDArray, t: NDArray, tau: NDArray, c: NDArray, p_h: NDArray,
                          e_h: NDArray, starts: NDArray, w_h: NDArray, g_h: NDArray, r_h: NDArray,
                          kc_down: Any, a_g: NDArray, g: NDArray) -> NDArray[np.float64]:
        """∂d_h/∂θ (p − 1, N: I does not enter) with each segment's heading ψ_s profiled out.

        r_h = c · p̂(ψ_s + Δ + β τ) with ψ_s(θ) the segment's heading where Σ_s r_h = 0
        (:func:`_heading_axes`): ∂r_h,i/∂θ = J_i − h_i Σ_s J / Σ_s h, J the derivative at a held
        ψ_s (that of the vertical equation with ĝ → p̂; ∂r/∂β = h τ) and h_i = c · ê_i =
        ∂r_h,i/∂ψ_s. Then d = w r: ∂d = w ∂r − d ∂G/G, G ∂G = (A p̂)ᵀ dA p̂ + κ (c·ĝ)(ĝᵀ dA v −
        (A ĝ)ᵀ (db + t dk)) (``kc_down`` = κ c·ĝ, ``a_g`` = A ĝ)."""
        ns = self.basis.shape[1]
        au_h = _mat(a, p_h)
        sym = _sym(p_h, v)
        parts = [-au_h, sym if ns == 6 else self.basis.T @ sym]
        h = np.einsum("in,in->n", c, e_h)
        if self.fit_motor:
            parts.append(-au_h * t)
        parts.append((h * tau)[None])
        j = np.vstack(parts)
        sizes = np.diff(np.r_[starts, len(h)])
        ratio = np.add.reduceat(j, starts, axis=1) / np.add.reduceat(h, starts)
        j -= h * np.repeat(ratio, sizes, axis=1)
        j *= w_h
        dh_g2 = r_h / g_h**2  # d/G²
        dg = _sym(dh_g2 * au_h, p_h) + _sym(dh_g2 * kc_down * g, v)  # (d/G) ∂G, A's entries
        j[3:3 + ns] -= dg if ns == 6 else self.basis.T @ dg
        db = dh_g2 * kc_down * a_g  # −(d/G) ∂G/∂b
        j[:3] += db
        if self.fit_motor:
            j[3 + ns:6 + ns] += db * t
        return j


def _heading_axes(c: NDArray[np.float64], d: _Data, beta: float) -> tuple[NDArray, NDArray, NDArray]:
    """(p̂, ê, segment starts): per sample the body-frame unit vectors across and along the
    horizontal field expected at heading ψ_s + Δ_i (Δ the gyros' heading less their bias β τ),
    ψ_s each segment's heading (declination included) where the cross components sum to zero.

    In the level frame (f̂, ŷ, ĝ) a heading ψ expects the field (H_h cos ψ, −H_h sin ψ, B_down):
    p̂ = sin ψ f̂ + cos ψ ŷ, ê = cos ψ f̂ − sin ψ ŷ. With α_i = c·(cos Δ f̂ − sin Δ ŷ) and
    β_i = c·(sin Δ f̂ + cos Δ ŷ), Σ_s (α sin ψ_s + β cos ψ_s) = 0 gives ψ_s = atan2(−Σβ, Σα)."""
    assert d.f is not None and d.y is not None and d.cd is not None and d.sd is not None and d.tau is not None
    hx = np.einsum("in,in->n", c, d.f)
    hy = np.einsum("in,in->n", c, d.y)
    if beta:
        ramp = beta * d.tau
        cr, sr = np.cos(ramp), np.sin(ramp)
        cd, sd = d.cd * cr - d.sd * sr, d.sd * cr + d.cd * sr  # cos, sin of Δ + β τ
    else:
        cd, sd = d.cd, d.sd
    alpha = hx * cd - hy * sd
    across = hx * sd + hy * cd
    starts = d.segment_starts()
    sum_a, sum_b = np.add.reduceat(alpha, starts), -np.add.reduceat(across, starts)
    norm = np.hypot(sum_a, sum_b)
    zero = norm == 0.0  # atan2(0, 0) = 0
    sizes = np.diff(np.r_[starts, d.n])
    cs = np.repeat(np.where(zero, 1.0, sum_a / np.where(zero, 1.0, norm)), sizes)  # cos, sin of ψ_s
    ss = np.repeat(np.where(zero, 0.0, sum_b / np.where(zero, 1.0, norm)), sizes)
    cp, sp = cs * cd - ss * sd, ss * cd + cs * sd  # cos, sin of ψ = ψ_s + Δ + β τ
    return sp * d.f + cp * d.y, cp * d.f - sp * d.y, starts


def _mat(a: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """a (3, 3) times columns x (3, N), without BLAS: for a 3-row product OpenBLAS's threads cost
    more than they save (on a loaded 2-core machine they busy-wait: 10× the CPU of one thread)."""
    return np.einsum("ij,jn->in", a, x)


#: columns per block of :func:`_gram`: 17 × 17 × 512 is below OpenBLAS's threading threshold
_GRAM_BLOCK = 512


def _gram(j: NDArray[np.float64], r: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(J Jᵀ, J r) summed over blocks of columns, each small enough for OpenBLAS to run on the
    calling thread (see :func:`_mat`; the same sums, a tenth of the CPU on a shared machine)."""
    info = np.zeros((j.shape[0], j.shape[0]))
    grad = np.zeros(j.shape[0])
    for start in range(0, j.shape[1], _GRAM_BLOCK):
        block = j[:, start:start + _GRAM_BLOCK]
        info += block @ block.T
        grad += block @ r[start:start + _GRAM_BLOCK]
    return info, grad


def _ss(r: NDArray[np.float64]) -> float:
    """rᵀr without BLAS (a threaded dot on long vectors, :func:`_mat`)."""
    return float(np.einsum("i,i->", r, r))


def _sym(a: NDArray[np.float64], c: NDArray[np.float64]) -> NDArray[np.float64]:
    """aᵀ E_jk c per sample for the six symmetric unit matrices (xx, yy, zz, xy, xz, yz): (6, N)."""
    out = np.empty((6, a.shape[1]))
    np.multiply(a, c, out=out[:3])
    out[3] = a[0] * c[1] + a[1] * c[0]
    out[4] = a[0] * c[2] + a[2] * c[0]
    out[5] = a[1] * c[2] + a[2] * c[1]
    return out


def _solve(p: _Problem, theta: NDArray[np.float64], d: _Data, sigma: tuple[Any, ...],
           max_iter: int) -> tuple[NDArray[np.float64], int]:
    """Levenberg–Marquardt (:func:`~gcs_magcal.fit.lm.levenberg_marquardt`) with the σ held;
    returns θ and the iterations."""
    r, j = p.system(theta, d, sigma)

    def trial(new: NDArray[np.float64]) -> tuple[float, _Forward]:
        fw = p.forward(new, d)
        r_new, _ = p.system(new, d, sigma, jacobian=False, fw=fw)
        return _ss(r_new), fw

    def normal(new: NDArray[np.float64], fw: _Forward) -> tuple[NDArray, NDArray]:
        r_new, j_new = p.system(new, d, sigma, fw=fw)  # the accepted trial's forward pass
        return _gram(j_new, r_new)

    out = levenberg_marquardt(theta, _ss(r), _gram(j, r), trial=trial, normal=normal, max_iter=max_iter,
                              lam=1e-4, lam_min=1e-12, tol=_TOL)
    return out.theta, out.iterations


def _linear_start(x: NDArray, g: NDArray, t: NDArray | None, h_ut: float, b_down: float) -> NDArray[np.float64]:
    """(b, k) with A = I from two linear systems stacked (µT rows):
    g·x = g·b + t g·k + B_d, and |x|² − H² = 2x·b + 2t x·k − c₀ − t c₁ − t² c₂ (c free)."""
    n = len(x)
    cols_v = [g] + ([g * t[:, None]] if t is not None else [])
    cols_s = [2 * x] + ([2 * x * t[:, None]] if t is not None else [])
    extra = [-np.ones(n)] + ([-t, -t * t] if t is not None else [])
    n_bk = 3 * len(cols_v)
    m = np.zeros((2 * n, n_bk + len(extra)))
    m[:n, :n_bk] = np.hstack(cols_v)
    m[n:, :n_bk] = np.hstack(cols_s) / (2 * h_ut)
    m[n:, n_bk:] = np.column_stack(extra) / (2 * h_ut)
    rhs = np.r_[np.einsum("ij,ij->i", g, x) - b_down, (np.einsum("ij,ij->i", x, x) - h_ut**2) / (2 * h_ut)]
    mtm, mtr = _gram(np.ascontiguousarray(m.T), rhs)
    sol = np.linalg.lstsq(mtm, mtr, rcond=None)[0]  # normal equations: N can be large
    return sol[:n_bk]


def fit_aided(samples_ut: ArrayLike, down_body: ArrayLike, earth_ned_ut: ArrayLike,
              motor_input: ArrayLike | None = None, *, motor_kind: str = "current", model: str = "auto",
              noise_std: float | None = None, robust: bool = True,
              inclination_prior_std_deg: float = INCLINATION_PRIOR_STD_DEG,
              excluded: dict[str, int] | None = None, heading_rad: ArrayLike | None = None,
              time_s: ArrayLike | None = None, forward_axis: ArrayLike = (1.0, 0.0, 0.0),
              jackknife_blocks: int = 0) -> AidedFitResult:
    """Fit b, A, k and the inclination from raw samples paired with the gravity direction.

    ``samples_ut`` (N, 3) raw readings (calibration in force un-applied, motor term included);
    ``down_body`` (N, 3) unit down vector in the body frame per sample (:func:`down_in_body`);
    ``earth_ned_ut`` the IGRF field (prior: its strength anchors A, its inclination is a prior);
    ``motor_input`` (N,) battery current (A) or throttle (0..1) per sample, or None;
    ``excluded`` the caller's pre-filter counts (:func:`flight_mask`), carried into the result;
    ``heading_rad`` (N,) the gyros' heading up to a constant and a slow drift
    (:func:`~gcs_magcal.fit.pairing.gyro_heading`) and ``time_s`` (N,, increasing) the sample
    times: with both, the heading equation is fitted too, its heading free per segment
    (:func:`heading_segments`) and the gyros' bias fitted; ``forward_axis`` the vehicle's nose
    (body x) in the samples' frame, whose horizontal projection the heading is that of;
    ``jackknife_blocks`` ≥ 2: the chosen model refitted that many times, each leaving out one
    stretch of consecutive samples, and each σ grown to the refits' scatter when that is larger
    (:func:`_jackknife`; a flight's final fit).
    """
    if motor_kind not in MOTOR_KINDS:
        raise FitError(f"unknown motor input {motor_kind!r}", f"use one of {', '.join(MOTOR_KINDS)}")
    if model != "auto" and model not in select.MODELS:
        raise FitError(f"unknown model {model!r}", f"use auto or one of {', '.join(select.MODELS)}")
    x = np.asarray(samples_ut, dtype=float)
    g = np.asarray(down_body, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or g.shape != x.shape:
        raise FitError(f"samples {x.shape} and down vectors {g.shape} must both have shape (N, 3)")
    ned = np.asarray(earth_ned_ut, dtype=float).reshape(3)
    h_ut = float(np.linalg.norm(ned))
    if not (np.isfinite(h_ut) and h_ut > 0):
        raise FitError("the expected earth field must be a finite, non-zero vector",
                       "give the vehicle's position so the IGRF field is known")
    t_all = None if motor_input is None else np.asarray(motor_input, dtype=float).reshape(-1)
    if t_all is not None and len(t_all) != len(x):
        raise FitError(f"{len(t_all)} motor inputs for {len(x)} samples")
    if (heading_rad is None) != (time_s is None):
        raise FitError("the heading equation needs both the gyros' heading and the sample times")
    psi = None if heading_rad is None else np.asarray(heading_rad, dtype=float).reshape(-1)
    times = None if time_s is None else np.asarray(time_s, dtype=float).reshape(-1)
    if psi is not None and (len(psi) != len(x) or len(times) != len(x) or np.any(np.diff(times) < 0)):
        raise FitError(f"{len(psi)} headings and {len(times)} times for {len(x)} samples "
                       "(one each, times increasing)")
    finite = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(g), axis=1)
    if t_all is not None:
        finite &= np.isfinite(t_all)
    if psi is not None:
        finite &= np.isfinite(psi) & np.isfinite(times)
    idx = np.flatnonzero(finite)
    gn = g[idx] / np.linalg.norm(g[idx], axis=1, keepdims=True)
    xs, ts = x[idx], (None if t_all is None else t_all[idx])
    data = _data(xs, gn, ts, None if psi is None else psi[idx], None if times is None else times[idx],
                 np.asarray(forward_axis, dtype=float).reshape(3))
    needed = _MIN_SAMPLES["offset" if model == "auto" else model]
    if len(xs) < needed:
        raise TooFewSamplesError(f"only {len(xs)} usable samples; the aided fit needs at least {needed}",
                                 "collect more samples in flight")
    inc0 = math.atan2(ned[2], math.hypot(ned[0], ned[1]))
    inc_std = math.radians(inclination_prior_std_deg)

    fit_motor, note = _motor_plan(ts, motor_kind)
    models = select.MODELS if model == "auto" else (model,)
    chosen = last = None
    for fm in ((True, False) if fit_motor else (False,)):
        for name in models:
            if len(xs) < _MIN_SAMPLES[name]:
                continue
            try:
                cand = _fit_model(_Problem(name, fm, h_ut, inc0, inc_std, data.heading), data, noise_std, robust)
            except NotPositiveDefiniteError:
                continue
            if fm and not _motor_determined(cand, ts, h_ut):
                note = (f"the {motor_kind} varied too little to separate the motor term from the offset "
                        f"(k uncertain by {np.max(cand.cov_motor_std):.2g} µT/{_UNIT[motor_kind]}); it is "
                        f"left out and the offset holds it at the mean {motor_kind}")
                break  # a smaller model would not separate it either
            last = cand
            if model != "auto" or cand.worst_rel <= select.REL_STD_MAX:
                chosen = cand
                break
        if chosen is not None:
            break
    if chosen is None:
        detail = "" if last is None else f" (best model still uncertain by {100 * last.worst_rel:.0f} %)"
        raise InsufficientCoverageError(f"the {len(xs)} flight samples do not determine a calibration{detail}",
                                        _COVERAGE_HINT)
    if jackknife_blocks >= 2:
        chosen = _jackknife(chosen, data, noise_std, jackknife_blocks)
    if chosen.problem.fit_motor:
        chosen = _nonlinear_current(chosen, data, noise_std)
    return _result(chosen, x, idx, ts, motor_kind, note, h_ut, inc0, inc_std, excluded or {})


#: a flight's final fit is refitted this many times for its jackknife (session.flight)
JACKKNIFE_BLOCKS = 10


def _jackknife(c: _Cand, data: _Data, noise_std: float | None, blocks: int) -> _Cand:
    """``c`` with each parameter's σ grown to the delete-a-block jackknife's when that is larger.

    The samples are cut into ``blocks`` stretches of consecutive samples; the chosen model is
    refitted without each in turn (from θ̂, on the inliers θ̂ kept), θ₋ⱼ, and
    C_J = (G − 1)/G Σ (θ₋ⱼ − θ̄)(θ₋ⱼ − θ̄)ᵀ (G the refits that succeeded). Unlike (JᵀJ)⁻¹, τ and the
    sandwich, which see the residuals at one solution with its σ held, the refits also see what
    moves the fit through its own estimates: the σ per window re-estimated, the tilt term κ,
    errors correlated over more than a window (an EKF's tilt error over seconds: error/σ up to
    1.5 on simulated flights without it, ≈ 1 with it). The stretches are long against those
    correlations (18 s of a 3-minute flight), so a refit's change is the information that
    stretch held. Only grows σ (:func:`covariance_at_least`): G ≈ 10 makes C_J itself uncertain
    by ~45 %, and of rank G − 1."""
    cuts = np.linspace(0, data.n, blocks + 1).astype(int)
    thetas = []
    for j in range(blocks):
        keep = c.mask.copy()  # the inliers the fit kept (its robust loop is not run again)
        keep[cuts[j]:cuts[j + 1]] = False
        try:
            thetas.append(_fit_model(c.problem, data.take(keep), noise_std, False, start=c.theta).theta)
        except (FitError, np.linalg.LinAlgError):
            continue  # that stretch held what the model needs: its σ says so already
    if len(thetas) < 3:
        return c
    dev = np.array(thetas) - np.mean(thetas, axis=0)
    cov, f = covariance_at_least(c.cov, (len(dev) - 1) / len(dev) * dev.T @ dev)
    ns = c.problem.basis.shape[1]
    grown = float(f[:6 + ns if c.problem.fit_motor else 3 + ns].max())
    notes = c.sigma_notes
    if grown >= _NOTE_FACTOR:
        notes = (*notes, f"the fit moves more than its noise says when a tenth of the samples is left out "
                         f"(jackknife): σ up to × {grown:.1f}")
    return dataclasses.replace(c, cov=cov, sigma_notes=notes)


def _nonlinear_current(c: _Cand, data: _Data, noise_std: float | None) -> _Cand:
    """``c`` with C' = C + g gᵀ, g the shift of θ when a quadratic current term is added.

    Interference not linear in the current (wiring near saturation, ESC ripple) leaves a residual
    k₂ q(t) with q = t² − (c₀ + c₁ t), the part of t² no offset and linear term can take (least
    squares over the inliers: with it the extended model's b and k stay the best linear form).
    Where the current goes with attitude (climbs, banked turns) the linear fit trades that residual
    for the matrix: a bias, the same in every stretch, that neither the jackknife nor the sandwich
    sees (the off-diagonal entries' error/σ had a std of 1.4 on simulated flights with 3 % of
    quadratic interference, ≤ 1 without it). One Gauss–Newton step of the extended model from θ̂,
    with J the Jacobian of θ and J₂ that of k₂ (whitened, σ held; J₂ from the same system with
    x − k t as the raw field and q as the current):

        H = J Jᵀ, B = J J₂ᵀ, S = J₂ J₂ᵀ − Bᵀ H⁻¹ B,
        δk₂ = −S⁻¹ (J₂ r − Bᵀ H⁻¹ J r),    g = −H⁻¹ B δk₂,

    g the move of θ that the quadratic term makes: bias plus noise (E[g gᵀ] = b bᵀ + H⁻¹ B S⁻¹
    Bᵀ H⁻¹). The bias adds to the variance the other terms measured (MSE = C + b bᵀ), so g gᵀ is
    added, not taken as a floor: σ only grows, most along the combinations the current moves."""
    p, theta = c.problem, c.theta
    ns = p.basis.shape[1]
    kcols = slice(3 + ns, 6 + ns)
    sigma = _masked(_sigma(p, theta, data, noise_std)[0], c.mask)
    d = data.take(c.mask)
    t = d.t
    coef = np.linalg.lstsq(np.column_stack([np.ones(d.n), t]), t**2, rcond=None)[0]
    q = t**2 - coef[0] - coef[1] * t
    if not np.any(q):
        return c
    _b, _a, k, _inc = p.unpack(theta)
    theta0 = theta.copy()
    theta0[kcols] = 0.0
    swapped = _Data(d.x - k[:, None] * t, d.g, q, d.f, d.y, d.cd, d.sd, d.seg, d.tau)
    cuts = _chunk_cuts(d)
    priors = 2 if d.heading else 1
    h, b_ = np.zeros((p.n_params, p.n_params)), np.zeros((p.n_params, 3))
    s2, gr, g2 = np.zeros((3, 3)), np.zeros(p.n_params), np.zeros(3)
    for i in range(len(cuts) - 1):
        part = slice(int(cuts[i]), int(cuts[i + 1]))
        sg = tuple(s[part] for s in sigma)
        r, j = p.system(theta, d.take(part), sg)
        _r2, j_all = p.system(theta0, swapped.take(part), sg)
        assert j is not None and j_all is not None
        j2 = j_all[kcols]
        if i:
            r, j, j2 = r[:-priors], j[:, :-priors], j2[:, :-priors]
        h += j @ j.T
        b_ += j @ j2.T
        s2 += j2 @ j2.T
        gr += j @ r
        g2 += j2 @ r
    h_inv = np.linalg.pinv(h)
    schur = s2 - b_.T @ h_inv @ b_
    try:
        dk2 = -np.linalg.solve(schur, g2 - b_.T @ h_inv @ gr)
    except np.linalg.LinAlgError:
        return c
    g = -h_inv @ b_ @ dk2
    cov = c.cov + np.outer(g, g)
    old = np.diag(c.cov)[:6 + ns]
    f = np.sqrt(np.divide(np.diag(cov)[:6 + ns], old, out=np.ones_like(old), where=old > 0))
    notes = c.sigma_notes
    if float(f.max()) >= 1.1:
        notes = (*notes, f"interference not linear in current: a quadratic current term moves the "
                         f"fit, σ up to × {float(f.max()):.1f}")
    return dataclasses.replace(c, cov=cov, sigma_notes=notes)


_UNIT = {"current": "A", "throttle": "unit throttle"}


def _motor_plan(t: NDArray | None, kind: str) -> tuple[bool, str]:
    if t is None:
        return False, f"no {kind} was logged: the motor term is not fitted"
    if float(np.ptp(t)) == 0.0:
        return False, f"the {kind} never varied ({t[0]:.3g}): the motor term is undetermined"
    return True, ""


@dataclass
class _Cand:
    problem: _Problem
    theta: NDArray[np.float64]
    cov: NDArray[np.float64]
    mask: NDArray[np.bool_]  # over the finite samples
    sigma: float  # the sensor's noise (raw units, µT)
    worst_rel: float
    iterations: int
    sigma_notes: tuple[str, ...] = ()

    @property
    def cov_motor_std(self) -> NDArray[np.float64]:
        ns = self.problem.basis.shape[1]
        return np.sqrt(np.maximum(np.diag(self.cov)[3 + ns:6 + ns], 0.0))


def _motor_determined(c: _Cand, t: NDArray, h_ut: float) -> bool:
    rms_t = float(np.sqrt(np.mean(t[c.mask] ** 2)))
    return float(np.max(c.cov_motor_std)) * rms_t <= select.REL_STD_MAX * h_ut


def _data(x: NDArray, g: NDArray, t: NDArray | None, psi: NDArray | None, times: NDArray | None,
          forward: NDArray[np.float64]) -> _Data:
    """The fit's columns (:class:`_Data`); the level axes f̂ = (e − (e·ĝ) ĝ)/|·|, ŷ = ĝ × f̂ with e
    the vehicle's nose in the samples' frame."""
    gt = np.ascontiguousarray(g.T)
    tt = np.zeros(len(x)) if t is None else t
    if psi is None:
        return _Data(np.ascontiguousarray(x.T), gt, tt)
    f = forward[:, None] - np.einsum("i,in->n", forward, gt) * gt
    f /= np.sqrt(np.einsum("in,in->n", f, f))
    y = np.cross(gt, f, axis=0)
    assert times is not None
    seg = heading_segments(times)
    starts = np.flatnonzero(np.r_[True, np.diff(seg) != 0])
    sizes = np.diff(np.r_[starts, len(seg)])
    tau = times - np.repeat(np.add.reduceat(times, starts) / sizes, sizes)
    return _Data(np.ascontiguousarray(x.T), gt, tt, f, y, np.cos(psi), np.sin(psi), seg, tau)


def _fit_model(p: _Problem, data: _Data, noise_std: float | None, robust: bool,
               start: NDArray[np.float64] | None = None) -> _Cand:
    """One model's fit; ``start`` a θ to start from (else the linear start)."""
    n = data.n
    ns = p.basis.shape[1]
    work = np.arange(n) if n <= _SUBSAMPLE else np.sort(np.random.default_rng(0).choice(n, _SUBSAMPLE, False))
    dw = data.take(work) if len(work) < n else data
    if start is not None:
        theta = start.copy()
    else:
        bk = _linear_start(dw.x.T, dw.g.T, dw.t if p.fit_motor else None, p.h_ut, p.h_ut * math.sin(p.inc0))
        theta = np.r_[bk[:3], np.linalg.lstsq(p.basis, np.r_[1.0, 1, 1, 0, 0, 0], rcond=None)[0],
                      bk[3:6] if p.fit_motor else [], [0.0] if p.heading else [], p.inc0]
    mask = np.ones(len(work), dtype=bool)
    it_total = 0
    fw = None  # the forward pass of θ over the working samples, once per round
    for rnd in range(_MIN_ROUNDS + (MAX_ROUNDS if robust else 0)):
        sigma, _res, _tau = _sigma(p, theta, dw, noise_std, fw)
        dm = dw.take(mask)
        theta, it = _solve(p, theta, dm, _masked(sigma, mask), _MAX_ITER)
        it_total += it
        fw = p.forward(theta, dw)
        new = _inliers(fw.residuals(sigma[-1])) if robust else mask
        if rnd + 1 >= _MIN_ROUNDS and np.array_equal(new, mask):
            break
        mask = new
    full_mask = np.zeros(n, dtype=bool)
    full_mask[work[mask]] = True
    sigma, res, taus = _sigma(p, theta, data, noise_std, fw if dw is data else None)
    if len(work) < n:  # every sample: its inliers, and one Gauss–Newton step from the subsample's optimum
        full_mask = _inliers(res) if robust else np.ones(n, dtype=bool)
    sigma = _masked(sigma, full_mask)
    dm = data.take(full_mask)
    info, grad, cost, norm_ss, meat = _normal_equations(p, theta, dm, sigma, meat=True)
    cov = np.linalg.pinv(info)
    if len(work) < n:
        step = -cov @ grad
        r_new, _ = p.system(theta + step, dm, sigma, jacobian=False)
        if _ss(r_new) <= cost:
            theta, norm_ss = theta + step, _ss(r_new[:dm.n])
            it_total += 1
    mask = full_mask
    _b, a, _k, _inc = p.unpack(theta)
    if np.linalg.eigvalsh(a)[0] <= 0:
        raise NotPositiveDefiniteError("the fitted matrix is not positive definite", _COVERAGE_HINT)
    cov, grown = _sandwich(cov, meat)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    worst = max(float(std[:3].max()) / p.h_ut, float(std[3:3 + ns].max()))
    sn_raw = float(np.sqrt(norm_ss / dm.n)) * float(sigma[0][0])  # the norm's rows, back in raw units
    return _Cand(p, theta, cov, mask, sn_raw if noise_std is None else noise_std, worst, it_total,
                 _sigma_notes(taus, float(grown[:3 + ns].max()), float(grown[3 + ns:6 + ns].max()) if p.fit_motor
                              else 1.0, data.heading))


#: the normal equations of the final step are summed over chunks of about this many samples
_CHUNK = 16_384


def _chunk_cuts(d: _Data) -> NDArray[np.int64]:
    """Chunk bounds (0, …, N) of about :data:`_CHUNK` samples, each at a segment's start (the
    heading's projection couples a segment's samples)."""
    cuts = np.arange(0, d.n, _CHUNK)
    if d.heading:
        starts = d.segment_starts()
        cuts = np.unique(starts[np.minimum(np.searchsorted(starts, cuts), len(starts) - 1)])
    return np.r_[cuts, d.n]


def _normal_equations(p: _Problem, theta: NDArray, d: _Data, sigma: tuple[NDArray, ...], meat: bool = False
                      ) -> tuple[NDArray[np.float64], ...]:
    """(JJᵀ, J r, rᵀr, the norm rows' rᵀr[, M]) of the whitened system, summed over chunks of
    samples (whole segments: the heading's projection couples a segment's samples), the priors
    once. The Jacobian of every sample at once would be ~150 MB for a 2-hour flight.

    ``meat``: also M = (1/L) Σ_w g_w g_wᵀ, g_w = Σ_{i in w} Σ_eq J_i r_i over every window w of
    L = :func:`_sandwich_block` consecutive samples (priors left out): the score's scatter as the
    data show it, whatever correlates the errors over less than L samples (the overlapping-
    window form of the Bartlett-kernel Newey–West estimator; :func:`_sandwich`)."""
    n = d.n
    block = _sandwich_block(n)
    rows = 3 if d.heading else 2
    m = np.zeros((p.n_params, p.n_params))
    cuts = _chunk_cuts(d)
    priors = 2 if d.heading else 1
    info, grad = np.zeros((p.n_params, p.n_params)), np.zeros(p.n_params)
    cost = norm_ss = 0.0
    for k in range(len(cuts) - 1):
        part = slice(int(cuts[k]), int(cuts[k + 1]))
        chunk = d.take(part)
        r, j = p.system(theta, chunk, tuple(s[part] for s in sigma))
        assert j is not None
        if k:
            r, j = r[:-priors], j[:, :-priors]
        block_info, block_grad = _gram(j, r)
        info += block_info
        grad += block_grad
        cost += _ss(r)
        norm_ss += _ss(r[:chunk.n])
        if meat:
            nc = chunk.n
            per_sample = (j[:, :rows * nc] * r[:rows * nc]).reshape(p.n_params, rows, nc).sum(axis=1)
            width = min(block, nc)
            csum = np.concatenate([np.zeros((p.n_params, 1)), np.cumsum(per_sample, axis=1)], axis=1)
            g = csum[:, width:] - csum[:, :-width]  # the score over every window of ``width`` samples
            m += (g @ g.T) / width
    return (info, grad, cost, norm_ss, m) if meat else (info, grad, cost, norm_ss)


#: the sandwich's window: at least this many samples (10 s of a flight's 10 Hz: an EKF's tilt
#: error wanders over seconds), and at most a tenth of the samples
_SANDWICH_SAMPLES = 100


def _sandwich_block(n: int) -> int:
    """Samples per window of the sandwich's meat (:func:`_normal_equations`)."""
    return max(1, min(_SANDWICH_SAMPLES, n // 10))


def covariance_at_least(cov: NDArray[np.float64], other: NDArray[np.float64]
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(C', f): the smallest growth of C that is at least ``other`` in every direction, and
    f_i = √(C'_ii / C_ii) per parameter (1 where C_ii = 0).

    With C = R Rᵀ, W = R⁺ O R⁺ᵀ is the other covariance in C's whitened coordinates; its
    eigenvalues λ < 1 are raised to 1: C' = R V max(Λ, 1) Vᵀ Rᵀ. Then C' ⪰ C and C' ⪰ O (on C's
    support): no combination of the parameters is claimed better known than C says, and none
    better than O says. Growing each σ alone (D C D) would break the correlations that make a
    combination well known (the offset and the motor term at the mean current: the heading
    predicted from them came out 2–4 × the measured one)."""
    s_c, u = np.linalg.eigh(cov)
    keep = s_c > max(float(s_c.max()), 0.0) * 1e-12
    if not keep.any():
        return cov, np.ones(len(cov))
    root = u[:, keep] * np.sqrt(s_c[keep])
    inv_root = (u[:, keep] / np.sqrt(s_c[keep])).T
    lam, v = np.linalg.eigh(inv_root @ other @ inv_root.T)
    grown = root @ ((v * np.maximum(lam, 1.0)) @ v.T) @ root.T
    grown = 0.5 * (grown + grown.T)
    c = np.diag(cov)
    f = np.sqrt(np.maximum(1.0, np.divide(np.diag(grown), c, out=np.ones_like(c), where=c > 0)))
    return grown, f


def _sandwich(cov: NDArray[np.float64], meat: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(Cov', f): C grown to the sandwich C M C where that is larger (:func:`covariance_at_least`).

    C = (JᵀJ)⁻¹ is right when the whitened residuals are independent unit normals (the model and
    its σ, τ hold); then M ≈ JᵀJ and C M C ≈ C. Errors the model does not explain (correlated over
    more than τ says, interference not linear in the current, a lagging current, clocks apart)
    show up in M, the score's scatter over windows of consecutive samples (a heteroscedasticity-
    and autocorrelation-consistent "sandwich" covariance). It is used only to grow σ, never to
    shrink it: M is itself uncertain (by ~√(2L/N)), and a smaller σ than the noise gives would be
    a claim the data cannot back."""
    return covariance_at_least(cov, cov @ meat @ cov)


def _masked(sigma: tuple[NDArray, ...], mask: NDArray[np.bool_]) -> tuple[NDArray, ...]:
    return tuple(s[mask] for s in sigma)


def _sigma(p: _Problem, theta: NDArray, d: _Data, noise_std: float | None, fw: _Forward | None = None
           ) -> tuple[tuple[NDArray[np.float64], ...], tuple[NDArray[np.float64], ...], tuple[float, ...]]:
    """(σ_n, σ_v, (σ_h,) κ) per sample (raw units; :meth:`_Problem.system`), the residuals
    with that κ (:meth:`_Forward.residuals`) and each equation type's correlation time τ;
    ``fw`` θ's forward pass over ``d`` when the caller has it.

    σ_n is the sensor's noise (the norm's scatter, or ``noise_std``). κ = σ_t²/σ_n², σ_t the
    tilt error's (white) part: what the scatter of the vertical (per window of
    :data:`_ATTITUDE_WINDOW` samples) and of the heading (per segment, n − 1 degrees of freedom)
    has beyond σ_n at κ = 0, divided by their levers |P c|²/|A ĝ|² and (c·ĝ)²/|A p̂|² (B_down²,
    ~5× the vertical's B_h²: the segments measure σ_t more precisely), the median over windows
    and segments (a stretch of bad attitude does not set it). What a window or segment has beyond
    that stays in its held σ_v or σ_h (never below σ_n): an EKF's tilt error comes in stretches
    (after a wrong heading, during accelerations), and the gyros' heading drifts, so such a
    stretch weighs less without the fit being able to trade it for a larger field. Each type's
    σ is scaled by the √ of its whitened residuals' correlation time (:func:`correlation_time`,
    pairs within a heading segment when there are segments): a window's scatter says how large
    the error is, τ how little of it averages out."""
    fw = p.forward(theta, d) if fw is None else fw
    res0 = fw.residuals(0.0)
    n = d.n
    sn = noise_std if noise_std is not None else max(float(np.sqrt(np.mean(res0[0] ** 2))), 1e-6)
    lever = fw.lever_v / fw.g_v2
    starts = np.arange(0, n, _ATTITUDE_WINDOW)
    sizes = np.diff(np.r_[starts, n])
    excess = np.add.reduceat(res0[1] ** 2, starts) / sizes - sn**2
    ratio = excess / np.maximum(np.add.reduceat(lever, starts) / sizes, 1e-12)
    if d.heading:
        seg = d.segment_starts()
        seg_sizes = np.diff(np.r_[seg, n])
        lever_h = fw.lever_h / fw.g_h2
        ok = seg_sizes >= 3
        excess = (np.add.reduceat(res0[2] ** 2, seg) / np.maximum(seg_sizes - 1, 1) - sn**2)[ok]
        ratio = np.r_[ratio, excess / np.maximum(np.add.reduceat(lever_h, seg)[ok] / seg_sizes[ok], 1e-12)]
    kappa = max(float(np.median(ratio)), 0.0) / sn**2
    res = fw.residuals(kappa)
    # a window's σ is never below the median window's: a window quiet by chance (a few
    # independent errors when they are correlated over seconds) would otherwise weigh as if its
    # luck were information, and the covariance claim it (error/σ up to 2 on simulated flights)
    sv_w = np.sqrt(np.add.reduceat(res[1] ** 2, starts) / sizes)
    sv = np.repeat(np.maximum(sv_w, np.median(sv_w)), sizes)
    out = [np.full(n, sn), np.maximum(sv, sn)]
    if d.heading:
        starts = d.segment_starts()
        sizes = np.diff(np.r_[starts, n])
        sh = np.sqrt(np.add.reduceat(res[2] ** 2, starts) / np.maximum(sizes - 1, 1))
        out.append(np.maximum(np.repeat(np.maximum(sh, np.median(sh)), sizes), sn))
    taus = tuple(correlation_time(r / s, d.seg) for r, s in zip(res, out, strict=True))
    sigma = tuple(s * math.sqrt(tau) for s, tau in zip(out, taus, strict=True))
    return (*sigma, np.full(n, kappa)), res, taus


#: a σ grown by less than this factor is not worth a note
_NOTE_FACTOR = 1.2


def _sigma_notes(taus: tuple[float, ...], grown_cal: float, grown_motor: float, heading: bool) -> tuple[str, ...]:
    """Why the stated σ is larger than the sensor's noise alone would give, in words (the
    report's ``sigma_notes``): errors correlated over τ samples (:func:`correlation_time`), and
    what the sandwich found beyond that (:func:`_sandwich`)."""
    notes = []
    names = ("norm", "vertical", "heading")[:3 if heading else 2]
    slow = [f"{name} {tau:.1f}" for name, tau in zip(names, taus, strict=False) if tau >= _NOTE_FACTOR**2]
    if slow:
        notes.append("errors correlated over several samples (τ: " + ", ".join(slow) + "): σ × √τ")
    grown = max(grown_cal, grown_motor)
    if grown >= _NOTE_FACTOR:
        notes.append(f"residuals the model does not explain (interference not linear in the current, "
                     f"a lagging current, attitude errors): σ up to × {grown:.1f} (sandwich)")
    return tuple(notes)


#: Sokal's window: the autocorrelations are summed up to the first lag M ≥ this many τ(M)
_SOKAL_C = 5.0
#: and never beyond this many lags
_MAX_LAG = 200
#: lags summed directly before the FFT is used (a window within them closes after a few products)
_DIRECT_LAGS = 24


def correlation_time(z: ArrayLike, group: ArrayLike | None = None) -> float:
    """Integrated autocorrelation time τ = 1 + 2 Σ_{k=1..M} ρ_k of the series ``z`` (≥ 1).

    ρ_k over the pairs k samples apart within one run of equal ``group`` (a heading segment: the
    gaps between them are stretches left out), M by Sokal's automatic window (the first
    M ≥ 5 τ(M)). n samples whose errors are correlated over τ carry the information of n/τ
    independent ones: a weighted least squares that treats them as independent is τ times too
    sure of itself, and leans on the equation whose errors come in stretches (an EKF's tilt
    error) as if they averaged out. τ is held at 1 for white errors (and for anti-correlated
    ones: no gain is claimed from them). Each run is followed by as many zeros as the longest
    lag (:data:`_MAX_LAG`, or the longest run) so no pair spans two; the sums of the first
    :data:`_DIRECT_LAGS` lags are direct products (the window of white or mildly correlated
    errors closes there), the rest from one FFT."""
    x = np.asarray(z, dtype=float).reshape(-1)
    n = len(x)
    run = np.zeros(n, dtype=np.int64) if group is None else np.r_[0, np.cumsum(np.diff(np.asarray(group)) != 0)]
    lags = min(_MAX_LAG, int(np.bincount(run).max()) - 1) if n else 0  # no pair is longer than a run
    c0 = _ss(x) / max(n, 1)
    if lags < 1 or not c0 > 0:
        return 1.0
    pos = np.arange(n) + lags * run
    size = 1 << int(pos[-1] + lags).bit_length()  # ≥ the padded length + lags: no circular wrap
    padded = np.zeros(size)
    padded[pos] = x
    lengths = np.bincount(run)
    pairs = np.maximum(lengths[:, None] - np.arange(1, lags + 1), 0).sum(axis=0)
    head = min(lags, _DIRECT_LAGS)
    end = int(pos[-1]) + 1
    sums = np.array([np.einsum("i,i->", padded[:end - k], padded[k:end]) for k in range(1, head + 1)])
    for part in (head, lags):  # the window found among the direct lags is the same as among all
        if part > head:
            sums = np.fft.irfft(np.abs(np.fft.rfft(padded)) ** 2, size)[1:lags + 1]
        rho = np.divide(sums, pairs[:part] * c0, out=np.zeros(part), where=pairs[:part] > 0)
        tau = 1.0 + 2.0 * np.cumsum(rho)
        window = np.flatnonzero(np.arange(1, part + 1) >= _SOKAL_C * tau)
        if len(window) or part == lags:
            break
    return max(float(tau[window[0] if len(window) else -1]), 1.0)


def _inliers(r: tuple[NDArray[np.float64], ...]) -> NDArray[np.bool_]:
    """A sample is an inlier when each of its equations is (median/MAD, :mod:`~gcs_magcal.fit.robust`)."""
    keep = np.ones(len(r[0]), dtype=bool)
    for res in r:
        keep &= inlier_mask(res, None, 1e-6)
    return keep


def _result(c: _Cand, x_all: NDArray, idx: NDArray, t: NDArray | None, motor_kind: str, note: str,
            h_ut: float, inc0: float, inc_std: float, excluded: dict[str, int]) -> AidedFitResult:
    p = c.problem
    b, a, k, inc = p.unpack(c.theta)
    ns = p.basis.shape[1]
    # FitResult's 9 × 9 order (b, A_xx, A_yy, A_zz, A_xy, A_xz, A_yz), then k: lift φ → A entries
    lift = np.zeros((12, p.n_params))
    lift[:3, :3] = np.eye(3)
    lift[3:9, 3:3 + ns] = p.basis
    if p.fit_motor:
        lift[9:, 3 + ns:6 + ns] = np.eye(3)
    cov12 = lift @ c.cov @ lift.T
    cal = Calibration(b, a, h_ut)
    mask_all = np.zeros(len(x_all), dtype=bool)
    mask_all[idx[c.mask]] = True
    t_used = np.zeros(int(c.mask.sum())) if t is None else t[c.mask]
    t_mean = float(np.mean(t_used)) if len(t_used) else 0.0
    y = np.einsum("ij,nj->ni", a, x_all[mask_all] - b - np.outer(t_used, k))
    mag = np.linalg.norm(y, axis=1) - h_ut
    inc_deg = math.degrees(inc)
    heading = quality.heading_error_deg(cal, cov12, inc_deg, motor_input=t_mean)
    comp = comp_std = k_out = k_std = cov_k = None
    if p.fit_motor:
        k_out, cov_k = k, cov12[9:, 9:]
        k_std = np.sqrt(np.maximum(np.diag(cov_k), 0.0))
        comp = -a @ k
        comp_std = np.sqrt(np.maximum(np.diag(a @ cov_k @ a.T), 0.0))
    inc_sd = math.degrees(math.sqrt(max(float(c.cov[-1, -1]), 0.0)))
    return AidedFitResult(
        calibration=cal,
        method="aided",
        model=p.model,
        residual_rms=float(np.sqrt(np.mean(mag**2))),
        offset_std=np.sqrt(np.maximum(np.diag(cov12)[:3], 0.0)),
        covariance=cov12[:9, :9],
        heading_error_deg=heading,
        inliers=mask_all,
        n_nonfinite=int(len(x_all) - len(idx)),
        noise_std=c.sigma,
        fitted_radius=h_ut / float(np.linalg.det(a)) ** (1.0 / 3.0),
        radius_held=True,
        worst_relative_std=c.worst_rel,
        iterations=c.iterations,
        motor_kind=motor_kind if p.fit_motor else None,
        motor_vector=k_out,
        motor_std=k_std,
        covariance_motor=cov_k,
        compensation=comp,
        compensation_std=comp_std,
        motor_note=note,
        mean_motor_input=t_mean,
        inclination_deg=inc_deg,
        inclination_std_deg=inc_sd,
        inclination_prior_deg=math.degrees(inc0),
        field_measured=inc_sd <= _MEASURED_RATIO * math.degrees(inc_std),
        excluded=dict(excluded),
        sigma_notes=c.sigma_notes,
        covariance_all=cov12,
    )

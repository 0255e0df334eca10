"""ArduPilot's onboard compass calibrator, written from the reference (ardupilot.md §1, §9).

Not derived from ``gcs_magcal.fit`` or ``gcs_magcal.firmware``: the tool's fit is judged
against this one, so they must not share a mistake.

Per compass (priority index k), :class:`CompassCalibrator` follows CompassCalibrator.cpp:

* Samples: raw body-frame field in mG (after COMPASS_ORIENT / AHRS_ORIENTATION, before any
  correction), stored as int16 ``round(8 · v)`` with the attitude as three int8 (roll, yaw ·
  127/π, pitch · 127/(π/2)). 300 of them. A sample closer than ``R · 2 sin(θ/2)`` to any
  stored one is refused, θ = ½ acos(cos A / (1 − cos A)), A = 4π/(3F) + π/3, F = 596, R the
  fitted radius (200 mG at the start): 22.0 mG in step one.
* Step one: at 300 samples, offset = −mean, then 10 sphere LM iterations on (r, o). No
  improvement (or NaN) → FAILED. Else thin the samples with the new radius and go to step two.
* Step two: back to 300 samples, then 15 sphere and 20 ellipsoid LM iterations (o, diag,
  offdiag, r held), residual ``r − |M(diag, offdiag) · (s + o)|``. Then fit_acceptable
  (150 < r < 950, |o_i| < COMPASS_OFFS_MAX, 0.2 < diag < 5, |offdiag| < 1, RMS ≤ tolerance:
  COMPASS_CAL_FIT for an external priority-0 compass, twice that otherwise), fix_radius
  (scale = WMM strength / r within [1/1.5, 1.5], else BAD_RADIUS) and calculate_orientation
  (variance of the earth-frame field per candidate rotation; confidence = second best / best;
  pass if best is the current one, else if confidence > 4 an external compass with
  COMPASS_AUTO_ROT ≥ 2 is re-oriented) → SUCCESS, else FAILED / BAD_ORIENTATION.
* LM (both fits): λ₀ = 1, factor 10; each iteration solves (JᵀJ + λI) and (JᵀJ + λ/10 I) and
  keeps the better one only if it improves the mean squared residual.
* completion_pct: 33.3 · n/300 in step one; 33.3 + 65.7 · (n − n₀)/(300 − n₀) in step two
  (n₀: samples kept by the thinning); 100 on SUCCESS; 0 otherwise. completion_mask: the
  80-section grid of M · (s + o) with the current fit (:mod:`gcs_magcal.sim.geodesic`).

:class:`OnboardCalibration` is AP_Compass_Calibration.cpp: the three MAV_CMDs, MAG_CAL_PROGRESS
(one per running compass per stream tick) and MAG_CAL_REPORT (one per finished compass per
tick, until accepted or cancelled), autosave, autoreboot, and the reboot-required flag set by
the first start (so arming is refused with "Compass calibrated requires reboot" until reboot).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.sim import geodesic
from gcs_magcal.sim.frames import SENSOR_ROTATIONS_DEG, sensor_rotation
from gcs_magcal.sim.outbox import Outbox
from gcs_magcal.sim.params import ParamStore
from gcs_magcal.sim.params_ardupilot import INDEX_NONE, param_value

NUM_SAMPLES = 300
SAVE_DELAY_S = 0.002  # PARAM_VALUE of a saved parameter follows the COMMAND_ACK (AP_Param's IO thread)
START_RADIUS_MG = 200.0
FIELD_RADIUS_MIN_MG, FIELD_RADIUS_MAX_MG = 150.0, 950.0
MIN_SCALE_FACTOR, MAX_SCALE_FACTOR = 1.0 / 1.5, 1.5
SPHERE_STEPS_ONE = 10
SPHERE_STEPS_TWO, TOTAL_STEPS_TWO = 15, 35
#: θ of accept_sample: the angular spacing of 300 samples on the sphere (6.30°)
_FACES = 2 * NUM_SAMPLES - 4
_A = 4.0 * math.pi / (3.0 * _FACES) + math.pi / 3.0
_THETA = 0.5 * math.acos(math.cos(_A) / (1.0 - math.cos(_A)))
MIN_DISTANCE_FACTOR = 2.0 * math.sin(_THETA / 2.0)

# MAG_CAL_STATUS wire values
NOT_STARTED, WAITING_TO_START, RUNNING_STEP_ONE, RUNNING_STEP_TWO = 0, 1, 2, 3
SUCCESS, FAILED, BAD_ORIENTATION, BAD_RADIUS = 4, 5, 6, 7
RUNNING = (WAITING_TO_START, RUNNING_STEP_ONE, RUNNING_STEP_TWO)
REPORTED = (SUCCESS, FAILED, BAD_ORIENTATION)  # send_mag_cal_report skips BAD_RADIUS
#: calculate_orientation skips 26/27 (duplicates of 10/14) and 41 (PITCH_7, too close to NONE)
_SKIPPED_ROTATIONS = frozenset({26, 27, 41})


def _soft_iron(diag: NDArray[np.float64], offdiag: NDArray[np.float64]) -> NDArray[np.float64]:
    d, o = diag, offdiag
    return np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]])


def _sphere_jacobian(samples: NDArray[np.float64], offset: NDArray[np.float64],
                     m: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """d res / d (r, o) with res = r − |M (s + o)|, and |M (s + o)|."""
    u = (samples + offset) @ m
    norm = np.linalg.norm(u, axis=1)
    jac = np.empty((len(samples), 4))
    jac[:, 0] = 1.0
    jac[:, 1:] = -(u @ m) / norm[:, None]
    return jac, norm


def _ellipsoid_jacobian(samples: NDArray[np.float64], offset: NDArray[np.float64],
                        m: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """d res / d (o, diag, offdiag) with res = r − |M (s + o)| (M symmetric)."""
    w = samples + offset
    u = w @ m
    norm = np.linalg.norm(u, axis=1)
    n = norm[:, None]
    jac = np.empty((len(samples), 9))
    jac[:, 0:3] = -(u @ m) / n
    jac[:, 3:6] = -(u * w) / n
    jac[:, 6] = -(u[:, 0] * w[:, 1] + u[:, 1] * w[:, 0]) / norm
    jac[:, 7] = -(u[:, 0] * w[:, 2] + u[:, 2] * w[:, 0]) / norm
    jac[:, 8] = -(u[:, 1] * w[:, 2] + u[:, 2] * w[:, 1]) / norm
    return jac, norm


@dataclass
class FitParams:
    radius: float = START_RADIUS_MG
    offset: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    diag: NDArray[np.float64] = field(default_factory=lambda: np.ones(3))
    offdiag: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    scale_factor: float = 0.0

    def matrix(self) -> NDArray[np.float64]:
        return _soft_iron(self.diag, self.offdiag)


def mean_sq_residual(samples: NDArray[np.float64], p: FitParams) -> float:
    """mean((r − |M (s + o)|)²), mG² (calc_mean_squared_residuals)."""
    res = p.radius - np.linalg.norm((samples + p.offset) @ p.matrix(), axis=1)
    return float(np.mean(res * res))


def _lm_choose(samples: NDArray[np.float64], current: FitParams, fitness: float, lam: list[float],
               candidates: list[FitParams]) -> tuple[FitParams, float]:
    """Keep the better of the λ and λ/10 steps if it improves the fit; adapt λ (factor 10)."""
    f1, f2 = (mean_sq_residual(samples, c) for c in candidates)
    if not (f1 < fitness or f2 < fitness):
        lam[0] *= 10.0
        return current, fitness
    if f2 < fitness and f2 < f1:
        lam[0] /= 10.0
        return candidates[1], f2
    return candidates[0], f1


def sphere_step(samples: NDArray[np.float64], p: FitParams, fitness: float,
                lam: list[float]) -> tuple[FitParams, float]:
    """One LM iteration on (r, o), M held (run_sphere_fit); returns the kept parameters and fitness."""
    jac, norm = _sphere_jacobian(samples, p.offset, p.matrix())
    res = p.radius - norm
    jtj, jtr = jac.T @ jac, jac.T @ res
    candidates = []
    for damping in (lam[0], lam[0] / 10.0):
        step = np.linalg.solve(jtj + damping * np.eye(4), jtr)
        candidates.append(FitParams(p.radius - step[0], p.offset - step[1:], p.diag.copy(), p.offdiag.copy()))
    return _lm_choose(samples, p, fitness, lam, candidates)


def ellipsoid_step(samples: NDArray[np.float64], p: FitParams, fitness: float,
                   lam: list[float]) -> tuple[FitParams, float]:
    """One LM iteration on (o, diag, offdiag), r held (run_ellipsoid_fit)."""
    jac, norm = _ellipsoid_jacobian(samples, p.offset, p.matrix())
    res = p.radius - norm
    jtj, jtr = jac.T @ jac, jac.T @ res
    candidates = []
    for damping in (lam[0], lam[0] / 10.0):
        step = np.linalg.solve(jtj + damping * np.eye(9), jtr)
        candidates.append(FitParams(p.radius, p.offset - step[0:3], p.diag - step[3:6], p.offdiag - step[6:9]))
    return _lm_choose(samples, p, fitness, lam, candidates)


@dataclass
class Report:
    """MAG_CAL_REPORT's content for one compass."""

    status: int
    fitness_mg: float
    offset_mg: NDArray[np.float64]
    diag: NDArray[np.float64]
    offdiag: NDArray[np.float64]
    scale_factor: float
    orientation_confidence: float
    old_orientation: int
    new_orientation: int


class CompassCalibrator:
    """One compass's CompassCalibrator (see the module docstring)."""

    def __init__(self, compass_idx: int, statustext: Callable[[int, str], None]) -> None:
        self.compass_idx = compass_idx
        self._statustext = statustext
        self.status = NOT_STARTED
        self.attempt = 0
        self._retry = False
        self._delay_s = 0.0
        self._start_s = 0.0
        self._offsets_max = 1800.0
        self._tolerance_mg = 16.0
        self._field_strength_mg = 0.0
        self._orientation = 0
        self._external = True
        self._check_orientation = False
        self._fix_orientation = False
        self._reset()

    # ------------------------------------------------------------------ control
    def start(self, *, now_s: float, retry: bool, delay_s: float, offsets_max: float, tolerance_mg: float,
              field_strength_mg: float, orientation: int, external: bool, auto_rot: int,
              fix_radius: bool = True) -> None:
        """``fix_radius`` False: a generation before the WMM scale factor (3.6; scale_factor stays 0)."""
        self._retry, self._delay_s, self._start_s = retry, delay_s, now_s
        self._offsets_max, self._tolerance_mg, self._field_strength_mg = offsets_max, tolerance_mg, field_strength_mg
        self._orientation = orientation if external else 0
        self._external = external
        self._check_orientation = auto_rot >= 1
        self._fix_orientation = auto_rot >= 2
        self._fix_radius_enabled = fix_radius
        self.attempt = 1
        self._reset()
        self.status = WAITING_TO_START

    def stop(self) -> None:
        self.status = NOT_STARTED
        self._reset()

    @property
    def running(self) -> bool:
        return self.status in RUNNING

    def _reset(self) -> None:
        self._samples = np.empty((0, 3))
        self._attitudes = np.empty((0, 3))
        self._params = FitParams()
        self._fitness = math.inf  # mean squared residual, mG²
        self._kept_after_thinning = 0
        self._mask = [0] * geodesic.MASK_BYTES
        self._report: Report | None = None
        self._new_orientation = self._orientation
        self._confidence = 0.0

    # ------------------------------------------------------------------ samples
    def new_sample(self, raw_body_mg: NDArray[np.float64], euler_rad: tuple[float, float, float], now_s: float) -> None:
        if self.status == WAITING_TO_START and now_s - self._start_s >= self._delay_s:
            self.status = RUNNING_STEP_ONE
        n = len(self._samples)
        if self.status not in (RUNNING_STEP_ONE, RUNNING_STEP_TWO) or n >= NUM_SAMPLES:
            return
        sample = np.array([max(-32767, min(32767, round(float(v) * 8.0))) / 8.0 for v in raw_body_mg])
        if n:
            min_distance = self._params.radius * MIN_DISTANCE_FACTOR
            d = self._samples - sample
            if float(np.einsum("ij,ij->i", d, d).min()) < min_distance * min_distance:
                return
        roll, pitch, yaw = euler_rad
        att = [max(-127, min(127, round(a * s))) for a, s in ((roll, 127 / math.pi), (pitch, 127 / (math.pi / 2)),
                                                              (yaw, 127 / math.pi))]
        self._samples = np.vstack([self._samples, sample])
        self._attitudes = np.vstack([self._attitudes, att])
        self._add_to_mask(sample[None, :])
        if len(self._samples) == NUM_SAMPLES:
            self._fit()

    def _add_to_mask(self, samples: NDArray[np.float64]) -> None:
        corrected = (samples + self._params.offset) @ self._params.matrix()
        for s in set(int(s) for s in geodesic.sections(corrected)) - {-1}:
            self._mask[s // 8] |= 1 << (s % 8)

    def _recompute_mask(self) -> None:
        self._mask = [0] * geodesic.MASK_BYTES
        if len(self._samples):
            self._add_to_mask(self._samples)

    # ------------------------------------------------------------------ fitting
    def _fit(self) -> None:
        if self.status == RUNNING_STEP_ONE:
            self._params.offset = -np.mean(self._samples, axis=0)
            initial = self._mse()
            self._fitness = initial
            lam = [1.0]
            for _ in range(SPHERE_STEPS_ONE):
                self._sphere_step(lam)
            if not math.isfinite(self._fitness) or self._fitness == initial:
                self._fail(FAILED)
                return
            self.status = RUNNING_STEP_TWO
            self._thin()
            return
        lam_sphere, lam_ellipsoid = [1.0], [1.0]
        self._fitness = self._mse()
        for _ in range(SPHERE_STEPS_TWO):
            self._sphere_step(lam_sphere)
        for _ in range(TOTAL_STEPS_TWO - SPHERE_STEPS_TWO):
            self._ellipsoid_step(lam_ellipsoid)
        if not self._fit_acceptable():
            self._fail(FAILED)
        elif (not self._fix_radius_enabled or self._fix_radius()) and self._calculate_orientation():
            self.status = SUCCESS
            self._report = self._make_report()
        # else: BAD_RADIUS / BAD_ORIENTATION already set

    def _mse(self) -> float:
        return mean_sq_residual(self._samples, self._params)

    def _sphere_step(self, lam: list[float]) -> None:
        self._params, self._fitness = sphere_step(self._samples, self._params, self._fitness, lam)
        self._recompute_mask()

    def _ellipsoid_step(self, lam: list[float]) -> None:
        self._params, self._fitness = ellipsoid_step(self._samples, self._params, self._fitness, lam)
        self._recompute_mask()

    def _thin(self) -> None:
        """Shuffle, then drop every sample that is now closer than the new spacing to a kept one."""
        rng = np.random.default_rng(len(self._samples) + self.attempt)
        order = rng.permutation(len(self._samples))
        samples, attitudes = self._samples[order], self._attitudes[order]
        min_distance = self._params.radius * MIN_DISTANCE_FACTOR
        keep: list[int] = []
        for i in range(len(samples)):
            if not keep or np.min(np.linalg.norm(samples[keep] - samples[i], axis=1)) >= min_distance:
                keep.append(i)
        self._samples, self._attitudes = samples[keep], attitudes[keep]
        self._kept_after_thinning = len(keep)
        self._recompute_mask()

    def _fit_acceptable(self) -> bool:
        p = self._params
        values = [p.radius, *p.offset, *p.diag, *p.offdiag, self._fitness]
        return (all(math.isfinite(v) for v in values)
                and FIELD_RADIUS_MIN_MG < p.radius < FIELD_RADIUS_MAX_MG
                and bool(np.all(np.abs(p.offset) < self._offsets_max))
                and bool(np.all((p.diag > 0.2) & (p.diag < 5.0)))
                and bool(np.all(np.abs(p.offdiag) < 1.0))
                and self._fitness <= self._tolerance_mg ** 2)

    def _fix_radius(self) -> bool:
        expected = self._field_strength_mg
        correction = expected / self._params.radius
        if not MIN_SCALE_FACTOR <= correction <= MAX_SCALE_FACTOR:
            self._statustext(mavlink.MAV_SEVERITY_ERROR, f"Mag({self.compass_idx}) bad radius "
                             f"{self._params.radius:.0f} expected {expected:.0f}")
            self.status = BAD_RADIUS
            return False
        self._params.scale_factor = correction
        return True

    def _earth_field_variance(self, rotation: int, dcms: NDArray[np.float64]) -> float:
        """Spread of the earth-frame field if the sensor were mounted with ``rotation``."""
        p = self._params
        relative = sensor_rotation(rotation) @ sensor_rotation(self._orientation).T
        body = ((self._samples + p.offset) @ p.matrix()) @ relative.T
        earth = np.einsum("nij,nj->ni", dcms, body)
        return float(np.mean(np.sum((earth - earth.mean(axis=0)) ** 2, axis=1)))

    def _attitude_dcms(self) -> NDArray[np.float64]:
        """Body → earth rotation Rz(yaw) · Ry(pitch) · Rx(roll) of each sample's int8-quantised attitude."""
        a = self._attitudes
        r, p, y = a[:, 0] * math.pi / 127, a[:, 1] * (math.pi / 2) / 127, a[:, 2] * math.pi / 127
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
        return np.stack([np.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy], axis=1),
                         np.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy], axis=1),
                         np.stack([-sp, sr * cp, cr * cp], axis=1)], axis=1)

    def _calculate_orientation(self) -> bool:
        self._new_orientation = self._orientation
        if not self._check_orientation:
            return True
        candidates = [r for r in sorted(SENSOR_ROTATIONS_DEG) if r not in _SKIPPED_ROTATIONS]
        dcms = self._attitude_dcms()
        variances = {r: self._earth_field_variance(r, dcms) for r in candidates}
        ranked = sorted(variances, key=variances.get)
        best = ranked[0]
        second = variances[ranked[1]]
        confidence = second / max(variances[best], 1e-9)
        self._confidence = confidence
        k = self.compass_idx
        if best == self._orientation:
            self._statustext(mavlink.MAV_SEVERITY_INFO, f"Mag({k}) good orientation: {best} {confidence:.1f}")
            return True
        if confidence <= 4.0:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL,
                             f"Mag({k}) bad orientation: {best}/{self._orientation} {confidence:.1f}")
            self.status = BAD_ORIENTATION
            self._report = self._make_report()
            return False
        if not self._external or not self._fix_orientation:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL,
                             f"Mag({k}) {'internal ' if not self._external else ''}bad orientation: "
                             f"{best} {confidence:.1f}")
            self.status = BAD_ORIENTATION
            self._report = self._make_report()
            return False
        # re-orient: rotate the samples and offsets into the new mounting, one more fit of each kind
        relative = sensor_rotation(best) @ sensor_rotation(self._orientation).T
        self._samples = self._samples @ relative.T
        self._params.offset = relative @ self._params.offset
        self._fitness = self._mse()
        self._sphere_step([1.0])
        self._ellipsoid_step([1.0])
        if not self._fit_acceptable():
            self.status = BAD_ORIENTATION
            self._report = self._make_report()
            return False
        self._statustext(mavlink.MAV_SEVERITY_INFO,
                         f"Mag({k}) new orientation: {best} was {self._orientation} {confidence:.1f}")
        self._new_orientation = best
        return True

    def _fail(self, status: int) -> None:
        if self._retry:
            self.attempt += 1
            self._reset()
            self.status = RUNNING_STEP_ONE
            return
        self.status = status
        self._report = self._make_report()

    def _make_report(self) -> Report:
        p = self._params
        fitness = math.sqrt(self._fitness) if math.isfinite(self._fitness) else float("nan")
        return Report(self.status, fitness, p.offset.copy(), p.diag.copy(), p.offdiag.copy(), p.scale_factor,
                      self._confidence, self._orientation, self._new_orientation)

    # ------------------------------------------------------------------ state
    @property
    def report(self) -> Report | None:
        """The result once finished (SUCCESS / FAILED / BAD_ORIENTATION / BAD_RADIUS), else None."""
        if self.status in REPORTED or self.status == BAD_RADIUS:
            return self._report or self._make_report()
        return None

    @property
    def completion_pct(self) -> int:
        n = len(self._samples)
        if self.status == RUNNING_STEP_ONE:
            pct = 33.3 * n / NUM_SAMPLES
        elif self.status == RUNNING_STEP_TWO:
            n0 = self._kept_after_thinning
            pct = 33.3 + 65.7 * (n - n0) / max(1, NUM_SAMPLES - n0)
        elif self.status == SUCCESS:
            pct = 100.0
        else:
            pct = 0.0
        return int(pct)

    @property
    def completion_mask(self) -> list[int]:
        return list(self._mask)


class OnboardCalibration:
    """AP_Compass_Calibration: commands, streams, saving and the reboot-required flag.

    ``has_scale`` / ``has_orientation_check`` describe the firmware generation (3.6 has no
    COMPASS_SCALE, no WMM scale factor and no orientation check); DIA/ODI are saved where the
    parameters exist.
    """

    def __init__(self, store: ParamStore, n_compasses: int, *, suffixes: Sequence[str], extern_names: Sequence[str],
                 field_strength_mg: float, has_scale: bool = True, has_orientation_check: bool = True) -> None:
        self.store = store
        self.n_compasses = n_compasses
        self.suffixes = tuple(suffixes)
        self.extern_names = tuple(extern_names)
        self.field_strength_mg = field_strength_mg
        self.has_scale = has_scale
        self.has_orientation_check = has_orientation_check
        self.calibrators: list[CompassCalibrator | None] = [None] * n_compasses
        self.saved = [False] * n_compasses
        self.autosave = False
        self.autoreboot = False
        self.requires_reboot = False
        self._has_run = False
        self._progress_next = 0
        self._report_next = 0

    # ------------------------------------------------------------------ commands
    def handle_command(self, msg: Any, out: Outbox, *, now_s: float, armed: bool, healthy: Sequence[bool],
                       device_ids: Sequence[int]) -> int | None:
        """DO_START / ACCEPT / CANCEL_MAG_CAL (handle_mag_cal_command); None if not one of them."""
        cmd = msg.command
        if cmd not in (mavlink.MAV_CMD_DO_START_MAG_CAL, mavlink.MAV_CMD_DO_ACCEPT_MAG_CAL,
                       mavlink.MAV_CMD_DO_CANCEL_MAG_CAL):
            return None
        if not 0 <= msg.param1 <= 255:
            return mavlink.MAV_RESULT_FAILED
        mask = int(msg.param1)
        if cmd == mavlink.MAV_CMD_DO_START_MAG_CAL:
            if armed:
                out.statustext(mavlink.MAV_SEVERITY_NOTICE, "Disarm to allow compass calibration")
                return mavlink.MAV_RESULT_FAILED
            ok = self._start(mask, out, now_s=now_s, healthy=healthy, retry=msg.param2 != 0,
                             autosave=msg.param3 != 0, delay_s=float(msg.param4), autoreboot=msg.param5 != 0)
            return mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED
        if cmd == mavlink.MAV_CMD_DO_ACCEPT_MAG_CAL:
            ok = self._accept_mask(mask or 0xFF, out, device_ids)
            return mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED
        self._cancel_mask(mask or 0xFF)
        return mavlink.MAV_RESULT_ACCEPTED

    def _start(self, mask: int, out: Outbox, *, now_s: float, healthy: Sequence[bool], retry: bool, autosave: bool,
               delay_s: float, autoreboot: bool) -> bool:
        self.autosave, self.autoreboot = autosave, autoreboot
        chosen = [k for k in range(self.n_compasses) if mask == 0 or mask & (1 << k)]
        if mask and any(k >= self.n_compasses for k in range(8) if mask & (1 << k)):
            return False
        started = False
        for k in chosen:
            if not self._start_one(k, out, now_s=now_s, healthy=healthy[k], retry=retry, delay_s=delay_s):
                if mask:  # an explicit mask: all or nothing
                    self._cancel_mask(mask)
                    return False
                continue
            started = True
        if started:
            # disable compass learning for the calibration and after it (sent even if unchanged)
            self.store.store("COMPASS_LEARN", 0)
            out.broadcast_later(param_value(self.store, "COMPASS_LEARN", INDEX_NONE), SAVE_DELAY_S)
        return started

    def _start_one(self, k: int, out: Outbox, *, now_s: float, healthy: bool, retry: bool, delay_s: float) -> bool:
        v = self.store.values
        sfx = self.suffixes[k]
        if not healthy or int(v[f"COMPASS_USE{sfx}"]) == 0:
            return False
        cal = self.calibrators[k]
        if cal is None:
            cal = self.calibrators[k] = CompassCalibrator(k, out.statustext)
        cal._statustext = out.statustext
        external = int(v[self.extern_names[k]]) != 0
        tolerance = float(v["COMPASS_CAL_FIT"]) * (1.0 if k == 0 and external else 2.0)
        auto_rot = int(v.get("COMPASS_AUTO_ROT", 0)) if self.has_orientation_check else 0
        cal.start(now_s=now_s, retry=retry, delay_s=delay_s, offsets_max=float(v.get("COMPASS_OFFS_MAX", 1800)),
                  tolerance_mg=tolerance, field_strength_mg=self.field_strength_mg,
                  orientation=int(v[f"COMPASS_ORIENT{sfx}"]), external=external, auto_rot=auto_rot,
                  fix_radius=self.has_scale)
        self.saved[k] = False
        self.requires_reboot = True
        return True

    def _accept_mask(self, mask: int, out: Outbox, device_ids: Sequence[int]) -> bool:
        ok = True
        for k, cal in enumerate(self.calibrators):
            if cal is None or not mask & (1 << k):
                continue
            if not self._accept(k, out, device_ids):
                ok = False
            cal.stop()
        return ok

    def _accept(self, k: int, out: Outbox, device_ids: Sequence[int]) -> bool:
        """_accept_calibration: save OFS (set_and_save_offsets, which saves COMPASS_DEV_IDn too),
        DIA, ODI, SCALE and a changed ORIENT; PARAM_VALUE for each, sent even when unchanged."""
        cal = self.calibrators[k]
        if cal is None:
            return False
        if self.saved[k] or cal.status == NOT_STARTED:
            return True
        report = cal.report
        if cal.status != SUCCESS or report is None:
            return False
        self.saved[k] = True
        sfx = self.suffixes[k]
        self._save([(f"COMPASS_OFS{sfx}_{ax}", v) for ax, v in zip("XYZ", report.offset_mg, strict=True)]
                   + [(f"COMPASS_DEV_ID{sfx}", device_ids[k])], out)
        if f"COMPASS_DIA{sfx}_X" in self.store:
            self._save([(f"COMPASS_DIA{sfx}_{ax}", v) for ax, v in zip("XYZ", report.diag, strict=True)]
                       + [(f"COMPASS_ODI{sfx}_{ax}", v) for ax, v in zip("XYZ", report.offdiag, strict=True)], out)
        if self.has_scale and f"COMPASS_SCALE{sfx}" in self.store:
            self._save([(f"COMPASS_SCALE{sfx}", report.scale_factor)], out)
        if report.new_orientation != report.old_orientation:
            self._save([(f"COMPASS_ORIENT{sfx}", report.new_orientation)], out)
        return True

    def _save(self, values: list[tuple[str, float]], out: Outbox) -> None:
        for name, value in values:
            self.store.store(name, float(np.float32(value)))
            out.broadcast_later(param_value(self.store, name, INDEX_NONE), SAVE_DELAY_S)

    def _cancel_mask(self, mask: int) -> None:
        for k, cal in enumerate(self.calibrators):
            if cal is not None and mask & (1 << k):
                self.saved[k] = False
                cal.stop()

    # ------------------------------------------------------------------ per tick
    def running(self) -> bool:
        return any(cal is not None and cal.running for cal in self.calibrators)

    def feed(self, k: int, raw_body_mg: NDArray[np.float64], euler_rad: tuple[float, float, float],
             now_s: float) -> None:
        cal = self.calibrators[k] if k < len(self.calibrators) else None
        if cal is not None and cal.running:
            cal.new_sample(raw_body_mg, euler_rad, now_s)

    def update(self, out: Outbox, device_ids: Sequence[int]) -> bool:
        """Autosave what succeeded; True when an autoreboot is due (cal_update)."""
        for k, cal in enumerate(self.calibrators):
            if cal is not None and not cal.running and self.autosave and not self.saved[k] and cal.status == SUCCESS:
                self._accept(k, out, device_ids)
        if self.running():
            self._has_run = True
            return False
        if self._has_run and self.autoreboot:
            self._has_run = False
            return True
        return False

    def cal_mask(self) -> int:
        return sum(1 << k for k, cal in enumerate(self.calibrators) if cal is not None and cal.status != NOT_STARTED)

    def progress_messages(self) -> list[Any]:
        """MAG_CAL_PROGRESS for each running compass, from a rotating start (send_mag_cal_progress)."""
        out = []
        n = self.n_compasses
        for i in range(n):
            k = (self._progress_next + 1 + i) % n
            cal = self.calibrators[k]
            if cal is not None and cal.running:
                out.append(mavlink.MAVLink_mag_cal_progress_message(k, self.cal_mask(), cal.status, cal.attempt,
                                                                    cal.completion_pct, cal.completion_mask,
                                                                    0.0, 0.0, 0.0))
        if out:
            self._progress_next = out[-1].compass_id
        return out

    def report_messages(self) -> list[Any]:
        """MAG_CAL_REPORT for each finished compass (SUCCESS, FAILED, BAD_ORIENTATION)."""
        out = []
        n = self.n_compasses
        for i in range(n):
            k = (self._report_next + 1 + i) % n
            cal = self.calibrators[k]
            report = cal.report if cal is not None else None
            if report is None or report.status not in REPORTED:
                continue
            extras = ((report.orientation_confidence, report.old_orientation, report.new_orientation,
                       report.scale_factor) if self.has_orientation_check else (0.0, 0, 0, 0.0))
            out.append(mavlink.MAVLink_mag_cal_report_message(
                k, self.cal_mask(), report.status, int(self.saved[k]), report.fitness_mg, *map(float, report.offset_mg),
                *map(float, report.diag), *map(float, report.offdiag), *extras))
        if out:
            self._report_next = out[-1].compass_id
        return out

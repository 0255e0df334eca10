"""What a real log does to a fit's samples: simulated sessions logged as firmware logs hold them.

For the calibration-σ benchmark and tests. The vehicle's motion is simulated at a compass
driver's rate (:data:`DRIVER_RATE_HZ`) and the streams are then *logged*, each with what a real
log does to it (from the physics of the sensors and of the logging, not from firmware code):

* **magnetometer** ``raw = A⁻¹ Rᵀ B + b + k I + k₂ I²/I_ref + e`` per driver reading: the
  interference is not exactly linear in the current (``quadratic`` = |k₂|/|k|: wiring near
  magnetised parts, ESC saturation); logged at ``mag_rate_hz`` as the mean of the driver readings
  since the previous value when ``averaged`` (ArduPilot reads its compass at 10 Hz and logs the
  mean of about ten readings), stamped at the read time; quantised to ``quantum_ut`` (0.1 µT: the
  int16 mG of RAW_IMU and MAG).
* **attitude** logged at ``attitude_rate_hz`` with an EKF's tilt error: per axis a first-order
  Gauss–Markov process (``tilt_error_deg`` stationary σ, ``tilt_corr_s`` correlation time: after
  an acceleration an EKF's tilt wanders for seconds) plus ``tilt_white_deg`` white noise; its
  time stamps ``clock_skew_s`` late against the compass's (two clocks, or a buffered stream).
* **current** read at ``current_rate_hz`` and held, through a first-order low-pass of time
  constant ``current_lag_s`` (the sensor's filter) with ``current_noise_a`` white noise.
* **gyros**: the heading they integrate (never the compass), with a constant rate bias and a
  random walk (as an IMU's).

Nothing here touches a vehicle; :mod:`gcs_magcal.fit.synthetic` holds the plain, noise-only model.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.attitude import q_from_euler, q_to_matrices

#: the compass driver's reading rate the motion is simulated at (Hz)
DRIVER_RATE_HZ = 100.0


@dataclass(frozen=True)
class LogEffects:
    """What one kind of log does to its streams (see the module)."""

    name: str
    mag_rate_hz: float = 10.0
    averaged: bool = True
    quantum_ut: float = 0.1
    attitude_rate_hz: float = 10.0
    tilt_error_deg: float = 0.3
    tilt_corr_s: float = 3.0
    tilt_white_deg: float = 0.1
    clock_skew_s: float = 0.02
    current_rate_hz: float = 10.0
    current_lag_s: float = 0.1
    current_noise_a: float = 0.3
    quadratic: float = 0.03
    gyro_bias_deg_s: float = 0.2
    gyro_walk_deg_rt_s: float = 0.05
    #: the delay the tool assumes between a logged compass value's stamp and the field it holds
    averaging_delay_s: float = 0.05

    def ideal(self) -> LogEffects:
        """The same rates without the effects: white noise only, exact clocks, a linear motor term."""
        return replace(self, name=self.name + " (ideal)", tilt_error_deg=0.0, tilt_white_deg=0.1,
                       clock_skew_s=0.0, current_lag_s=0.0, current_noise_a=0.0, quadratic=0.0,
                       averaged=False, quantum_ut=0.0, averaging_delay_s=0.0)


#: ArduPilot DataFlash: MAG, ATT and BAT rows at 10 Hz, all on the boot clock
ARDUPILOT_DATAFLASH = LogEffects("ArduPilot DataFlash")
#: ArduPilot tlog: RAW_IMU repeats the 10 Hz value at 20 Hz (repeats dropped), ATTITUDE 10 Hz,
#: SYS_STATUS current at 2 Hz stamped by the ground's clock (no boot time in the message)
ARDUPILOT_TLOG = LogEffects("ArduPilot tlog", current_rate_hz=2.0, clock_skew_s=0.03)
#: PX4 tlog: HIGHRES_IMU at 50 Hz (each reading, float gauss), ATTITUDE 50 Hz, BATTERY_STATUS 2 Hz
PX4_TLOG = LogEffects("PX4 tlog", mag_rate_hz=50.0, averaged=False, quantum_ut=0.0, attitude_rate_hz=50.0,
                      current_rate_hz=2.0, clock_skew_s=0.01, averaging_delay_s=0.0)
LOGS = (ARDUPILOT_DATAFLASH, ARDUPILOT_TLOG, PX4_TLOG)


@dataclass
class Truth:
    """The sensor's truth: raw = A⁻¹ h + b + k I + k₂ I²/I_ref (µT, µT/A)."""

    offset_ut: NDArray[np.float64]
    matrix: NDArray[np.float64]
    motor_ut_per_a: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    motor_quadratic_ut: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    reference_current_a: float = 30.0


@dataclass
class LoggedSession:
    """The logged streams of one session (times in s on the compass's clock) and its truth."""

    mag_t: NDArray[np.float64]
    raw_ut: NDArray[np.float64]  # (N, 3)
    att_t: NDArray[np.float64]
    roll: NDArray[np.float64]
    pitch: NDArray[np.float64]
    cur_t: NDArray[np.float64]
    current_a: NDArray[np.float64]
    heading_t: NDArray[np.float64]
    gyro_heading: NDArray[np.float64]  # rad, up to a constant
    truth: Truth
    noise_ut: float


def random_truth(rng: np.random.Generator, *, soft_iron: float = 0.05, offset_ut: float = 30.0,
                 motor_ut_per_a: tuple[float, float] = (0.5, 2.0), quadratic: float = 0.0) -> Truth:
    """A soft iron within ±``soft_iron``, offsets within ±``offset_ut`` and a motor vector of a
    size within ``motor_ut_per_a`` (0 for none); its quadratic part ``quadratic`` × its size."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    a = (q * (1 + rng.uniform(-soft_iron, soft_iron, 3))) @ q.T
    k = rng.normal(size=3)
    k *= rng.uniform(*motor_ut_per_a) / np.linalg.norm(k)
    k2 = rng.normal(size=3)
    k2 *= quadratic * np.linalg.norm(k) / np.linalg.norm(k2)
    return Truth(rng.uniform(-offset_ut, offset_ut, 3), a, k, k2)


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, std: float, corr_s: float) -> NDArray[np.float64]:
    """A stationary first-order Gauss–Markov series: x' = φ x + √(1 − φ²) σ w, φ = exp(−dt/τ)."""
    if std == 0.0:
        return np.zeros(n)
    phi = float(np.exp(-dt_s / corr_s)) if corr_s > 0 else 0.0
    w = rng.standard_normal(n) * std * np.sqrt(1 - phi**2)
    w[0] = rng.standard_normal() * std
    from scipy.signal import lfilter

    return lfilter([1.0], [1.0, -phi], w)


def _low_pass(x: NDArray[np.float64], dt_s: float, tau_s: float) -> NDArray[np.float64]:
    if tau_s <= 0:
        return x.copy()
    from scipy.signal import lfilter

    alpha = 1.0 - float(np.exp(-dt_s / tau_s))
    y, _ = lfilter([alpha], [1.0, alpha - 1.0], x, zi=[x[0] * (1 - alpha)])
    return y


def _every(t: NDArray[np.float64], rate_hz: float, rng: np.random.Generator) -> NDArray[np.int64]:
    """Indices of driver readings at which a stream of ``rate_hz`` is logged (a random phase)."""
    step = max(1, round(DRIVER_RATE_HZ / rate_hz))
    return np.arange(int(rng.integers(step)), len(t), step)


def log_session(rng: np.random.Generator, effects: LogEffects, time_s: NDArray[np.float64],
                roll: NDArray[np.float64], pitch: NDArray[np.float64], yaw: NDArray[np.float64],
                current_a: NDArray[np.float64], field_ned_ut: NDArray[np.float64], truth: Truth,
                noise_ut: float) -> LoggedSession:
    """Log a motion given at :data:`DRIVER_RATE_HZ` (true attitude, rad; true current, A) as
    ``effects`` says (see the module)."""
    n = len(time_s)
    dt = 1.0 / DRIVER_RATE_HZ
    rot = q_to_matrices(q_from_euler(roll, pitch, yaw))
    h = np.einsum("nji,j->ni", rot, field_ned_ut)
    interference = np.outer(current_a, truth.motor_ut_per_a) + np.outer(
        (current_a / truth.reference_current_a) ** 2 * truth.reference_current_a, truth.motor_quadratic_ut)
    raw = np.linalg.solve(truth.matrix, h.T).T + truth.offset_ut + interference
    raw += rng.normal(scale=noise_ut, size=raw.shape)
    mi = _every(time_s, effects.mag_rate_hz, rng)
    if effects.averaged:  # the mean of the readings since the previous logged value
        step = max(1, round(DRIVER_RATE_HZ / effects.mag_rate_hz))
        csum = np.cumsum(np.vstack([np.zeros(3), raw]), axis=0)
        lo = np.maximum(mi + 1 - step, 0)
        mag = (csum[mi + 1] - csum[lo]) / (mi + 1 - lo)[:, None]
    else:
        mag = raw[mi]
    if effects.quantum_ut > 0:
        mag = np.round(mag / effects.quantum_ut) * effects.quantum_ut
    ai = _every(time_s, effects.attitude_rate_hz, rng)
    tilt = [gauss_markov(rng, n, dt, np.radians(effects.tilt_error_deg), effects.tilt_corr_s) for _ in range(2)]
    white = np.radians(effects.tilt_white_deg)
    att_roll = roll[ai] + tilt[0][ai] + white * rng.standard_normal(len(ai))
    att_pitch = pitch[ai] + tilt[1][ai] + white * rng.standard_normal(len(ai))
    ci = _every(time_s, effects.current_rate_hz, rng)
    sensed = _low_pass(current_a, dt, effects.current_lag_s)[ci]
    sensed += effects.current_noise_a * rng.standard_normal(len(ci))
    bias = np.radians(rng.uniform(-effects.gyro_bias_deg_s, effects.gyro_bias_deg_s))
    walk = np.cumsum(np.radians(effects.gyro_walk_deg_rt_s) * np.sqrt(dt) * rng.standard_normal(n))
    gyro = rng.uniform(-np.pi, np.pi) + np.unwrap(yaw) + bias * (time_s - time_s[0]) + walk
    return LoggedSession(time_s[mi], mag, time_s[ai] + effects.clock_skew_s, att_roll, att_pitch, time_s[ci],
                         sensed, time_s[ai] + effects.clock_skew_s, gyro[ai], truth, noise_ut)


def smooth_flight(rng: np.random.Generator, duration_s: float = 180.0, hover_current_a: float = 28.0,
                  gust_deg: float = 1.5, gust_corr_s: float = 1.0) -> dict[str, NDArray[np.float64]]:
    """:func:`gcs_magcal.fit.synthetic.flight_history` at :data:`DRIVER_RATE_HZ` with its white
    gusts replaced by smooth ones (Gauss–Markov, ``gust_corr_s``): a real airframe's attitude
    cannot jump by degrees between two 10 ms readings. Current follows thrust."""
    from gcs_magcal.fit import synthetic as syn

    f = syn.flight_history(np.random.default_rng(rng.integers(2**32)), duration_s, DRIVER_RATE_HZ, hover_current_a)
    n = len(f["time_s"])
    kernel = np.ones(int(DRIVER_RATE_HZ)) / DRIVER_RATE_HZ  # 1 s: the schedule's steps and the white gusts out
    dt = 1.0 / DRIVER_RATE_HZ
    out = dict(f)
    for key in ("roll", "pitch"):
        # an airframe's angle is the integral of its rate: a Gauss–Markov series low-passed again
        # over the same time (smooth, so a 10 Hz log's linear interpolation of it errs by ~0.01°)
        gust = _low_pass(gauss_markov(rng, n, dt, 1.0, gust_corr_s), dt, gust_corr_s)
        out[key] = np.convolve(f[key], kernel, mode="same") + np.radians(gust_deg) * gust / np.std(gust)
    out["yaw"] = np.convolve(np.unwrap(f["yaw"]), kernel, mode="same")
    thrust = np.convolve(f["current_a"], kernel, mode="same")
    out["current_a"] = thrust * (1 + 0.03 * gauss_markov(rng, n, dt, 1.0, 0.5))
    edge = int(DRIVER_RATE_HZ)  # the convolution's edges
    return {k: v[edge:-edge] for k, v in out.items()}


def rotation_motion(rng: np.random.Generator, duration_s: float, rate_dps: float = 60.0,
                    max_tilt_deg: float | None = None, segment_s: float = 6.0) -> dict[str, NDArray[np.float64]]:
    """A hand-turned session at :data:`DRIVER_RATE_HZ`: a tumble (``max_tilt_deg`` None: spins at
    ``rate_dps`` about a new random axis every ``segment_s``) or a heavy vehicle's (yaw at
    ``rate_dps`` with the tilt swept up to ``max_tilt_deg`` about a slowly turning axis)."""
    n = int(duration_s * DRIVER_RATE_HZ)
    t = np.arange(n) / DRIVER_RATE_HZ
    if max_tilt_deg is not None:
        yaw = np.radians(rate_dps) * t
        tilt = np.radians(max_tilt_deg) * np.sin(2 * np.pi * t / (2.7 * segment_s)) ** 2
        az = 2 * np.pi * t / (5.3 * segment_s) + rng.uniform(0, 2 * np.pi)
        return {"time_s": t, "roll": tilt * np.cos(az), "pitch": tilt * np.sin(az), "yaw": yaw,
                "current_a": np.zeros(n)}
    from gcs_magcal.attitude import q_from_axis_angle, q_mul

    q = np.empty((n, 4))
    cur = np.array([1.0, 0, 0, 0])
    per = int(segment_s * DRIVER_RATE_HZ)
    step_rad = np.radians(rate_dps) / DRIVER_RATE_HZ
    for s in range(0, n, per):
        axis = rng.normal(size=3)
        dq = q_from_axis_angle(axis / np.linalg.norm(axis), step_rad)
        for i in range(s, min(n, s + per)):
            cur = q_mul(cur, dq)
            q[i] = cur
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return {"time_s": t, "roll": roll, "pitch": pitch, "yaw": yaw, "current_a": np.zeros(n)}

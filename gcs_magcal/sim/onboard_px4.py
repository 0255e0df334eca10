"""PX4's onboard magnetometer calibration (commander mag_calibration), from the reference
(px4-gcs-peers.md §1, and the protocol recorded on a real PX4 in datasets/px4-sitl/README.md).

Not derived from ``gcs_magcal.fit`` or ``gcs_magcal.firmware``.

* Start: COMMAND_LONG MAV_CMD_PREFLIGHT_CALIBRATION (241) with param2 = 1 → ACK ACCEPTED,
  ``[cal] calibration started: 2 mag``, ``[cal] pending: back front left right up down``,
  ``[cal] hold vehicle still on a pending side``; HEARTBEAT system_status CALIBRATING.
* Per side (the sides of CAL_MAG_SIDES, default 63): the accelerometer must stay still
  (a pure turn about the vertical is "still" to it) → ``[cal] detected rest position, hold
  still...``; 0.5 s later ``[cal] <side> orientation detected`` (sent twice) and
  ``[cal] Rotate vehicle``. A side already done gives ``[cal] <side> side already completed``.
  Then the integrated gyro must reach 0.5 rad on some axis within 35 s, else CRITICAL
  ``Failed: This calibration requires rotation.`` (no prefix; the side is still sampled, then
  the calibration fails). Sampling: up to 40 samples or 7 s; a sample closer than
  |5.4 R / √N| / 3 (R the field strength in gauss, N = sides · 40) to an earlier one is refused,
  all magnetometers in lockstep; ``[cal] <side> side calibration: progress <p>`` when p =
  done · ⌊100/sides⌋ + ⌊⌊100/sides⌋ · n/40⌋ grows; ``[cal] <side> side done, rotate to a
  different side`` and ``[cal] progress <p>``.
* Fit per magnetometer: sphere LM (r, o), then ellipsoid LM (o, S) with r held, residual
  r − ‖S (x − o)‖, gauss, sensor frame (the shared LM steps of :mod:`onboard_ardupilot`, which
  fit M (x + o'), so o = −o'). Accepted when 0.2 ≤ r < 0.7 G, every diagonal > 0 and all finite;
  saved into slot n = the uORB instance (the index is forced during onboard calibration; a
  stale slot with the same device id is cleared): CAL_MAGn_ID, PRIO, ROT (−1 internal), OFF,
  SCALE, ODIAG. Then ``[cal] calibration done: mag`` — else CRITICAL ``[cal] calibration
  failed: mag``.
* Cancel: a 241 with params 1–6 all 0 while running → ACK ACCEPTED, CRITICAL ``[cal]
  calibration cancelled``, and 8 ms later the commander's ACK TEMPORARILY_REJECTED. With no
  calibration running the same command gets one ACK ACCEPTED and nothing else. Any other 241
  while running: ``command denied during calibration: 241`` and DENIED.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.sim.onboard_ardupilot import FitParams, ellipsoid_step, mean_sq_residual, sphere_step
from gcs_magcal.sim.outbox import Outbox
from gcs_magcal.sim.params import ParamStore

GRAVITY_M_S2 = 9.80665
POINTS_PER_SIDE = 40
SIDE_DURATION_S = 7.0
ROTATION_GATE_RAD = 0.5
ROTATION_DEADLINE_S = 5 * SIDE_DURATION_S
DETECT_TIMEOUT_S = 90.0
STILL_S = 1.8  # observed: "hold still" → "detected rest position" (EMA settling + 0.5 s lenient still time)
REST_TO_ORIENTATION_S = 0.5
STILL_ACCEL_M_S2 = 0.75  # 3 × normal_still_thr (0.25), the lenient threshold used for the magnetometer
ACCEL_ERR_M_S2 = 5.0
LM_ITERATIONS = 100
CANCEL_SECOND_ACK_S = 0.008
#: detect_orientation_str order; bit i of CAL_MAG_SIDES
SIDES = ("back", "front", "left", "right", "up", "down")

IDLE, STARTING, DETECTING, ROTATING, SAMPLING = "idle", "starting", "detecting", "rotating", "sampling"


def side_of(accel_body_m_s2: NDArray[np.float64]) -> int | None:
    """Which side is down, from the specific force (level: z = −g → "down", i.e. right side up)."""
    a = accel_body_m_s2
    g = GRAVITY_M_S2
    checks = ((0, +g, 0), (0, -g, 1), (1, +g, 2), (1, -g, 3), (2, +g, 4), (2, -g, 5))
    for axis, value, side in checks:
        others = [a[j] for j in range(3) if j != axis]
        if abs(a[axis] - value) < ACCEL_ERR_M_S2 and all(abs(o) < ACCEL_ERR_M_S2 for o in others):
            return side
    return None


@dataclass
class _Text:
    at_s: float
    severity: int
    text: str


class PX4MagCalibration:
    """The calibration worker: one per vehicle, all magnetometers together."""

    def __init__(self, store: ParamStore, device_ids: Sequence[int], externals: Sequence[bool],
                 field_strength_g: float) -> None:
        self.store = store
        self.device_ids = list(device_ids)
        self.externals = list(externals)
        self.field_strength_g = field_strength_g
        self.state = IDLE
        self._texts: deque[_Text] = deque()
        self._ended_s = -math.inf

    # ------------------------------------------------------------------ commands
    @property
    def running(self) -> bool:
        return self.state != IDLE

    def calibrating_status(self, now_s: float) -> bool:
        """HEARTBEAT system_status CALIBRATING: while running and about 1 s after."""
        return self.running or now_s - self._ended_s < 1.0

    def handle_command(self, msg: Any, out: Outbox, *, now_s: float, armed: bool) -> int:
        """MAV_CMD_PREFLIGHT_CALIBRATION; the first COMMAND_ACK's result (a second may be queued)."""
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6]
        if self.running:
            if not any(params):
                self._texts.clear()
                self._say(now_s, 0.001, mavlink.MAV_SEVERITY_CRITICAL, "[cal] calibration cancelled")  # after the ACK
                self._end(now_s)
                out.reply_later(mavlink.MAVLink_command_ack_message(
                    msg.command, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0, msg.get_srcSystem(),
                    msg.get_srcComponent()), CANCEL_SECOND_ACK_S)
                return mavlink.MAV_RESULT_ACCEPTED
            out.statustext(mavlink.MAV_SEVERITY_CRITICAL, "command denied during calibration: 241")
            return mavlink.MAV_RESULT_DENIED
        if not any(params):  # "RC calibration ended": accepted, nothing happens
            return mavlink.MAV_RESULT_ACCEPTED
        if int(msg.param2) != 1 or any(params[i] for i in (0, 2, 3, 4, 5)):
            return mavlink.MAV_RESULT_UNSUPPORTED  # other sensors are not simulated
        if armed:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self._start(now_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def _start(self, now_s: float) -> None:
        mask = int(self.store.values.get("CAL_MAG_SIDES", 63)) or 63
        self._sides = [i for i in range(6) if mask & (1 << i)]
        self._done: list[int] = []
        self._samples: list[list[NDArray[np.float64]]] = [[] for _ in self.device_ids]
        points = len(self._sides) * POINTS_PER_SIDE
        self._min_distance_g = abs(5.4 * self.field_strength_g / math.sqrt(points)) / 3.0
        self._last_progress = 0
        self.state = STARTING
        self._say(now_s, 0.0, mavlink.MAV_SEVERITY_INFO, "[cal] calibration started: 2 mag")
        self._prompt(now_s + 0.05)

    def _prompt(self, at_s: float) -> None:
        pending = " ".join(SIDES[i] for i in self._sides if i not in self._done)
        self._say(at_s, 0.0, mavlink.MAV_SEVERITY_INFO, f"[cal] pending: {pending}")
        self._say(at_s, 0.05, mavlink.MAV_SEVERITY_INFO, "[cal] hold vehicle still on a pending side")
        self._detect_from_s = at_s + 0.05
        self._detect_deadline_s = self._detect_from_s + DETECT_TIMEOUT_S
        self._still_since_s: float | None = None
        self._still_accel: NDArray[np.float64] | None = None
        self._rest_at_s: float | None = None
        self.state = DETECTING

    def _say(self, base_s: float, delay_s: float, severity: int, text: str) -> None:
        self._texts.append(_Text(base_s + delay_s, severity, text))

    def _end(self, now_s: float) -> None:
        self.state = IDLE
        self._ended_s = now_s

    # ------------------------------------------------------------------ per sample
    def tick(self, now_s: float, accel_body_m_s2: NDArray[np.float64], rate_body_rad_s: NDArray[np.float64],
             dt_s: float, raw_gauss: Sequence[NDArray[np.float64]], out: Outbox) -> list[str]:
        """Advance with one sample of every magnetometer; returns the parameter names saved."""
        saved: list[str] = []
        if self.state == DETECTING and now_s >= self._detect_from_s:
            self._detect(now_s, accel_body_m_s2)
        elif self.state == ROTATING:
            self._gyro_integral += np.asarray(rate_body_rad_s) * dt_s
            if np.max(np.abs(self._gyro_integral)) >= ROTATION_GATE_RAD:
                self._begin_sampling(now_s)
            elif now_s - self._rotate_since_s > ROTATION_DEADLINE_S:
                self._say(now_s, 0.0, mavlink.MAV_SEVERITY_CRITICAL, "Failed: This calibration requires rotation.")
                self._rotation_failed = True
                self._begin_sampling(now_s)
        elif self.state == SAMPLING:
            saved = self._sample(now_s, raw_gauss)
        self.flush_texts(now_s, out)
        return saved

    def flush_texts(self, now_s: float, out: Outbox) -> None:
        """Send the STATUSTEXTs that are due (they trail the events by PX4's small sleeps)."""
        while self._texts and self._texts[0].at_s <= now_s:
            t = self._texts.popleft()
            out.statustext(t.severity, t.text)

    def _detect(self, now_s: float, accel: NDArray[np.float64]) -> None:
        if now_s > self._detect_deadline_s:
            self._fail(now_s)
            return
        if self._still_accel is None or np.max(np.abs(accel - self._still_accel)) > STILL_ACCEL_M_S2:
            self._still_accel, self._still_since_s, self._rest_at_s = np.array(accel, dtype=float), now_s, None
            return
        if self._rest_at_s is None:
            if now_s - self._still_since_s >= STILL_S:
                self._rest_at_s = now_s
                self._say(now_s, 0.0, mavlink.MAV_SEVERITY_INFO, "[cal] detected rest position, hold still...")
            return
        if now_s - self._rest_at_s < REST_TO_ORIENTATION_S:
            return
        side = side_of(accel)
        if side is None or side not in self._sides:
            self._still_accel = None
            return
        if side in self._done:
            self._say(now_s, 0.0, mavlink.MAV_SEVERITY_CRITICAL, f"[cal] {SIDES[side]} side already completed")
            self._prompt(now_s + 0.05)
            return
        self._side = side
        for delay in (0.0, 0.05):
            self._say(now_s, delay, mavlink.MAV_SEVERITY_INFO, f"[cal] {SIDES[side]} orientation detected")
        self._say(now_s, 0.1, mavlink.MAV_SEVERITY_INFO, "[cal] Rotate vehicle")
        self.state = ROTATING
        self._rotate_since_s = now_s + 0.1
        self._gyro_integral = np.zeros(3)
        self._rotation_failed = False

    def _begin_sampling(self, now_s: float) -> None:
        self.state = SAMPLING
        self._side_since_s = now_s
        self._side_count = 0

    def _sample(self, now_s: float, raw_gauss: Sequence[NDArray[np.float64]]) -> list[str]:
        if all(not self._too_close(i, x) for i, x in enumerate(raw_gauss)):  # lockstep: all or none
            for i, x in enumerate(raw_gauss):
                self._samples[i].append(np.asarray(x, dtype=float))
            self._side_count += 1
            per_side = 100 // len(self._sides)
            progress = len(self._done) * per_side + int(per_side * self._side_count / POINTS_PER_SIDE)
            if progress > self._last_progress:
                self._say(now_s, 0.0, mavlink.MAV_SEVERITY_INFO,
                          f"[cal] {SIDES[self._side]} side calibration: progress <{progress}>")
                self._last_progress = progress
        if self._side_count < POINTS_PER_SIDE and now_s - self._side_since_s < SIDE_DURATION_S:
            return []
        if self._rotation_failed:
            self._fail(now_s)
            return []
        self._done.append(self._side)
        self._say(now_s, 0.0, mavlink.MAV_SEVERITY_INFO,
                  f"[cal] {SIDES[self._side]} side done, rotate to a different side")
        self._say(now_s, 0.02, mavlink.MAV_SEVERITY_INFO,
                  f"[cal] progress <{100 * len(self._done) // len(self._sides)}>")
        if len(self._done) < len(self._sides):
            self._prompt(now_s + 0.07)
            return []
        return self._finish(now_s)

    def _too_close(self, i: int, x: NDArray[np.float64]) -> bool:
        if not self._samples[i]:
            return False
        d = np.asarray(self._samples[i]) - x
        return float(np.einsum("ij,ij->i", d, d).min()) < self._min_distance_g ** 2

    def _fail(self, now_s: float) -> None:
        self._say(now_s, 0.0, mavlink.MAV_SEVERITY_CRITICAL, "[cal] calibration failed: mag")
        self._end(now_s)

    # ------------------------------------------------------------------ fit and save
    def _finish(self, now_s: float) -> list[str]:
        results = []
        for i, samples in enumerate(self._samples):
            fit = fit_px4(np.asarray(samples))
            if fit is None:
                self._say(now_s, 0.0, mavlink.MAV_SEVERITY_CRITICAL, f"Retry calibration (unable to fit mag {i})")
                self._fail(now_s)
                return []
            results.append(fit)
        v = self.store.values
        old_slots = [next((n for n in range(4) if int(v[f"CAL_MAG{n}_ID"]) == dev), None) for dev in self.device_ids]
        values: dict[str, float] = {}
        for i, (offset_g, matrix) in enumerate(results):
            values.update(self._slot_values(i, old_slots[i], offset_g, matrix))
        for n in range(4):  # a slot left behind with one of these devices would shadow nothing: clear it
            if n >= len(results) and int(v[f"CAL_MAG{n}_ID"]) in self.device_ids:
                values[f"CAL_MAG{n}_ID"] = 0
        values = {name: value for name, value in values.items() if name in self.store}  # 1.10: no PRIO/ODIAG
        changed = [name for name, value in values.items() if v[name] != value]
        for name, value in values.items():
            self.store.store(name, value)
        self._say(now_s, 0.05, mavlink.MAV_SEVERITY_INFO, "[cal] calibration done: mag")
        self._end(now_s)
        return changed

    def _slot_values(self, instance: int, old_slot: int | None, offset_g: NDArray[np.float64],
                     s: NDArray[np.float64]) -> dict[str, float]:
        """Magnetometer::ParametersSave into slot = uORB instance, keeping the device's PRIO and ROT."""
        v = self.store.values
        p = f"CAL_MAG{instance}_"
        prio = int(v.get(f"CAL_MAG{old_slot}_PRIO", -1)) if old_slot is not None else -1
        rot = int(v[f"CAL_MAG{old_slot}_ROT"]) if old_slot is not None else 0
        values: dict[str, float] = {p + "ID": self.device_ids[instance],
                                    p + "PRIO": prio if prio >= 0 else (75 if self.externals[instance] else 50),
                                    p + "ROT": rot if self.externals[instance] else -1}
        values.update({p + f"{ax}OFF": float(np.float32(o)) for ax, o in zip("XYZ", offset_g, strict=True)})
        values.update({p + f"{ax}SCALE": float(np.float32(s[k, k])) for k, ax in enumerate("XYZ")})
        values.update({p + f"{ax}ODIAG": float(np.float32(s[i, j]))
                       for ax, (i, j) in zip("XYZ", ((0, 1), (0, 2), (1, 2)), strict=True)})
        return values


def fit_px4(samples_g: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """lm_mag_fit: (offset, S) with ‖S (x − offset)‖ ≈ r, or None when the result is not usable."""
    if len(samples_g) < 10:
        return None
    p = FitParams(radius=0.2, offset=-np.mean(samples_g, axis=0))
    fitness = mean_sq_residual(samples_g, p)
    lam = [1.0]
    for _ in range(LM_ITERATIONS):
        p, fitness = sphere_step(samples_g, p, fitness, lam)
    lam = [1.0]
    for _ in range(LM_ITERATIONS):
        p, fitness = ellipsoid_step(samples_g, p, fitness, lam)
    values = [p.radius, *p.offset, *p.diag, *p.offdiag]
    if not all(math.isfinite(x) for x in values) or not 0.2 <= p.radius < 0.7 or np.any(p.diag <= 0.0):
        return None
    return -p.offset, p.matrix()

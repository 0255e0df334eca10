"""PX4's magnetometer pipeline, written from the reference facts (px4-gcs-peers.md §0, §2, §3, §8).

Not derived from ``gcs_magcal.firmware``: a sign error shared with the tool must not hide.

* SCALED_IMU / SCALED_IMU2 / SCALED_IMU3 = sensor_mag uORB instance 0 / 1 / 2: the **raw**
  reading in the (driver-rotated) sensor frame, ``int16(x_gauss · 1000)`` mG; CAL_MAG* never
  changes them.
* The calibration slot of a sensor is the n whose CAL_MAGn_ID equals its device id
  (FindCurrentCalibrationIndex); no match → uncalibrated (identity).
* Magnetometer::Correct: ``corrected = R · S · (raw − OFF)``, gauss, with
  S = [[XSCALE, XODIAG, YODIAG], [XODIAG, YSCALE, ZODIAG], [YODIAG, ZODIAG, ZSCALE]] and R from
  CAL_MAGn_ROT (−1 internal: SENS_BOARD_ROT; 100: custom ROLL/PITCH/YAW degrees).
  Parameter changes apply live (disarmed) but only when large enough: the offset when
  |ΔOFF| > 0.005 G, the diagonal / off-diagonal when |Δ| > 0.01 (observed: a 0.004 G step was
  echoed and not applied). HIGHRES_IMU carries the corrected field of the primary (highest
  CAL_MAGn_PRIO) magnetometer in gauss, body frame (the sim has no EKF bias to subtract).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.sim.frames import quat_from_euler, quat_to_dcm, sensor_rotation
from gcs_magcal.sim.magnetometer import Magnetometer
from gcs_magcal.sim.params import ParamStore

MAG_MESSAGES = ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")
OFFSET_THRESHOLD_G = 0.005
SCALE_THRESHOLD = 0.01


class _Applied:
    """The calibration a sensor actually uses (PX4 keeps it apart from the parameter values)."""

    def __init__(self) -> None:
        self.offset_g = np.zeros(3)
        self.diag = np.ones(3)
        self.offdiag = np.zeros(3)

    def update(self, offset_g: NDArray[np.float64], diag: NDArray[np.float64], offdiag: NDArray[np.float64]) -> None:
        if np.linalg.norm(offset_g - self.offset_g) > OFFSET_THRESHOLD_G:
            self.offset_g = offset_g
        if np.linalg.norm(diag - self.diag) > SCALE_THRESHOLD:
            self.diag = diag
        if np.linalg.norm(offdiag - self.offdiag) > SCALE_THRESHOLD:
            self.offdiag = offdiag

    def matrix(self) -> NDArray[np.float64]:
        d, o = self.diag, self.offdiag
        return np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]])


class PX4Magnetometers:
    """sensor_mag instances and their calibration slots."""

    def __init__(self, store: ParamStore, mags: Sequence[Magnetometer]) -> None:
        self.store = store
        self.mags = list(mags)  # uORB instance order
        self._applied = [_Applied() for _ in self.mags]

    def boot(self) -> None:
        """Load the stored calibration as applied (a fresh start has no 'previous' values)."""
        self._applied = [_Applied() for _ in self.mags]
        for i in range(len(self.mags)):
            applied = self._applied[i]
            slot = self.slot(i)
            if slot is not None:
                offset, diag, offdiag = self._param_vectors(slot)
                applied.offset_g, applied.diag, applied.offdiag = offset, diag, offdiag

    def parameters_update(self) -> None:
        """VehicleMagnetometer::ParametersUpdate, run on every parameter change (disarmed)."""
        for i in range(len(self.mags)):
            slot = self.slot(i)
            if slot is None:
                self._applied[i] = _Applied()
            else:
                self._applied[i].update(*self._param_vectors(slot))

    def slot(self, instance: int) -> int | None:
        dev = self.mags[instance].device_id
        for n in range(4):
            if int(self.store.values[f"CAL_MAG{n}_ID"]) == dev:
                return n
        return None

    def streamed(self, raw_sensor_ut: NDArray[np.float64]) -> tuple[int, int, int]:
        """SCALED_IMU* xmag/ymag/zmag: raw sensor frame, int16 mG (truncated)."""
        return tuple(int(np.clip(np.trunc(v * 10.0), -32767, 32767)) for v in raw_sensor_ut)

    def corrected_g(self, instance: int, raw_sensor_ut: NDArray[np.float64], *, throttle: float = 0.0,
                    current_a: float = 0.0) -> NDArray[np.float64]:
        """R · S · ((raw + p · COMP) − OFF) in gauss, with the applied calibration; p per
        CAL_MAG_COMP_TYP: 1 throttle (0 disarmed), 2/3 battery current in kA, else 0."""
        applied = self._applied[instance]
        raw_g = np.asarray(raw_sensor_ut, dtype=float) / 100.0
        slot = self.slot(instance)
        comp_type = int(self.store.values.get("CAL_MAG_COMP_TYP", 0))
        power = {1: throttle, 2: current_a / 1000.0, 3: current_a / 1000.0}.get(comp_type, 0.0)
        if slot is not None and power:
            raw_g = raw_g + power * np.array([self.store.values.get(f"CAL_MAG{slot}_{ax}COMP", 0.0) for ax in "XYZ"])
        return self._rotation(instance) @ (applied.matrix() @ (raw_g - applied.offset_g))

    def applied(self, instance: int) -> _Applied:
        """The calibration this sensor uses now (not necessarily the parameter values)."""
        return self._applied[instance]

    def primary(self) -> int | None:
        """Instance with the highest CAL_MAGn_PRIO (> 0); uncalibrated mags count as PRIO 50."""
        if "CAL_MAG0_PRIO" not in self.store:  # 1.10: CAL_MAG_PRIME names the primary's device id
            prime = int(self.store.values.get("CAL_MAG_PRIME", 0))
            return next((i for i, m in enumerate(self.mags) if m.device_id == prime), 0 if self.mags else None)
        best, best_prio = None, 0
        for i in range(len(self.mags)):
            slot = self.slot(i)
            prio = 50 if slot is None else int(self.store.values[f"CAL_MAG{slot}_PRIO"])
            prio = 50 if prio < 0 else prio
            if prio > best_prio:
                best, best_prio = i, prio
        return best

    def _rotation(self, instance: int) -> NDArray[np.float64]:
        slot = self.slot(instance)
        rot = -1 if slot is None else int(self.store.values[f"CAL_MAG{slot}_ROT"])
        v = self.store.values
        if rot == -1:
            return sensor_rotation(int(v["SENS_BOARD_ROT"]), "px4")
        if rot == 100:
            angles = np.radians([v[f"CAL_MAG{slot}_{a}"] for a in ("ROLL", "PITCH", "YAW")])
            return quat_to_dcm(quat_from_euler(*angles))
        return sensor_rotation(rot, "px4")

    def _param_vectors(self, slot: int) -> tuple[NDArray[np.float64], ...]:
        v = self.store.values
        p = f"CAL_MAG{slot}_"
        return (np.array([v[p + f"{ax}OFF"] for ax in "XYZ"]), np.array([v[p + f"{ax}SCALE"] for ax in "XYZ"]),
                np.array([v.get(p + f"{ax}ODIAG", 0.0) for ax in "XYZ"]))  # 1.10 has no off-diagonals

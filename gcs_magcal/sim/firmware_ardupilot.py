"""ArduPilot's compass pipeline, written from the reference facts (ardupilot.md §2, §3, §6).

Not derived from ``gcs_magcal.firmware``: a sign error shared with the tool must not hide.

Per compass (priority index k, parameter suffix "", "2", "3"; AP_Compass_Backend.cpp):

1. rotate_field: raw_body = R(COMPASS_ORIENTk) · raw_sensor for an external compass
   (COMPASS_EXTERNk ≠ 0), R(AHRS_ORIENTATION) · raw_sensor for an internal one;
2. correct_field: mag = raw_body + OFS; mag *= SCALE only if 1/1.5 ≤ SCALE ≤ 1.5;
   mag = M · mag with M = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]]
   (DIA all zero → identity); mag += MOT · throttle (MOTCT = 1, 0 while disarmed) or
   MOT · current_A (MOTCT = 2);
3. RAW_IMU (and SCALED_IMU) = priority 0, SCALED_IMU2 = priority 1, SCALED_IMU3 = priority 2,
   the corrected field cast to int16 mG (truncation toward zero).

Boot (``_reorder_compass_params``): the priority order comes from COMPASS_PRIOn_ID (empty
slots filled with detected devices and saved) and each parameter set is swapped to sit at the
priority index of the device whose COMPASS_DEV_IDn it carries. COMPASS_DEV_IDn is written only
by MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS and MAV_CMD_PREFLIGHT_CALIBRATION p2 = 76 (§2.4).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.sim.frames import sensor_rotation
from gcs_magcal.sim.magnetometer import Magnetometer
from gcs_magcal.sim.outbox import Outbox
from gcs_magcal.sim.params import ParamStore
from gcs_magcal.sim.params_ardupilot import INDEX_NONE, param_value

SUFFIX = ("", "2", "3")
EXTERN_NAMES = ("COMPASS_EXTERNAL", "COMPASS_EXTERN2", "COMPASS_EXTERN3")
MIN_SCALE, MAX_SCALE = 1.0 / 1.5, 1.5
#: MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS param1 → priority index (2 mag1, 5 mag2, 6 mag3)
OFFSET_SENSOR_TO_PRIORITY = {2: 0, 5: 1, 6: 2}
#: message → priority index; SCALED_IMU (send_scaled_imu(0)) repeats the first compass
MAG_MESSAGES = {"RAW_IMU": 0, "SCALED_IMU": 0, "SCALED_IMU2": 1, "SCALED_IMU3": 2}


def _set_names(k: int) -> list[str]:
    s = SUFFIX[k]
    names = [f"COMPASS_{p}{s}_{ax}" for p in ("OFS", "DIA", "ODI", "MOT") for ax in "XYZ"]
    return [*names, f"COMPASS_SCALE{s}", f"COMPASS_ORIENT{s}", EXTERN_NAMES[k], f"COMPASS_USE{s}",
            f"COMPASS_DEV_ID{s}"]


class ArduPilotCompasses:
    """The compass library: priority mapping at boot and correct_field per sample."""

    def __init__(self, store: ParamStore, mags: Sequence[Magnetometer]) -> None:
        self.store = store
        self.mags = list(mags)  # detection order
        self.by_priority: list[Magnetometer] = []

    def boot(self) -> list[str]:
        """Build the priority order and move parameter sets with their devices; returns changed names."""
        v = self.store.values
        if "COMPASS_PRIO1_ID" not in v:  # before 4.1: no priorities, the detection order
            self.by_priority = self.mags[:3]
            return []
        detected = {m.device_id: m for m in self.mags}
        changed: list[str] = []
        order: list[Magnetometer] = []
        prio_names = [f"COMPASS_PRIO{k + 1}_ID" for k in range(3)]
        for name in prio_names:
            dev = int(v[name])
            if dev in detected and detected[dev] not in order:
                order.append(detected[dev])
        for mag in self.mags:
            if mag not in order and len(order) < 3:
                order.append(mag)
        for k, mag in enumerate(order):
            if int(v[prio_names[k]]) != mag.device_id and int(v[prio_names[k]]) not in detected:
                self.store.store(prio_names[k], mag.device_id)
                changed.append(prio_names[k])
        for k, mag in enumerate(order):
            if int(v[f"COMPASS_DEV_ID{SUFFIX[k]}"]) == mag.device_id:
                continue
            for j in range(k + 1, 3):
                if int(v[f"COMPASS_DEV_ID{SUFFIX[j]}"]) == mag.device_id:
                    for a, b in zip(_set_names(k), _set_names(j), strict=True):
                        v[a], v[b] = v[b], v[a]
                        changed += [a, b]
                    self.store.save_all()
                    break
        self.by_priority = order
        return changed

    def raw_body_mg(self, k: int, raw_sensor_ut: NDArray[np.float64]) -> NDArray[np.float64]:
        """Step 1, rotate_field: the sensor reading in body axes, mG."""
        v = self.store.values
        if int(v[EXTERN_NAMES[k]]) != 0:
            rot = sensor_rotation(int(v[f"COMPASS_ORIENT{SUFFIX[k]}"]))
        else:
            rot = sensor_rotation(int(v["AHRS_ORIENTATION"]))
        return rot @ (np.asarray(raw_sensor_ut, dtype=float) * 10.0)

    def correct_mg(self, k: int, raw_body_mg: NDArray[np.float64], *, throttle: float = 0.0,
                   current_a: float = 0.0) -> NDArray[np.float64]:
        """Step 2, correct_field: M · (s · (raw_body + OFS)) + MOT term, mG."""
        v = self.store.values
        s = SUFFIX[k]
        # a generation without DIA/ODI (3.2) or SCALE (3.6) corrects with their identity
        vec = lambda p: np.array([v.get(f"COMPASS_{p}{s}_{ax}", 0.0) for ax in "XYZ"])  # noqa: E731
        mag = raw_body_mg + vec("OFS")
        scale = v.get(f"COMPASS_SCALE{s}", 0.0)
        if MIN_SCALE <= scale <= MAX_SCALE:
            mag = mag * scale
        dia, odi = vec("DIA"), vec("ODI")
        if not dia.any():
            dia = np.ones(3)
        m = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
        mag = m @ mag
        motct = int(v["COMPASS_MOTCT"])
        if motct == 1:
            mag = mag + vec("MOT") * throttle
        elif motct == 2:
            mag = mag + vec("MOT") * current_a
        return mag

    def streamed(self, k: int, raw_sensor_ut: NDArray[np.float64], current_a: float,
                 throttle: float = 0.0) -> tuple[int, int, int]:
        """Step 3: int16 mG as RAW_IMU / SCALED_IMU2 / SCALED_IMU3 carry it (throttle 0..1, 0 disarmed)."""
        corrected = self.correct_mg(k, self.raw_body_mg(k, raw_sensor_ut), throttle=throttle, current_a=current_a)
        return tuple(int(np.clip(np.trunc(c), -32767, 32767)) for c in corrected)

    def configured(self, k: int) -> bool:
        """AP_Compass `configured`: saved dev id matches the device and OFS is not exactly zero."""
        v = self.store.values
        s = SUFFIX[k]
        ofs = [v[f"COMPASS_OFS{s}_{ax}"] for ax in "XYZ"]
        dev_id = v.get(f"COMPASS_DEV_ID{s}")  # 3.2 saves only the first compass's id
        return (dev_id is None or int(dev_id) == self.by_priority[k].device_id) and any(ofs)

    def handle_command(self, msg: Any, out: Outbox) -> int | None:
        """MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS and _CALIBRATION p2 = 76; None if not ours."""
        if msg.command == mavlink.MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS:
            k = OFFSET_SENSOR_TO_PRIORITY.get(int(msg.param1))
            if k is None or k >= len(self.by_priority):
                return mavlink.MAV_RESULT_FAILED
            s = SUFFIX[k]
            names = [f"COMPASS_OFS{s}_{ax}" for ax in "XYZ"]
            for name, value in zip(names, (msg.param2, msg.param3, msg.param4), strict=True):
                self.store.store(name, float(np.float32(value)))
            self._save_dev_id(k, out)
            for name in names:
                out.broadcast(param_value(self.store, name, INDEX_NONE))
            return mavlink.MAV_RESULT_ACCEPTED
        if msg.command == mavlink.MAV_CMD_PREFLIGHT_CALIBRATION:
            if int(msg.param2) == 76:
                for k in range(len(self.by_priority)):
                    self._save_dev_id(k, out)
            return mavlink.MAV_RESULT_ACCEPTED
        return None

    def _save_dev_id(self, k: int, out: Outbox) -> None:
        name = f"COMPASS_DEV_ID{SUFFIX[k]}"
        if name in self.store and int(self.store.values[name]) != self.by_priority[k].device_id:
            self.store.store(name, self.by_priority[k].device_id)
            out.broadcast(param_value(self.store, name, INDEX_NONE))

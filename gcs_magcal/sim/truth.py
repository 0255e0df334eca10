"""The simulated vehicle's ground truth: what is really wrong with each compass.

A truth dict (JSON-able, ``--truth FILE.json``) holds the position and local field, and per
compass its device id, mounting, the seed eq. 3.6 error parts (scale, non-orthogonality, soft
iron, hard iron, sensor offset, noise), the calibration parameters in force when the vehicle
boots (``current_params``), and — computed here from the firmware formulas in the reference,
not from the tool's own firmware code — the symmetric ``calibration`` that maps the raw field
in the fitting frame back to the true field, and the ``ideal_params`` that make the firmware
apply exactly that:

* ArduPilot, body frame, mG, ``corrected = M · (s · (raw + OFS))``: OFS = −b·10,
  M = A (DIA = diag, ODI = (A01, A02, A12)), SCALE = 1 (any s·M with the same product is
  equivalent; s = 1 is inside the firmware's [1/1.5, 1.5] window).
* PX4, sensor frame, gauss, ``corrected = R · S · (raw − OFF)``: OFF = b/100, S = A
  (XSCALE.. = diag, XODIAG = A01, YODIAG = A02, ZODIAG = A12).
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gcs_magcal.geomag import earth_field
from gcs_magcal.sim.frames import sensor_rotation
from gcs_magcal.sim.magnetometer import Magnetometer

TRUTH_VERSION = 1

#: ArduPilot parameter-set suffixes per priority index: COMPASS_OFS_X, COMPASS_OFS2_X, ...
AP_SUFFIX = ("", "2", "3")


def ap_device_id(bus_type: int, bus: int, address: int, devtype: int) -> int:
    """ArduPilot/PX4 device id: bus_type (3 bits) | bus (5) | address (8) | devtype (8)."""
    return bus_type | (bus << 3) | (address << 8) | (devtype << 16)


# (name, device id, external, orientation, noise σ µT, range µT) of the simulated chips.
_ARDUPILOT_CHIPS = (
    ("IST8310 on GPS mast, I2C bus 1", ap_device_id(1, 1, 0x0E, 0x0A), True, 0, 0.30, 1600.0),
    ("AK09916 in ICM20948, SPI bus 4", ap_device_id(2, 4, 0x01, 0x0B), False, 0, 0.45, 4900.0),
    ("RM3100 on DroneCAN node 125", ap_device_id(3, 0, 125, 0x11), True, 0, 0.15, 800.0),
)
_PX4_CHIPS = (
    ("AK09916 in ICM20948, SPI bus 1 (internal)", ap_device_id(2, 1, 0x00, 0x09), False, -1, 0.45, 4900.0),
    ("IST8310 external, I2C bus 1", ap_device_id(1, 1, 0x0E, 0x06), True, 0, 0.30, 1600.0),
)


def _spd_perturbation(rng: np.random.Generator, diag: float, off: float) -> np.ndarray:
    a = np.eye(3) + np.diag(rng.uniform(-diag, diag, 3))
    upper = rng.uniform(-off, off, 3)
    a[0, 1] = a[1, 0] = upper[0]
    a[0, 2] = a[2, 0] = upper[1]
    a[1, 2] = a[2, 1] = upper[2]
    return a


def _nonorthogonality(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """M = N⁻¹, N's columns the sensor axes tilted by up to max_deg from orthogonal."""
    n = np.eye(3)
    for col in range(3):
        n[:, col] += np.radians(rng.uniform(-max_deg, max_deg, 3)) * (np.arange(3) != col)
        n[:, col] /= np.linalg.norm(n[:, col])
    return np.linalg.inv(n)


def _random_compass(rng: np.random.Generator, field_ut: float, hard_iron_factor: float) -> dict[str, Any]:
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return {
        "scale": rng.uniform(0.93, 1.07, 3).tolist(),
        "nonorthogonality": _nonorthogonality(rng, 0.6).tolist(),
        "soft_iron": _spd_perturbation(rng, 0.12, 0.06).tolist(),
        "hard_iron_ut": (direction * field_ut * hard_iron_factor).tolist(),
        "sensor_offset_ut": rng.uniform(-3.0, 3.0, 3).tolist(),
    }


def generate_truth(autopilot: str, seed: int = 0, *, lat_deg: float = 47.397742, lon_deg: float = 8.545594,
                   alt_m: float = 488.0, date: dt.date | None = None, motor_interference: bool = False
                   ) -> dict[str, Any]:
    """A realistic, seeded truth: hard iron 0.3–1.5× the field, soft iron up to ~15 %;
    ``motor_interference``: each compass also sees a field proportional to the battery current
    (``motor_mg_per_a``, body axes: about 1 mG/A on a GPS mast, 8 mG/A inside the frame)."""
    if autopilot not in ("ardupilot", "px4"):
        raise ValueError(f"autopilot must be 'ardupilot' or 'px4', not {autopilot!r}")
    day = date or dt.date.today()
    field = earth_field(lat_deg, lon_deg, alt_m, day)
    rng = np.random.default_rng(seed)
    chips = _ARDUPILOT_CHIPS if autopilot == "ardupilot" else _PX4_CHIPS
    factors = (1.5, 0.6, 0.3)
    compasses = []
    for index, (name, dev_id, external, orient, noise, rng_ut) in enumerate(chips):
        spec = {"name": name, "device_id": dev_id, "external": external, "orientation": orient,
                "noise_std_ut": noise, "range_ut": rng_ut,
                **_random_compass(rng, field.strength_ut, factors[index])}
        compasses.append(spec)
    if autopilot == "ardupilot":
        for index, spec in enumerate(compasses):
            spec["instance"] = index
            spec["slot"] = index
    else:
        # PX4 matches calibration slots to sensors by CAL_MAGn_ID: put the internal mag
        # (uORB instance 0, SCALED_IMU) in slot 1 and the external (SCALED_IMU2) in slot 0.
        for index, spec in enumerate(compasses):
            spec["instance"] = index
            spec["slot"] = (1, 0)[index]
    truth = {"version": TRUTH_VERSION, "autopilot": autopilot, "seed": seed,
             "position": {"lat_deg": lat_deg, "lon_deg": lon_deg, "alt_m": alt_m},
             "date": day.isoformat(), "field_ned_ut": field.ned_ut.tolist(), "compasses": compasses}
    for spec in compasses:
        spec["current_params"] = _stale_params(autopilot, spec, truth, rng)
    if motor_interference:
        motor_rng = np.random.default_rng(seed + 1000)  # its own stream: the rest of the truth is unchanged
        for spec in compasses:
            direction = motor_rng.normal(size=3)
            strength = (1.0 if spec["external"] else 8.0) * motor_rng.uniform(0.7, 1.3)
            spec["motor_mg_per_a"] = (direction / np.linalg.norm(direction) * strength).tolist()
    return complete_truth(truth)


def _stale_params(autopilot: str, spec: Mapping[str, Any], truth: Mapping[str, Any],
                  rng: np.random.Generator) -> dict[str, float]:
    """An old, imperfect calibration in force at boot (so un-applying is exercised)."""
    mag = Magnetometer(spec, rng)
    field_strength = float(np.linalg.norm(truth["field_ned_ut"]))
    if autopilot == "ardupilot":
        cal = mag.calibration("body", field_strength)
        sfx = AP_SUFFIX[spec["slot"]]
        ofs = -cal.offset * 10.0 + rng.uniform(-40.0, 40.0, 3)
        params = {f"COMPASS_OFS{sfx}_{ax}": float(round(v, 1)) for ax, v in zip("XYZ", ofs, strict=True)}
        if spec["slot"] == 0:  # a full old ellipsoid cal with SCALE
            m = _spd_perturbation(rng, 0.04, 0.02)
            params.update(_ap_matrix_params(sfx, m))
            params[f"COMPASS_SCALE{sfx}"] = 1.02
        elif spec["slot"] == 2:  # offsets and SCALE only
            params[f"COMPASS_SCALE{sfx}"] = 0.97
        return params
    cal = mag.calibration("sensor", field_strength)
    off = cal.offset / 100.0 + rng.uniform(-0.03, 0.03, 3)
    return {f"CAL_MAG{spec['slot']}_{ax}OFF": float(round(v, 4)) for ax, v in zip("XYZ", off, strict=True)}


def _ap_matrix_params(sfx: str, m: np.ndarray) -> dict[str, float]:
    return {f"COMPASS_DIA{sfx}_X": float(m[0, 0]), f"COMPASS_DIA{sfx}_Y": float(m[1, 1]),
            f"COMPASS_DIA{sfx}_Z": float(m[2, 2]), f"COMPASS_ODI{sfx}_X": float(m[0, 1]),
            f"COMPASS_ODI{sfx}_Y": float(m[0, 2]), f"COMPASS_ODI{sfx}_Z": float(m[1, 2])}


def ideal_params(autopilot: str, spec: Mapping[str, Any], field_strength_ut: float) -> dict[str, float]:
    """Parameter values that make the firmware map this compass's raw field onto the true sphere."""
    mag = Magnetometer(spec, np.random.default_rng(0))
    if autopilot == "ardupilot":
        cal = mag.calibration("body", field_strength_ut)
        sfx = AP_SUFFIX[spec["slot"]]
        params = {f"COMPASS_OFS{sfx}_{ax}": float(-v * 10.0) for ax, v in zip("XYZ", cal.offset, strict=True)}
        params.update(_ap_matrix_params(sfx, cal.matrix))
        params[f"COMPASS_SCALE{sfx}"] = 1.0
        if mag.motor_ut_per_a.any():
            # MOTCT 2: corrected = M (raw + OFS) + MOT · I; raw carries D_body k I, so MOT = −M D_body k
            d_body, _ = mag._frame("body")
            mot = -(cal.matrix @ d_body @ mag.motor_ut_per_a) * 10.0
            params.update({f"COMPASS_MOT{sfx}_{ax}": float(v) for ax, v in zip("XYZ", mot, strict=True)})
        return params
    cal = mag.calibration("sensor", field_strength_ut)
    slot = spec["slot"]
    a = cal.matrix
    params = {f"CAL_MAG{slot}_{ax}OFF": float(v / 100.0) for ax, v in zip("XYZ", cal.offset, strict=True)}
    params.update({f"CAL_MAG{slot}_XSCALE": float(a[0, 0]), f"CAL_MAG{slot}_YSCALE": float(a[1, 1]),
                   f"CAL_MAG{slot}_ZSCALE": float(a[2, 2]), f"CAL_MAG{slot}_XODIAG": float(a[0, 1]),
                   f"CAL_MAG{slot}_YODIAG": float(a[0, 2]), f"CAL_MAG{slot}_ZODIAG": float(a[1, 2])})
    if mag.motor_ut_per_a.any():
        # COMP_TYP 2: corrected = R S ((raw + I_kA · COMP) − OFF); raw carries D R_mᵀ k I, so
        # COMP = −D R_mᵀ k in G/kA, which is the same number as mG/A
        comp = -(mag.distortion @ mag.r_mount.T @ mag.motor_ut_per_a) * 10.0
        params.update({f"CAL_MAG{slot}_{ax}COMP": float(v) for ax, v in zip("XYZ", comp, strict=True)})
    return params


def complete_truth(truth: Mapping[str, Any]) -> dict[str, Any]:
    """Fill in the derived parts (distortion, calibration, ideal_params) of a truth dict.

    A hand-written truth only needs ``autopilot``, ``field_ned_ut`` and per compass
    ``device_id`` and the error parts; missing ones default to an ideal chip.
    """
    out = json.loads(json.dumps(truth))  # deep copy, and proves it is JSON-able
    autopilot = out.get("autopilot")
    if autopilot not in ("ardupilot", "px4"):
        raise ValueError("truth needs 'autopilot': 'ardupilot' or 'px4'")
    field_strength = float(np.linalg.norm(out["field_ned_ut"]))
    out["field_strength_ut"] = field_strength
    out.setdefault("version", TRUTH_VERSION)
    frame = "body" if autopilot == "ardupilot" else "sensor"
    for index, spec in enumerate(out["compasses"]):
        spec.setdefault("instance", index)
        spec.setdefault("slot", index)
        spec.setdefault("external", True)
        spec.setdefault("orientation", 0 if autopilot == "ardupilot" else -1 if not spec["external"] else 0)
        spec.setdefault("scale", [1.0, 1.0, 1.0])
        spec.setdefault("nonorthogonality", np.eye(3).tolist())
        spec.setdefault("soft_iron", np.eye(3).tolist())
        spec.setdefault("hard_iron_ut", [0.0, 0.0, 0.0])
        spec.setdefault("sensor_offset_ut", [0.0, 0.0, 0.0])
        spec.setdefault("noise_std_ut", 0.0)
        spec.setdefault("range_ut", 1600.0)
        spec.setdefault("current_params", {})
        # ``orientation`` is how the chip is really mounted; ``orientation_param`` what the firmware
        # is told at boot (COMPASS_ORIENTn / CAL_MAGn_ROT; default: the truth, i.e. set right)
        spec["mount_matrix"] = sensor_rotation(int(spec["orientation"]), autopilot).tolist()
        mag = Magnetometer(spec, np.random.default_rng(0))
        spec["distortion"] = {"frame": "sensor", "matrix": mag.distortion.tolist(), "offset_ut": mag.bias_ut.tolist()}
        spec["fitting_frame"] = frame
        spec["calibration"] = mag.calibration(frame, field_strength).to_dict()
        spec["residual_rotation_deg"] = mag.residual_rotation_deg(frame)
        spec["ideal_params"] = ideal_params(autopilot, spec, field_strength)
    return out


def load_truth(path: str | Path) -> dict[str, Any]:
    with open(path, encoding="utf-8") as f:
        return complete_truth(json.load(f))


def dump_truth(truth: Mapping[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")

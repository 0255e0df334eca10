"""The firmwares' sensor-orientation enums: value → matrix (sensor → body) and words.

ArduPilot (COMPASS_ORIENTn, AHRS_ORIENTATION; ``libraries/AP_Math/rotations.h``, matrices as
``Vector3::rotate`` in ``vector3.cpp`` applies them): ``v_body = R · v_sensor`` with
``R = Rz(yaw) · Ry(pitch) · Rx(roll)`` — the roll is applied first, then the pitch, then the
yaw — for every entry but 38, which ``rotate()`` applies as a literal matrix (the header calls
it roll 90°, pitch 68.8°, yaw 293.3°). 100 (the pre-2022 custom rotation), 101 and 102 (the
custom rotations CUST_ROTn_ROLL/PIT/YAW) are not in the table: :func:`lookup` returns an
entry with ``matrix = None`` and the reason.

PX4 (CAL_MAGn_ROT, SENS_BOARD_ROT; ``src/lib/conversion/rotation.h`` ``rot_lookup``, applied
through ``get_rot_matrix`` = ``Dcmf(Eulerf(roll, pitch, yaw))``, the same ZYX product): the
first 41 values share ArduPilot's names (38 with PX4's integer angles 90/68/293), 41 … 47 are
PX4's own (ArduPilot's 41 is PITCH_7). CAL_MAGn_ROT = −1 marks an internal sensor (the board
rotation SENS_BOARD_ROT applies); 100 is PX4's custom Euler rotation (CAL_MAGn_ROLL/PITCH/YAW).

Rotations about one axis use the right-hand rule: ROTATION_YAW_90 takes the sensor's x axis to
the body's y axis (``rotate()``: x' = −y, y' = x).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: ArduPilot Rotation enum (rotations.h): value → name
ARDUPILOT_NAMES: dict[int, str] = {
    0: "NONE", 1: "YAW_45", 2: "YAW_90", 3: "YAW_135", 4: "YAW_180", 5: "YAW_225", 6: "YAW_270",
    7: "YAW_315", 8: "ROLL_180", 9: "ROLL_180_YAW_45", 10: "ROLL_180_YAW_90", 11: "ROLL_180_YAW_135",
    12: "PITCH_180", 13: "ROLL_180_YAW_225", 14: "ROLL_180_YAW_270", 15: "ROLL_180_YAW_315",
    16: "ROLL_90", 17: "ROLL_90_YAW_45", 18: "ROLL_90_YAW_90", 19: "ROLL_90_YAW_135", 20: "ROLL_270",
    21: "ROLL_270_YAW_45", 22: "ROLL_270_YAW_90", 23: "ROLL_270_YAW_135", 24: "PITCH_90",
    25: "PITCH_270", 26: "PITCH_180_YAW_90", 27: "PITCH_180_YAW_270", 28: "ROLL_90_PITCH_90",
    29: "ROLL_180_PITCH_90", 30: "ROLL_270_PITCH_90", 31: "ROLL_90_PITCH_180", 32: "ROLL_270_PITCH_180",
    33: "ROLL_90_PITCH_270", 34: "ROLL_180_PITCH_270", 35: "ROLL_270_PITCH_270",
    36: "ROLL_90_PITCH_180_YAW_90", 37: "ROLL_90_YAW_270", 38: "ROLL_90_PITCH_68_YAW_293",
    39: "PITCH_315", 40: "ROLL_90_PITCH_315", 41: "PITCH_7", 42: "ROLL_45", 43: "ROLL_315",
}
#: ArduPilot values that name no fixed rotation (rotations.h ROTATION_CUSTOM_*)
ARDUPILOT_CUSTOM: dict[int, str] = {
    100: "the old custom rotation (COMPASS_CUS_ROLL/PIT/YAW, converted to 101 since 2022)",
    101: "custom rotation 1 (CUST_ROT1_ROLL/PIT/YAW)",
    102: "custom rotation 2 (CUST_ROT2_ROLL/PIT/YAW)",
}
#: rotate()'s literal matrix for ROTATION_ROLL_90_PITCH_68_YAW_293 (vector3.cpp)
ARDUPILOT_38 = np.array([
    [0.14303897231223747, 0.36877648650320383, -0.9184463813430871],
    [-0.3321327777966474, -0.8562894214664188, -0.3955455025629652],
    [-0.9323238012155122, 0.3616245700820924, 0.0],
])

#: PX4 rot_lookup (rotation.h): value → (roll, pitch, yaw) degrees
PX4_ANGLES_DEG: dict[int, tuple[int, int, int]] = {
    0: (0, 0, 0), 1: (0, 0, 45), 2: (0, 0, 90), 3: (0, 0, 135), 4: (0, 0, 180), 5: (0, 0, 225),
    6: (0, 0, 270), 7: (0, 0, 315), 8: (180, 0, 0), 9: (180, 0, 45), 10: (180, 0, 90),
    11: (180, 0, 135), 12: (0, 180, 0), 13: (180, 0, 225), 14: (180, 0, 270), 15: (180, 0, 315),
    16: (90, 0, 0), 17: (90, 0, 45), 18: (90, 0, 90), 19: (90, 0, 135), 20: (270, 0, 0),
    21: (270, 0, 45), 22: (270, 0, 90), 23: (270, 0, 135), 24: (0, 90, 0), 25: (0, 270, 0),
    26: (0, 180, 90), 27: (0, 180, 270), 28: (90, 90, 0), 29: (180, 90, 0), 30: (270, 90, 0),
    31: (90, 180, 0), 32: (270, 180, 0), 33: (90, 270, 0), 34: (180, 270, 0), 35: (270, 270, 0),
    36: (90, 180, 90), 37: (90, 0, 270), 38: (90, 68, 293), 39: (0, 315, 0), 40: (90, 315, 0),
    41: (270, 0, 180), 42: (270, 0, 270), 43: (0, 90, 180), 44: (0, 9, 180), 45: (0, 45, 0),
    46: (270, 0, 225), 47: (270, 0, 315),
}
PX4_INTERNAL = -1
PX4_CUSTOM = 100


@dataclass(frozen=True)
class Rotation:
    """One enum value: its matrix (sensor → body; None when it names no fixed rotation)."""

    firmware: str
    value: int
    name: str
    words: str
    matrix: NDArray[np.float64] | None
    reason: str | None = None  # why ``matrix`` is None

    def describe(self) -> str:
        """``6 (yaw 270°)`` — the value and its words, for a report."""
        return f"{self.value} ({self.words})"


def _rx(deg: float) -> NDArray[np.float64]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(deg: float) -> NDArray[np.float64]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(deg: float) -> NDArray[np.float64]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> NDArray[np.float64]:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll): roll applied first (both firmwares' convention)."""
    m = _rz(yaw_deg) @ _ry(pitch_deg) @ _rx(roll_deg)
    return np.where(np.abs(m) < 1e-12, 0.0, m)  # exact zeros for the 90° multiples


def _angles_from_name(name: str) -> tuple[float, float, float]:
    parts = name.split("_")
    angles = {"ROLL": 0.0, "PITCH": 0.0, "YAW": 0.0}
    for axis, value in zip(parts[::2], parts[1::2], strict=True):
        angles[axis] = float(value)
    return angles["ROLL"], angles["PITCH"], angles["YAW"]


def _words(roll: float, pitch: float, yaw: float) -> str:
    parts = [f"{axis} {value:g}°" for axis, value in (("roll", roll), ("pitch", pitch), ("yaw", yaw)) if value]
    return ", ".join(parts) or "none"


def _ardupilot_table() -> dict[int, Rotation]:
    table = {}
    for value, name in ARDUPILOT_NAMES.items():
        if value == 38:
            table[value] = Rotation("ardupilot", value, name, _words(90, 68.8, 293.3), ARDUPILOT_38.copy())
            continue
        angles = (0.0, 0.0, 0.0) if name == "NONE" else _angles_from_name(name)
        table[value] = Rotation("ardupilot", value, name, _words(*angles), euler_matrix(*angles))
    return table


def _px4_table() -> dict[int, Rotation]:
    table = {}
    for value, (roll, pitch, yaw) in PX4_ANGLES_DEG.items():
        name = "_".join(f"{axis}_{deg}" for axis, deg in (("ROLL", roll), ("PITCH", pitch), ("YAW", yaw)) if deg)
        table[value] = Rotation("px4", value, name or "NONE", _words(roll, pitch, yaw),
                                euler_matrix(roll, pitch, yaw))
    return table


ARDUPILOT: dict[int, Rotation] = _ardupilot_table()
PX4: dict[int, Rotation] = _px4_table()
TABLES: dict[str, dict[int, Rotation]] = {"ardupilot": ARDUPILOT, "px4": PX4}


def lookup(firmware: str, value: int) -> Rotation:
    """The enum entry ``value`` of ``firmware`` ("ardupilot" / "px4").

    Values that name no fixed rotation come back with ``matrix = None`` and a ``reason``:
    ArduPilot's custom rotations (100–102), PX4's custom Euler rotation (100) and its
    "internal" marker (−1, the board rotation applies), and anything outside the enum.
    """
    value = int(value)
    table = TABLES[firmware]
    if value in table:
        return table[value]
    if firmware == "ardupilot" and value in ARDUPILOT_CUSTOM:
        return Rotation(firmware, value, f"CUSTOM_{value - 100}" if value > 100 else "CUSTOM_OLD",
                        ARDUPILOT_CUSTOM[value], None,
                        f"{ARDUPILOT_CUSTOM[value]}: a custom rotation is not one of the enum's and is not checked")
    if firmware == "px4" and value == PX4_CUSTOM:
        return Rotation(firmware, value, "CUSTOM", "custom Euler angles (CAL_MAGn_ROLL/PITCH/YAW)", None,
                        "a custom Euler rotation is not one of the enum's and is not checked")
    if firmware == "px4" and value == PX4_INTERNAL:
        return Rotation(firmware, value, "INTERNAL", "internal (board rotation)", None,
                        "−1 marks an internal sensor: the board rotation SENS_BOARD_ROT applies")
    return Rotation(firmware, value, f"UNKNOWN_{value}", f"unknown value {value}", None,
                    f"{value} is not in {firmware}'s rotation enum")


def candidates(firmware: str) -> list[Rotation]:
    """Every distinct rotation of the enum, lowest value first.

    Entries with the same matrix as a lower value are left out (ArduPilot's 26 and 27 repeat
    14 and 10, as its own ``calculate_orientation`` notes); :func:`same_rotation` still
    treats them as equal to the value kept.
    """
    return list(_distinct(firmware))


@functools.cache
def _distinct(firmware: str) -> tuple[Rotation, ...]:  # the tables are fixed: compare their matrices once
    out: list[Rotation] = []
    kept = np.empty((0, 3, 3))
    for value in sorted(TABLES[firmware]):
        rot = TABLES[firmware][value]
        # np.allclose(rot.matrix, k, atol=1e-9) against every kept k at once (one call, not ~900)
        if not np.any(np.all(np.abs(rot.matrix - kept) <= 1e-9 + 1e-5 * np.abs(kept), axis=(1, 2))):
            out.append(rot)
            kept = np.concatenate([kept, rot.matrix[None]])
    return tuple(out)


def same_rotation(a: Rotation, b: Rotation) -> bool:
    """Whether two entries rotate alike (equal values, or duplicate entries)."""
    if a.matrix is None or b.matrix is None:
        return a.firmware == b.firmware and a.value == b.value
    return bool(np.allclose(a.matrix, b.matrix, atol=1e-9))


def canonical(rotation: Rotation) -> Rotation:
    """The lowest enum value with the same matrix (what :func:`candidates` keeps)."""
    if rotation.matrix is None:
        return rotation
    return next(c for c in candidates(rotation.firmware) if same_rotation(c, rotation))

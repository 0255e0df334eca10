"""The upload plan: exactly which parameters are written, in which order, old → new.

Pure. Values come from ``Firmware.encode`` (the firmware's names, signs and units) and are
rounded to what the vehicle will store (float32, or an integer for integer types), so the echo
check and the backup compare like with like.

Order (ardupilot.md §6, from the correction formula ``M·(s·(raw + OFS))``): the matrix and scale
(DIA/ODI/SCALE, PX4 SCALE/ODIAG) first, then the offsets, then — ArduPilot only — the
command that saves COMPASS_DEV_IDn, because a PARAM_SET of COMPASS_OFS_* does not, and a stale
dev id reads as "Compass not calibrated" (§2.4): MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS (242) with
p1 = 2/5/6 for compass 1/2/3 and the new offsets in p2..p4 (it calls ``set_and_save_offsets``),
falling back to MAV_CMD_PREFLIGHT_CALIBRATION p2 = 76 (force-save every dev id).

ArduPilot also reads an offset vector of exactly zero as "not calibrated" (§1.4);
``ArduPilotFirmware.encode`` never produces one (it nudges such a vector by 0.1 mG) and
:func:`make_plan` refuses a plan that would still write one.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs_magcal.calibration import Calibration
from gcs_magcal.firmware import FirmwareError
from gcs_magcal.report import fit_width

MAV_CMD_PREFLIGHT_CALIBRATION = 241
MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS = 242
_INT_TYPES = {1, 2, 3, 4, 5, 6, 7, 8}  # MAV_PARAM_TYPE_UINT8 … INT64
_AP_MAG_SENSOR = {0: 2, 1: 5, 2: 6}  # SET_SENSOR_OFFSETS p1 per compass (priority) index

# Which part of the correction a parameter is (decides the write order and the gate's window).
_ROLE_PATTERNS = (
    ("offset", re.compile(r"^(COMPASS\d?_OFS\d?_[XYZ]|CAL_MAG\d_[XYZ]OFF)$")),
    ("diag", re.compile(r"^(COMPASS\d?_DIA\d?_[XYZ]|CAL_MAG\d_[XYZ]SCALE)$")),
    ("offdiag", re.compile(r"^(COMPASS\d?_ODI\d?_[XYZ]|CAL_MAG\d_[XYZ]ODIAG)$")),
    ("scale", re.compile(r"^COMPASS\d?_SCALE\d?$")),
)
_ROLE_ORDER = {"orientation": -1, "diag": 0, "offdiag": 0, "scale": 0, "offset": 1}


def param_role(name: str) -> str:
    """"offset", "diag", "offdiag", "scale" or "other" for a firmware parameter name."""
    for role, pattern in _ROLE_PATTERNS:
        if pattern.match(name):
            return role
    return "other"


def stored_value(value: float, param_type: int) -> float:
    """The value the vehicle stores for ``value``: an integer for integer types, else float32."""
    if param_type in _INT_TYPES:
        return float(round(value))
    return float(np.float32(value))


def same_value(a: float | None, b: float | None, param_type: int = 9) -> bool:
    """Equal as stored: exact for integers, within float32 rounding for REAL32."""
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
        return False
    if param_type in _INT_TYPES:
        return round(a) == round(b)
    return abs(a - b) <= 2e-7 * max(abs(a), abs(b)) + 1e-9


@dataclass(frozen=True)
class ParamChange:
    """One parameter write: ``old`` is the vehicle's value (None when it was not read)."""

    name: str
    old: float | None
    new: float
    param_type: int
    stream_index: int | None = None
    role: str = "other"

    @property
    def changed(self) -> bool:
        return not same_value(self.old, self.new, self.param_type)


@dataclass(frozen=True)
class CommandStep:
    """A COMMAND_LONG sent after the writes (ArduPilot's dev-id save), with an optional fallback."""

    description: str
    command: int
    params: tuple[float, float, float, float, float, float, float]
    fallback: CommandStep | None = None


@dataclass(frozen=True)
class UploadPlan:
    """Everything an upload does, in order: parameter writes, then commands."""

    autopilot: str
    changes: tuple[ParamChange, ...]
    commands: tuple[CommandStep, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.changes]

    @property
    def new_values(self) -> dict[str, float]:
        return {c.name: c.new for c in self.changes}

    @property
    def old_values(self) -> dict[str, float | None]:
        return {c.name: c.old for c in self.changes}

    def with_old(self, current: Mapping[str, float | None]) -> UploadPlan:
        """The same plan with ``old`` replaced by freshly read values."""
        changes = tuple(ParamChange(c.name, current.get(c.name, c.old), c.new, c.param_type, c.stream_index, c.role)
                        for c in self.changes)
        return UploadPlan(self.autopilot, changes, self.commands, self.notes)

    def format_table(self) -> str:
        """The old → new table shown before the pilot says yes (80 columns)."""
        width = max([len(c.name) for c in self.changes] + [9])
        lines = [f"{'parameter':<{width}}  {'now':>14}    {'new':>14}"]
        for c in self.changes:
            old = "?" if c.old is None else _fmt(c.old, c.param_type)
            mark = "" if c.changed else "   (unchanged)"
            lines.append(f"{c.name:<{width}}  {old:>14} -> {_fmt(c.new, c.param_type):>14}{mark}")
        lines += [f"then: {step.description}" for step in self.commands]
        lines += [f"note: {note}" for note in self.notes]
        return fit_width("\n".join(lines))


def _fmt(value: float, param_type: int) -> str:
    return f"{round(value)}" if param_type in _INT_TYPES else f"{value:.6g}"


#: a flight fit's motor term per compass: (kind "current" | "throttle", k µT per A or per unit
#: throttle in the fitting frame, the fit's matrix A) — see gcs_magcal.fit.aided
MotorTerm = tuple[str, Any, Any]


def motor_values(firmware: Any, params: Mapping[str, float], index: int, motor: MotorTerm) -> dict[str, float]:
    """Parameter values of a motor compensation (the flight fit's raw = A⁻¹h + b + k t).

    ArduPilot adds ``COMPASS_MOT · t`` after the correction (ardupilot.md §1): MOT = −A k, mG
    per A (COMPASS_MOTCT 2) or mG at full throttle (1). PX4 adds ``p · comp`` to the raw
    sensor reading before the offset (px4-gcs-peers.md §0.1): comp = −k, gauss per kA of
    battery 0 (CAL_MAG_COMP_TYP 2) or gauss at full throttle (1).
    """
    kind, k, a = motor
    k = np.asarray(k, dtype=float)
    if firmware.name == "ardupilot":
        names = firmware.names(params, index).get("motor")
        values = -np.asarray(a, dtype=float) @ k * 10.0
        type_name, type_value = firmware.profile.globals["motor_comp_type"], 2.0 if kind == "current" else 1.0
    else:
        names = firmware.names(params, index).get("power_comp")
        values = -k * (10.0 if kind == "current" else 0.01)
        type_name, type_value = firmware.profile.globals["power_comp_type"], 2.0 if kind == "current" else 1.0
    if not names:
        raise FirmwareError(f"compass {index} has no motor compensation parameters on this vehicle")
    return {**dict(zip(names, values.tolist(), strict=True)), type_name: type_value}


def make_plan(firmware: Any, params: Mapping[str, float], calibrations: Mapping[int, Calibration],
              rotations: Mapping[int, tuple[str, int]] | None = None,
              motors: Mapping[int, MotorTerm] | None = None) -> UploadPlan:
    """The plan for writing ``calibrations`` (stream index → Calibration) with ``firmware``.

    ``rotations`` (stream index → (parameter, enum value)): a mount rotation the check found
    (COMPASS_ORIENTn / CAL_MAGn_ROT), written first, so that the offsets and matrix — given in
    the frame the firmware applies them with that rotation — land in the frame they are for.
    ``motors`` (stream index → :data:`MotorTerm`): a flight fit's motor compensation
    (:func:`motor_values`), written after the offsets, with the compensation type.

    On PX4 pass a firmware bound to the vehicle's sensors (``with_device_ids``): the slot a
    calibration goes to is the CAL_MAGk whose CAL_MAGk_ID is the sensor's device id. A firmware
    bound to the vehicle's complete parameter list (``for_vehicle``) encodes only what the
    vehicle has; a name the list lacks is refused here all the same (FirmwareError): a
    PARAM_SET of a parameter the firmware does not have is never sent.
    """
    changes: list[ParamChange] = []
    notes: list[str] = []
    firmware_notes = getattr(firmware, "notes", None)  # PX4: large offsets, changes applied only after reboot
    commands: list[CommandStep] = []
    ardupilot = firmware.name == "ardupilot"
    for index in sorted(calibrations):
        values = firmware.encode(calibrations[index], params, index)
        if motors and index in motors:
            values |= motor_values(firmware, params, index, motors[index])
        encoded = {name: stored_value(value, firmware.param_type(name)) for name, value in values.items()}
        lacking = [name for name in encoded if firmware.absent(name)]
        if lacking:
            raise FirmwareError(f"compass {index}: the vehicle has no {', '.join(lacking)}; "
                                f"refusing to write parameters it does not have")
        offsets = sorted(n for n in encoded if param_role(n) == "offset")
        if ardupilot and offsets and all(encoded[n] == 0.0 for n in offsets):
            raise FirmwareError(f"compass {index}'s offsets encode as exactly zero, which ArduPilot "
                                f"reads as 'not calibrated'; refusing to write them")
        if firmware_notes is not None:
            notes += [f"compass {index}: {note}" for note in firmware_notes(encoded, params, index)]
        for name, value in encoded.items():
            if any(c.name == name for c in changes):  # the global compensation type, once
                continue
            changes.append(ParamChange(name, params.get(name), value, firmware.param_type(name), index,
                                       param_role(name)))
        if rotations and index in rotations:
            name, value = rotations[index]
            if firmware.absent(name):
                raise FirmwareError(f"compass {index}: the vehicle has no {name}; refusing to write it")
            changes.append(ParamChange(name, params.get(name), float(value), firmware.param_type(name), index,
                                       "orientation"))
        if ardupilot and offsets and index in _AP_MAG_SENSOR:
            ofs = [encoded[n] for n in offsets]  # sorted names: _X, _Y, _Z
            commands.append(CommandStep(
                f"save compass {index}'s device id (MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS)",
                MAV_CMD_PREFLIGHT_SET_SENSOR_OFFSETS, (float(_AP_MAG_SENSOR[index]), *ofs, 0.0, 0.0, 0.0),
                fallback=CommandStep("save all compass device ids (MAV_CMD_PREFLIGHT_CALIBRATION p2=76)",
                                     MAV_CMD_PREFLIGHT_CALIBRATION, (0.0, 76.0, 0.0, 0.0, 0.0, 0.0, 0.0))))
    changes.sort(key=lambda c: _ROLE_ORDER.get(c.role, 2))  # stable: compass order kept within a role
    return UploadPlan(firmware.name, tuple(changes), tuple(commands), tuple(notes))


def plan_from_values(autopilot: str, targets: Mapping[str, float], current: Mapping[str, float | None],
                     param_types: Mapping[str, int] | None = None) -> UploadPlan:
    """A plan that writes ``targets`` (e.g. a backup being restored) in the safe role order."""
    types = param_types or {}
    changes = [ParamChange(name, current.get(name), stored_value(value, types.get(name, 9)), types.get(name, 9),
                           None, param_role(name)) for name, value in targets.items()]
    changes.sort(key=lambda c: _ROLE_ORDER.get(c.role, 2))
    return UploadPlan(autopilot, tuple(changes))


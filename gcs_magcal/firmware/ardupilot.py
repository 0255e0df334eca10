"""ArduPilot: COMPASS_* parameters, streamed fields already corrected.

Forward model (AP_Compass_Backend.cpp ``correct_field``), body frame, milligauss::

    streamed = M · (s · (raw + OFS)) + MOT_term
    M = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]]   (DIA all 0 → 1,1,1)
    s = SCALE if 1/1.5 ≤ SCALE ≤ 1.5 else 1                                    (0 = unset)
    MOT_term = MOT · throttle (MOTCT = 1) | MOT · current_A (MOTCT = 2) | 0

RAW_IMU / SCALED_IMU2 / SCALED_IMU3 carry ``streamed`` of the priority-1/2/3 compass as int16 mG
(truncated), so the fitting frame's raw field is the full inverse (MAVProxy ``remove_offsets``)::

    raw = M⁻¹ (streamed − MOT_term) / s − OFS

Builds without COMPASS_SCALE, before 4.0, added MOT_term before M (3.x ``correct_field``:
``mag += offsets; mag += motor_offset; mag = mat * mag``), so there ``streamed = M (raw + OFS +
MOT_term)`` and ``raw = M⁻¹ streamed − MOT_term − OFS``. A DataFlash MAG row's own motor column
(``MotorState.logged_term_mg``) goes in the same place as the term computed from MOT.

Generations (bound with ``for_vehicle(names, complete=True)``): a complete list without
COMPASS_DIA*/ODI* (before soft iron) holds offsets only, M = I; without COMPASS_SCALE, s = 1 and
the motor term comes before M; without COMPASS_MOT* or COMPASS_MOTCT, no motor term; without
COMPASS_DEV_IDn a parameter set exists when its COMPASS_OFSn are listed (whether a sensor is
behind it only its stream can tell).

Encoding a fit ``corrected = A (raw − b)`` (µT; ×10 for mG) needs ``M·s = A`` and ``OFS = −10 b``.
The scale is split the way ArduPilot's own calibrator stores it (CompassCalibrator ``fix_radius``:
DIA/ODI describe the ellipsoid's shape, COMPASS_SCALE the ratio of expected to measured field):
``s = det(A)^(1/3)`` and ``M = A / s`` (det M = 1), so DIA stays near 1 and the firmware's
0.2 < DIA < 5 sanity window keeps its meaning. If that s falls outside the window the firmware
honours, SCALE is written 0 (unset) and all of A goes into M, which is then still exact.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.firmware.base import (
    UT_PER_UNIT,
    CalibrationUnknownError,
    CompassSlot,
    DeviceId,
    FirmwareBase,
    MotorState,
    as_rows,
    decode_device_id,
    float32,
    int_param,
    matrix_params,
    quantize_int16_mg,
    symmetric_matrix,
)
from gcs_magcal.firmware.profile import load_profile
from gcs_magcal.numbers import fmt

_MG_PER_UT = 1.0 / UT_PER_UNIT["mG"]  # 10
# An exactly-zero OFS vector reads as "not calibrated" to ArduPilot (AP_Compass ``configured``);
# this nudge (0.01 µT) is far below the 1 mG stream quantum.
_NONZERO_OFS_MG = 0.1

# ORIENT / EXTERNAL set the body frame the raw field is in (rotate_field), so a write of one
# leaves the samples until its echo in an unknown frame, as a write of the calibration does
_UNAPPLY_ROLES = {"offset", "diagonal", "offdiagonal", "motor", "scale", "orientation", "external"}
#: what a parameter the firmware does not have stands for (correct_field's identity)
_IDENTITY = {"offset": 0.0, "diagonal": 1.0, "offdiagonal": 0.0, "motor": 0.0}


class ArduPilotFirmware(FirmwareBase):
    """The ArduPilot profile (``mavlink_defs/ardupilot.toml``)."""

    def __init__(self) -> None:
        super().__init__(load_profile("ardupilot"))
        for i, inst in self._instances.items():
            for table in ("params", "alt_params"):
                for role, names in inst.get(table, {}).items():
                    self._register(role, names, i)
        for role, name in self.profile.globals.items():
            self._register(role, name, None)
        dev = self.profile.data["device_id"]
        self._id_layout = {
            "wide_layout": bool(dev.get("wide_layout", False)),
            "sensor_index_bus_types": tuple(dev.get("sensor_index_bus_types", ())),
        }

    # -- names -------------------------------------------------------------------------------

    def names(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None = None
    ) -> dict[str, Any]:
        """Role → parameter name(s) for compass ``stream_index`` as spelled on this vehicle.

        ``device_ids`` (here and in the other methods) is accepted for symmetry with PX4 and
        ignored: ArduPilot maps streams to parameter sets by priority index.
        """
        inst = self._check_index(stream_index)
        canon, alt = inst["params"], inst.get("alt_params", {})
        listed = self._listed(params)
        return {role: self._resolve(listed, canon[role], alt.get(role)) for role in canon}

    def with_device_ids(self, device_ids: Mapping[int, int]) -> ArduPilotFirmware:
        """ArduPilot maps streams to parameter sets by priority index, not by id: unchanged."""
        return self

    def affects_unapply(self, name: str) -> set[int]:
        """Stream indices whose un-apply depends on parameter ``name`` (globals: all)."""
        role, index = self._roles.get(name, (None, None))
        if role in ("motor_comp_type", "per_motor_enable"):
            return set(self._instances)
        if role in _UNAPPLY_ROLES and index is not None:
            return {index}
        return set()

    # -- inventory ---------------------------------------------------------------------------

    def decode_device_id(self, device_id: int) -> DeviceId:
        """COMPASS_DEV_IDn split into bus type, bus, address, driver (ArduPilot names)."""
        return decode_device_id(device_id, self.profile.bus_types, self.profile.devtypes, **self._id_layout)

    def compass_slots(
        self, params: Mapping[str, float], device_ids: Mapping[int, int] | None = None
    ) -> list[CompassSlot]:
        """One entry per stream (= priority) index. The parameter set index equals it after boot.

        Caveat: COMPASS_PRIOn_ID changes take effect at reboot, so a PRIOn_ID that differs from
        DEV_IDn means the mapping in force is not the one the parameters describe; noted.
        """
        enable = params.get(self.profile.globals["enable"])
        slots = []
        for i, inst in self._instances.items():
            n = self.names(params, i)
            dev = int_param(params.get(n["device_id"]))
            # no COMPASS_DEV_IDn on this firmware: the set exists when its offsets do
            exists = dev != 0 or (self.absent(n["device_id"]) and not any(map(self.absent, n["offset"])))
            use = params.get(n["use"])
            ext = params.get(n["external"])
            orient = params.get(n["orientation"])
            prio_id = int_param(params.get(n["priority_id"]), None)
            notes = []
            if prio_id is not None and prio_id != 0 and prio_id != dev:
                notes.append(
                    f"{n['priority_id']} = {prio_id} but {n['device_id']} = {dev}: priorities change at "
                    "reboot, so this stream may not be the compass the priority list names"
                )
            slots.append(
                CompassSlot(
                    stream_index=i,
                    message=inst["message"],
                    param_slot=i,
                    device_id=dev,
                    device=self.decode_device_id(dev) if dev else None,
                    present=exists,
                    enabled=exists and (use is None or use != 0) and (enable is None or enable != 0),
                    external=None if ext is None else ext != 0,
                    orientation=int_param(orient, None),
                    priority=i,
                    names=n,
                    notes=tuple(notes),
                    source=inst["message"],
                )
            )
        return slots

    # -- the model ---------------------------------------------------------------------------

    def _model(
        self, params: Mapping[str, float], stream_index: int, motor: MotorState | None
    ) -> tuple[NDArray[np.float64], float, NDArray[np.float64], NDArray[np.float64]]:
        """(M, s, OFS mG, MOT_term mG) in force; raises CalibrationUnknownError when not knowable."""
        n = self.names(params, stream_index)
        ofs = self._values(params, n["offset"], _IDENTITY["offset"])
        dia = self._values(params, n["diagonal"], _IDENTITY["diagonal"])
        odi = self._values(params, n["offdiagonal"], _IDENTITY["offdiagonal"])
        missing = [name for name, v in zip(n["offset"] + n["diagonal"] + n["offdiagonal"], ofs + dia + odi,
                                           strict=True) if v is None]
        # with a complete list, SCALE and MOTCT the vehicle has but that were not read yet are
        # unknown too (a download sends them after the offsets); without one, unread means unset
        missing += [name for name in (n["scale"], self.profile.globals["motor_comp_type"])
                    if self.params_complete and name not in params and not self.absent(name)]
        if missing:
            raise CalibrationUnknownError(
                f"the calibration in force for compass {stream_index} is unknown: {', '.join(missing)} not read",
                hint="read the COMPASS_* parameters before collecting samples",
            )
        d = np.array(dia, dtype=float)
        if not np.any(d):
            d = np.ones(3)  # the firmware's own substitution for an all-zero DIA
        ox, oy, oz = odi
        M = np.array([[d[0], ox, oy], [ox, d[1], oz], [oy, oz, d[2]]], dtype=float)
        # a damaged log (or a broken vehicle) can hold values no correction can be undone from:
        # the samples under them are unusable, not a reason to stop
        if not (np.all(np.isfinite(M)) and np.all(np.isfinite(ofs)) and np.linalg.cond(M) < 1e12):
            raise CalibrationUnknownError(
                f"the calibration in force for compass {stream_index} cannot be undone: "
                f"{', '.join(n['offset'] + n['diagonal'] + n['offdiagonal'])} are not finite or make a singular matrix",
                hint="check these COMPASS_* values; samples collected under them are not used",
            )
        scale = params.get(n["scale"])
        s = float(scale) if scale is not None and self.scale_honoured(float(scale)) else 1.0
        return M, s, np.array(ofs, dtype=float), self._motor_term_mg(params, stream_index, n, motor)

    def _motor_before_matrix(self, params: Mapping[str, float], stream_index: int) -> bool:
        """Builds without COMPASS_SCALE (before ArduPilot 4.0) added MOT·thr before M, not after.

        Known from a complete list; otherwise guessed from the values read (SCALE not among them)."""
        scale = self.names(params, stream_index)["scale"]
        if self.params_complete:
            return self.absent(scale)
        return bool(params) and scale not in params

    def scale_honoured(self, scale: float) -> bool:
        """ArduPilot ``have_scale_factor``: SCALE is used only inside [1/1.5, 1.5]."""
        return self.limits["scale_min"] <= scale <= self.limits["scale_max"]

    def _motor_term_mg(
        self, params: Mapping[str, float], stream_index: int, n: dict[str, Any], motor: MotorState | None
    ) -> NDArray[np.float64]:
        motor = motor or MotorState()
        if motor.logged_term_mg is not None:  # the exact term the firmware added (per-motor included)
            return np.array(motor.logged_term_mg, dtype=float)
        g = self.profile.globals
        if stream_index == 0 and int_param(params.get(g["per_motor_enable"])) != 0 and motor.armed:
            raise CalibrationUnknownError(
                "per-motor compass compensation (COMPASS_PMOT_EN) is active while armed: its term is unknown",
                hint="calibrate disarmed",
            )
        motct_value = params.get(g["motor_comp_type"])
        motct = int_param(motct_value)
        if motct_value is not None and not np.isfinite(motct_value):
            raise CalibrationUnknownError(f"COMPASS_MOTCT = {motct_value} is not a compensation type gcs-magcal knows")
        if motct == 0:
            return np.zeros(3)
        mot = self._values(params, n["motor"], _IDENTITY["motor"])
        if any(v is None for v in mot):
            raise CalibrationUnknownError(
                f"COMPASS_MOTCT = {motct} but the motor compensation of compass {stream_index} was not read",
                hint="read the COMPASS_MOT* parameters",
            )
        mot_v = np.array(mot, dtype=float)
        if not np.any(mot_v):
            return np.zeros(3)
        if motct == 1:
            if motor.throttle is not None:
                return mot_v * float(motor.throttle)
            if motor.armed:
                raise CalibrationUnknownError(
                    "throttle-based compass motor compensation is active while armed and the throttle is unknown",
                    hint="calibrate disarmed",
                )
            return np.zeros(3)  # disarmed: throttle is 0
        if motct == 2:
            if motor.current_a is None:
                raise CalibrationUnknownError(
                    "current-based compass motor compensation (COMPASS_MOTCT = 2) is active but the battery "
                    "current is unknown",
                    hint="stream SYS_STATUS so the current is known, or set COMPASS_MOTCT = 0 while calibrating",
                )
            return mot_v * float(motor.current_a)
        raise CalibrationUnknownError(f"COMPASS_MOTCT = {motct} is not a compensation type gcs-magcal knows")

    def current_calibration(
        self, params: Mapping[str, float], stream_index: int, *,
        device_ids: Mapping[int, int] | None = None, field_strength_ut: float = float("nan"),
    ) -> Calibration:
        """The calibration in force as ``corrected = A (raw − b)`` in µT: A = s·M, b = −OFS/10.

        The motor term is not part of it. The firmware stores no field strength: pass the
        expected one (IGRF) or get NaN.
        """
        M, s, ofs_mg, _ = self._model(params, stream_index, MotorState(throttle=0.0, current_a=0.0))
        return Calibration(-ofs_mg / _MG_PER_UT, s * M, field_strength_ut)

    def apply(
        self, raw_ut: ArrayLike, params: Mapping[str, float], stream_index: int, *,
        motor: MotorState | None = None, quantize: bool = False, device_ids: Mapping[int, int] | None = None,
    ) -> NDArray[np.float64]:
        """The firmware's forward model: raw body field (µT) → streamed field (µT).

        ``quantize`` mimics the wire: int16 milligauss, truncated toward zero.
        """
        rows, single = as_rows(raw_ut)
        M, s, ofs_mg, mot_mg = self._model(params, stream_index, motor)
        if self._motor_before_matrix(params, stream_index):
            out_mg = (rows * _MG_PER_UT + ofs_mg + mot_mg) @ M.T
        else:
            out_mg = (s * (rows * _MG_PER_UT + ofs_mg)) @ M.T + mot_mg
        if quantize:
            out_mg = quantize_int16_mg(out_mg)
        out = out_mg / _MG_PER_UT
        return out[0] if single else out

    def correct(
        self, raw_ut: ArrayLike, params: Mapping[str, float], stream_index: int, *,
        motor: MotorState | None = None, device_ids: Mapping[int, int] | None = None,
    ) -> NDArray[np.float64]:
        """The corrected field the firmware uses: on ArduPilot that is what it streams."""
        return self.apply(raw_ut, params, stream_index, motor=motor)

    def unapply(
        self, streamed_ut: ArrayLike, params: Mapping[str, float], stream_index: int, *,
        motor: MotorState | None = None, device_ids: Mapping[int, int] | None = None,
    ) -> NDArray[np.float64]:
        """Streamed (corrected) field → raw body field, µT: ``raw = M⁻¹(streamed − MOT)/s − OFS``."""
        rows, single = as_rows(streamed_ut)
        M, s, ofs_mg, mot_mg = self._model(params, stream_index, motor)
        if self._motor_before_matrix(params, stream_index):
            raw_mg = np.linalg.solve(M, (rows * _MG_PER_UT).T).T - mot_mg - ofs_mg
        else:
            raw_mg = np.linalg.solve(M, (rows * _MG_PER_UT - mot_mg).T).T / s - ofs_mg
        out = raw_mg / _MG_PER_UT
        return out[0] if single else out

    def unapply_affine(
        self, params: Mapping[str, float], stream_index: int, *, motor: MotorState | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`unapply` as ``raw = L @ streamed + c`` (µT), for callers that cache it."""
        L = self.unapply(np.eye(3), params, stream_index, motor=motor)
        c = self.unapply(np.zeros(3), params, stream_index, motor=motor)
        return (L - c).T, c

    # -- encoding ----------------------------------------------------------------------------

    def encode(
        self, calibration: Calibration, params: Mapping[str, float], stream_index: int, *,
        device_ids: Mapping[int, int] | None = None,
    ) -> dict[str, float]:
        """COMPASS_* values (float32-exact) for ``calibration``; order: DIA, ODI, SCALE, then OFS.

        That order is the safe write order (the shape first, offsets last). MOT, ORIENT and the
        device id are left alone: the fit is in the body frame after ORIENT, before MOT. Only
        parameters this firmware has are written (:meth:`model_capacity`); a matrix it cannot
        hold is refused (FirmwareError), never silently dropped.
        """
        n = self.names(params, stream_index)
        A = symmetric_matrix(calibration.matrix, "soft-iron")
        det = float(np.linalg.det(A))
        if det <= 0:
            raise CalibrationUnknownError("the soft-iron matrix is not positive definite; it cannot be encoded")
        capacity = self.model_capacity(params, stream_index)
        self._representable(A, capacity, stream_index)
        s = float32(det ** (1.0 / 3.0))
        # builds before 4.0 have no COMPASS_SCALE (a complete list shows it; else guessed from the values)
        has_scale = not self.absent(n["scale"]) if self.params_complete else n["scale"] in params or not params
        if has_scale and self.scale_honoured(s):
            s_param, s_eff = s, s
        else:
            s_param, s_eff = 0.0, 1.0
        M = A / s_eff
        ofs = [float32(-_MG_PER_UT * b) for b in calibration.offset]
        if not any(ofs):
            ofs[0] = _NONZERO_OFS_MG
        # only what this firmware has: no DIA/ODI before soft iron (M = I is then implied)
        out = matrix_params(n["diagonal"], n["offdiagonal"], M, capacity)
        if has_scale:
            out[n["scale"]] = s_param
        for name, value in zip(n["offset"], ofs, strict=True):
            out[name] = value
        return out

    def check(
        self, encoded: Mapping[str, float], params: Mapping[str, float], stream_index: int, *,
        device_ids: Mapping[int, int] | None = None,
    ) -> list[str]:
        """Why the firmware would reject these values (empty when it would not).

        Mirrors CompassCalibrator ``fit_acceptable`` (|OFS_i| < COMPASS_OFFS_MAX, 0.2 < DIA_i < 5,
        |ODI_i| < 1) and the arming check on the OFS vector length.
        """
        merged = {**params, **encoded}
        n = self.names(merged, stream_index)
        lim = self.limits
        offs_max = float(merged.get(self.profile.globals["offsets_max"]) or lim["offsets_max_default_mg"])
        reasons = []
        ofs = np.array([merged.get(k, 0.0) for k in n["offset"]], dtype=float)
        for name, v in zip(n["offset"], ofs, strict=True):
            if abs(v) >= offs_max:
                reasons.append(f"{name} = {fmt(v, 0)} mG is beyond COMPASS_OFFS_MAX ({fmt(offs_max, 0)} mG)")
        if np.linalg.norm(ofs) > offs_max and not reasons:
            reasons.append(f"the offset vector is {fmt(np.linalg.norm(ofs), 0)} mG long, beyond COMPASS_OFFS_MAX "
                           f"({fmt(offs_max, 0)} mG): arming would fail")
        for name in n["diagonal"]:
            v = float(merged.get(name, 1.0))
            if not lim["diagonal_min"] < v < lim["diagonal_max"]:
                reasons.append(f"{name} = {fmt(v, 3)} is outside ({lim['diagonal_min']}, {lim['diagonal_max']})")
        for name in n["offdiagonal"]:
            v = float(merged.get(name, 0.0))
            if abs(v) >= lim["offdiagonal_abs_max"]:
                reasons.append(f"|{name}| = {fmt(abs(v), 3)} is not below {lim['offdiagonal_abs_max']}")
        return reasons

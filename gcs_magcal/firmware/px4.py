"""PX4: CAL_MAGn_* parameters, streamed fields raw.

SCALED_IMU / SCALED_IMU2 / SCALED_IMU3 carry sensor_mag uORB instance 0/1/2 as int16 mG in the
driver-rotated sensor frame, *before* any calibration, so un-applying is the identity. The
firmware corrects (Magnetometer.hpp ``Correct``), gauss::

    corrected_body = R · S · ((raw + power · COMP) − OFF)
    S = [[XSCALE, XODIAG, YODIAG], [XODIAG, YSCALE, ZODIAG], [YODIAG, ZODIAG, ZSCALE]]

with R from CAL_MAGn_ROT (−1: board rotation). A fit ``corrected = A (raw − b)`` in µT in the
sensor frame divides by 100 on both sides to reach gauss, so ``S = A`` (dimensionless — the
same unit on both sides) and ``OFF = b / 100`` G. R stays as it is: the fit lives in the frame
before R, exactly where PX4 applies S and OFF.

Slots: PX4 uses the CAL_MAGk whose CAL_MAGk_ID equals the sensor's device id, not the stream
index. SCALED_IMU* do not carry device ids, so pass ``device_ids`` (stream index → id) when you
know them; without it the convention PX4's own onboard calibration enforces (CAL_MAGi ↔ uORB
instance i) is assumed and the slot is marked ``slot_assumed``.

Generations (bound with ``for_vehicle(names, complete=True)``): a complete list without
CAL_MAGn_xODIAG (PX4 before 1.12) holds offsets and scales only, S diagonal; without
CAL_MAGn_PRIO every sensor with a slot is enabled; without CAL_MAGn_xCOMP or CAL_MAG_COMP_TYP
no power compensation. A parameter of an unused slot (PX4 hides CAL_MAG2/3 other than ID and
ROT) is never needed: a slot whose ID is 0 holds no sensor.
"""

from __future__ import annotations

import copy
import itertools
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
    SlotError,
    as_rows,
    decode_device_id,
    float32,
    matrix_params,
    quantize_int16_mg,
    symmetric_matrix,
)
from gcs_magcal.firmware.profile import load_profile
from gcs_magcal.numbers import fmt

_UT_PER_G = UT_PER_UNIT["G"]  # 100
_MG_PER_UT = 1.0 / UT_PER_UNIT["mG"]  # 10
#: what a parameter the firmware does not have stands for (Magnetometer::Correct's identity)
_IDENTITY = {"offset": 0.0, "scale": 1.0, "offdiagonal": 0.0, "power_comp": 0.0}


class PX4Firmware(FirmwareBase):
    """The PX4 profile (``mavlink_defs/px4.toml``)."""

    _DIAGONAL_ROLE = "scale"

    def __init__(self) -> None:
        super().__init__(load_profile("px4"))
        self.device_ids: dict[int, int] = {}  # stream index → sensor device id, when known
        self._slots = {s["index"]: s["params"] for s in self.profile.data["slot"]}
        for slot in self._slots.values():
            for role, names in slot.items():
                self._register(role, names, None)
        for role, name in self.profile.globals.items():
            self._register(role, name, None)

    def with_device_ids(self, device_ids: Mapping[int, int]) -> PX4Firmware:
        """A copy bound to this vehicle's sensors (stream index → device id): every method then
        finds slots by CAL_MAGk_ID. Ids given here win over earlier ones; the shared
        ``get_firmware("px4")`` instance is never changed."""
        bound = copy.copy(self)
        bound.device_ids = {**self.device_ids, **{int(k): int(v) for k, v in device_ids.items()}}
        return bound

    def match_slots(
        self, raw_by_stream: Mapping[int, ArrayLike], params: Mapping[str, float], *, min_ratio: float = 2.0
    ) -> dict[int, int]:
        """Stream index → device id, inferred from which slot's calibration fits which sensor.

        For every one-to-one pairing of streams with populated CAL_MAGk slots, each stream's raw
        samples are corrected with its slot's S and OFF and the relative spread of |corrected|
        (std / mean) is summed. A sensor corrected with its own slot's calibration lies on a
        sphere; with another sensor's hard iron it does not. The best pairing is returned only
        when its total spread is at least ``min_ratio`` times smaller than the next best
        (otherwise {} — e.g. when all slots still hold the same default calibration).
        Needs samples covering many directions (after collection), at least 20 per stream.
        """
        streams = [i for i, raw in raw_by_stream.items() if np.asarray(raw).reshape(-1, 3).shape[0] >= 20]
        slots = [k for k, n in self._slots.items() if int(params.get(n["device_id"]) or 0) != 0]
        if not streams or len(slots) < len(streams):
            return {}
        spread: dict[tuple[int, int], float] = {}
        for i in streams:
            raw_g = np.asarray(raw_by_stream[i], dtype=float).reshape(-1, 3) / _UT_PER_G
            for k in slots:
                values = self._slot_values(params, k)
                if None in values:
                    return {}
                off, d, o = np.array(values[:3]), values[3:6], values[6:]
                S = np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]])
                norms = np.linalg.norm((raw_g - off) @ S.T, axis=1)
                spread[i, k] = float(np.std(norms) / max(np.mean(norms), 1e-12))
        totals = sorted(
            (sum(spread[i, k] for i, k in zip(streams, perm, strict=True)), perm)
            for perm in itertools.permutations(slots, len(streams))
        )
        if len(totals) > 1 and totals[1][0] < min_ratio * totals[0][0]:
            return {}
        best = totals[0][1]
        return {i: int(params[self._slots[k]["device_id"]]) for i, k in zip(streams, best, strict=True)}

    def affects_unapply(self, name: str) -> set[int]:
        """Nothing: the stream is raw, so no parameter changes what un-applying does."""
        return set()

    def names(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None = None
    ) -> dict[str, Any]:
        """Role → parameter name(s) of the slot compass ``stream_index`` uses ({} when none)."""
        k, _, _ = self.slot_for(params, stream_index, device_ids)
        return {} if k is None else self.slot_names(k)

    def device_ids_from_reports(self, reports: Mapping[int, Any], params: Mapping[str, float]) -> dict[int, int]:
        """Stream index → device id, read off PX4's MAG_CAL_REPORT messages.

        PX4 sends MAG_CAL_REPORT on parameter updates, one per calibrated sensor, with
        ``compass_id`` = uORB instance (= stream index) and the offsets/scales of the slot that
        holds that sensor (MAG_CAL_REPORT.hpp). A report whose nine values match exactly one
        CAL_MAGk (to float32 precision) names that slot's CAL_MAGk_ID as the sensor's id;
        ambiguous or unmatched reports are left out.
        """
        out: dict[int, int] = {}
        for stream_index, rep in reports.items():
            got = np.array([rep.ofs_x, rep.ofs_y, rep.ofs_z, rep.diag_x, rep.diag_y, rep.diag_z,
                            rep.offdiag_x, rep.offdiag_y, rep.offdiag_z], dtype=float)
            matches = []
            for k, n in self._slots.items():
                values = self._slot_values(params, k)
                dev = int(params.get(n["device_id"]) or 0)
                if dev and None not in values and np.allclose(got, np.array(values, dtype=float),
                                                              rtol=1e-6, atol=1e-7):
                    matches.append(dev)
            if len(matches) == 1:
                out[int(stream_index)] = matches[0]
        return out

    def _slot_values(self, params: Mapping[str, float], slot: int) -> list[float | None]:
        """OFF (3), SCALE (3), ODIAG (3) of a slot; identity where the firmware lacks them, None
        where they are unknown."""
        n = self._slots[slot]
        return [value for role in ("offset", "scale", "offdiagonal")
                for value in self._values(params, n[role], _IDENTITY[role])]

    def slot_names(self, slot: int) -> dict[str, Any]:
        """Role → parameter name(s) of calibration slot CAL_MAG<slot>."""
        try:
            return dict(self._slots[slot])
        except KeyError:
            raise SlotError(f"PX4 has no calibration slot CAL_MAG{slot}") from None

    # -- inventory ---------------------------------------------------------------------------

    def decode_device_id(self, device_id: int) -> DeviceId:
        """CAL_MAGn_ID split into bus type, bus, address, driver (PX4 names)."""
        return decode_device_id(device_id, self.profile.bus_types, self.profile.devtypes)

    def slot_for(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None = None
    ) -> tuple[int | None, int, bool]:
        """(CAL_MAGk index or None, device id, assumed) for stream ``stream_index``.

        With a device id for the stream (``device_ids``, else the ids this instance is bound to
        by :meth:`with_device_ids`) the slot is the k whose CAL_MAGk_ID equals it (PX4
        FindCurrentCalibrationIndex); without, k = stream index (assumed).
        """
        self._check_index(stream_index)
        device_ids = self.device_ids if device_ids is None else device_ids
        if stream_index in device_ids:
            dev = int(device_ids[stream_index])
            for k, names in self._slots.items():
                if dev != 0 and int(params.get(names["device_id"]) or 0) == dev:
                    return k, dev, False
            return None, dev, False
        k = stream_index
        return k, int(params.get(self._slots[k]["device_id"]) or 0), True

    def compass_slots(
        self, params: Mapping[str, float], device_ids: Mapping[int, int] | None = None
    ) -> list[CompassSlot]:
        """One entry per stream index, matched to its CAL_MAGk slot (see :meth:`slot_for`)."""
        lim = self.limits
        out = []
        for i, inst in self._instances.items():
            k, dev, assumed = self.slot_for(params, i, device_ids)
            names = self._slots[k] if k is not None else {}
            prio = params.get(names["priority"]) if names else None
            rot = params.get(names["rotation"]) if names else None
            notes = []
            if assumed and dev:
                notes.append(f"slot CAL_MAG{k} assumed from the stream index (device id not on the wire)")
            if k is None:
                notes.append(f"no CAL_MAGk_ID holds device {dev}: PX4 runs this sensor uncalibrated")
            out.append(
                CompassSlot(
                    stream_index=i,
                    message=inst["message"],
                    param_slot=k,
                    device_id=dev,
                    device=self.decode_device_id(dev) if dev else None,
                    present=dev != 0,
                    enabled=dev != 0 and (prio is None or int(prio) != lim["priority_disabled"]),
                    external=None if rot is None else int(rot) != lim["rotation_internal"],
                    orientation=None if rot is None else int(rot),
                    priority=None if prio is None else int(prio),
                    slot_assumed=assumed,
                    names=names,
                    notes=tuple(notes),
                    source=inst["message"] if k is None else f"CAL_MAG{k}",
                )
            )
        return out

    # -- the model ---------------------------------------------------------------------------

    def _slot_model(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any] | None]:
        """(S, OFF in G, slot names) in force; identity when no slot holds the sensor."""
        k, dev, _ = self.slot_for(params, stream_index, device_ids)
        if k is None or dev == 0:
            return np.eye(3), np.zeros(3), None
        n = self._slots[k]
        values = self._slot_values(params, k)
        missing = [name for name, v in zip(n["offset"] + n["scale"] + n["offdiagonal"], values, strict=True)
                   if v is None]
        if missing:
            raise CalibrationUnknownError(
                f"the calibration in force for compass {stream_index} is unknown: {', '.join(missing)} not read",
                hint="read the CAL_MAG* parameters first",
            )
        off, diag, (xo, yo, zo) = values[:3], values[3:6], values[6:]
        S = np.array([[diag[0], xo, yo], [xo, diag[1], zo], [yo, zo, diag[2]]], dtype=float)
        return S, np.array(off, dtype=float), n

    def current_calibration(
        self, params: Mapping[str, float], stream_index: int, *,
        device_ids: Mapping[int, int] | None = None, field_strength_ut: float = float("nan"),
    ) -> Calibration:
        """The calibration in force, sensor frame, µT: A = S, b = 100 · OFF (COMP term excluded)."""
        S, off_g, _ = self._slot_model(params, stream_index, device_ids)
        return Calibration(off_g * _UT_PER_G, S, field_strength_ut)

    def unapply(
        self, streamed_ut: ArrayLike, params: Mapping[str, float], stream_index: int, **_: Any
    ) -> NDArray[np.float64]:
        """Identity: SCALED_IMU* is already the raw sensor-frame field."""
        self._check_index(stream_index)
        return np.array(streamed_ut, dtype=float)

    def unapply_affine(
        self, params: Mapping[str, float], stream_index: int, **_: Any
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`unapply` as ``raw = L @ streamed + c``: L = I, c = 0."""
        self._check_index(stream_index)
        return np.eye(3), np.zeros(3)

    def apply(
        self, raw_ut: ArrayLike, params: Mapping[str, float], stream_index: int, *, quantize: bool = False, **_: Any
    ) -> NDArray[np.float64]:
        """What SCALED_IMU* carries for a raw field: the raw field itself (int16 mG when quantized)."""
        self._check_index(stream_index)
        out = np.array(raw_ut, dtype=float)
        if quantize:
            out = quantize_int16_mg(out * _MG_PER_UT) / _MG_PER_UT
        return out

    def correct(
        self, raw_ut: ArrayLike, params: Mapping[str, float], stream_index: int, *,
        device_ids: Mapping[int, int] | None = None, motor: MotorState | None = None,
    ) -> NDArray[np.float64]:
        """PX4's correction in the sensor frame (before R), µT: ``S ((raw + power·COMP) − OFF)``.

        power: throttle (CAL_MAG_COMP_TYP = 1, only while armed) or battery current in kA (2, 3).
        """
        rows, single = as_rows(raw_ut)
        S, off_g, n = self._slot_model(params, stream_index, device_ids)
        comp = self._power_term_g(params, n, motor or MotorState())
        out = ((rows / _UT_PER_G + comp - off_g) @ S.T) * _UT_PER_G
        return out[0] if single else out

    def _power_term_g(self, params: Mapping[str, float], n: dict[str, Any] | None, motor: MotorState) -> NDArray:
        comp_type = int(params.get(self.profile.globals["power_comp_type"]) or 0)
        if n is None or comp_type == 0:
            return np.zeros(3)
        comp = np.array([params.get(name) or 0.0 for name in n["power_comp"]], dtype=float)  # absent: 0
        if not np.any(comp):
            return np.zeros(3)
        if comp_type == 1:
            return comp * float(motor.throttle or 0.0) if motor.armed else np.zeros(3)
        if motor.current_a is None:
            raise CalibrationUnknownError(
                "current-based magnetometer power compensation is active but the battery current is unknown"
            )
        return comp * float(motor.current_a) / 1000.0

    # -- encoding ----------------------------------------------------------------------------

    def encode(
        self, calibration: Calibration, params: Mapping[str, float], stream_index: int, *,
        device_ids: Mapping[int, int] | None = None,
    ) -> dict[str, float]:
        """CAL_MAGk_* values (float32-exact): SCALE and ODIAG first, then OFF.

        CAL_MAGk_ID, PRIO and ROT are left alone (the fit is in the frame before ROT). Only
        parameters this firmware has are written: no ODIAG before PX4 1.12 (a matrix with
        off-diagonals is then refused, FirmwareError, never silently cut).
        """
        k, dev, _ = self.slot_for(params, stream_index, device_ids)
        if k is None:
            raise SlotError(
                f"no CAL_MAGk_ID holds device {dev} of compass {stream_index}: there is no slot to write",
                hint="let PX4 assign a slot (reboot, or run its calibration once), then retry",
            )
        if dev == 0:
            raise SlotError(
                f"CAL_MAG{k}_ID is 0: compass {stream_index} has no calibration slot yet",
                hint="let PX4 assign a slot (reboot, or run its calibration once), then retry",
            )
        n = self._slots[k]
        S = symmetric_matrix(calibration.matrix, "soft-iron")
        capacity = self.model_capacity(params, stream_index, device_ids)
        self._representable(S, capacity, stream_index)
        out = matrix_params(n["scale"], n["offdiagonal"], S, capacity)
        for name, value in zip(n["offset"], calibration.offset / _UT_PER_G, strict=True):
            out[name] = float32(value)
        return out

    def check(
        self, encoded: Mapping[str, float], params: Mapping[str, float], stream_index: int, *,
        device_ids: Mapping[int, int] | None = None,
    ) -> list[str]:
        """Why PX4 would reject these values: SCALE outside [0.1, 3], S not positive definite."""
        k, _, _ = self.slot_for(params, stream_index, device_ids)
        if k is None:
            return [f"compass {stream_index} has no calibration slot"]
        merged = {**params, **encoded}
        n = self._slots[k]
        lim = self.limits
        reasons = []
        for name in n["scale"]:
            v = float(merged.get(name, 1.0))
            if not lim["scale_min"] <= v <= lim["scale_max"]:
                reasons.append(f"{name} = {fmt(v, 3)} is outside [{lim['scale_min']}, {lim['scale_max']}]")
        d = [float(merged.get(name, 1.0)) for name in n["scale"]]
        o = [float(merged.get(name, 0.0)) for name in n["offdiagonal"]]
        S = np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]])
        if np.linalg.eigvalsh(S).min() <= 0:
            reasons.append("the scale matrix is not positive definite")
        return reasons

    def notes(
        self, encoded: Mapping[str, float], params: Mapping[str, float], stream_index: int, *,
        device_ids: Mapping[int, int] | None = None,
    ) -> list[str]:
        """Soft findings: an assumed slot, large offsets (PX4 warns above 1.3 G), and changes too
        small to apply live.

        PX4 applies a new calibration live only when OFF moves by more than 0.005 G or SCALE/ODIAG
        by more than 0.01; smaller changes are echoed, stored, and take effect after a reboot.
        """
        k, _, assumed = self.slot_for(params, stream_index, device_ids)
        if k is None:
            return []
        n = self._slots[k]
        lim = self.limits
        merged = {**params, **encoded}
        out = []
        populated = sum(1 for m in self._slots.values() if int(params.get(m["device_id"]) or 0) != 0)
        if assumed and populated > 1:
            out.append(f"CAL_MAG{k} is assumed to belong to compass {stream_index} (stream index = slot): "
                       "PX4 matches slots by device id, which the stream does not carry")
        off = np.array([float(merged.get(name, 0.0)) for name in n["offset"]])
        if np.linalg.norm(off) > lim["offset_warn_g"]:
            out.append(f"offset length {fmt(np.linalg.norm(off))} G exceeds {lim['offset_warn_g']} G (PX4 warns)")
        for role, threshold in (("offset", lim["apply_threshold_offset_g"]), ("scale", lim["apply_threshold_scale"]),
                                ("offdiagonal", lim["apply_threshold_scale"])):
            for name in n[role]:
                if name in encoded and name in params:
                    delta = abs(float(encoded[name]) - float(params[name]))
                    if 0 < delta <= threshold:
                        out.append(f"{name} changes by {fmt(delta, 4)} (≤ {threshold}): "
                                   "PX4 applies it only after a reboot")
        return out

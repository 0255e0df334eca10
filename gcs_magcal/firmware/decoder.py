"""MagDecoder: messages in, :class:`Sample` out, with the calibration in force at each sample.

The decoder keeps its own copy of the vehicle's parameters and follows every PARAM_VALUE it is
shown, so a tlog that writes a calibration mid-session is un-applied with the values in force
at each sample's time. It also follows the vehicle state the motor term needs (HEARTBEAT armed
flag, SYS_STATUS battery current, VFR_HUD throttle), and on PX4 the MAG_CAL_REPORTs that tell
which calibration slot each stream's sensor uses.

A PARAM_SET seen for a parameter the un-apply depends on (the tool's own writes, recorded in
the tlog) makes that compass's samples *unknown* until the matching PARAM_VALUE arrives:
ArduPilot applies a value before it echoes it, so in between nobody knows which was in force.

Pass the firmware bound to the vehicle's parameter list (``Firmware.for_vehicle``, as the
session's ``firmware`` is after a complete ``ParamsRead``): then a calibration parameter the
vehicle does not have takes its identity default, one it has but not yet sent stays unknown.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from gcs_magcal.events import Sample
from gcs_magcal.firmware.base import (
    UT_PER_UNIT,
    CalibrationUnknownError,
    Firmware,
    MotorState,
    counts_to_ut,
    stream_rounding,
)

_MAV_MODE_FLAG_SAFETY_ARMED = 128
_MAV_AUTOPILOT_INVALID = 8
_MAV_TYPE_GCS = 6
_MAX_CACHED = 4096  # un-apply maps kept (stream × motor state)


def _name(param_id: Any) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).rstrip("\0")


def mag_columns(firmware: Firmware, message: str,
                columns: Mapping[str, np.ndarray]) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The bulk form of ``firmware.decode`` and ``message_time_us`` for columns of one
    magnetometer message type (a fast tlog reader's numpy records): (stream index, vehicle time
    µs (N,), field µT as streamed (N, 3), has-a-reading mask (N,)).

    As ``FirmwareBase.decode``: no reading in an all-zero triple (an absent compass) nor in a
    RAW_IMU from an IMU other than the first (its ``id`` extension field).
    """
    inst = next(i for i in firmware.profile.instances if i["message"] == message)
    counts = np.stack([columns[f].astype(float) for f in inst["fields"]], axis=1)
    present = counts.any(axis=1)
    if message == "RAW_IMU" and "id" in columns:
        present &= columns["id"] == 0
    stamp = columns[inst["time_field"]].astype(np.int64)
    time_us = stamp if inst["time_field"] == "time_usec" else stamp * 1000
    unit = UT_PER_UNIT[firmware.profile.data["stream_unit"]]
    field_ut = counts_to_ut(counts, unit, stream_rounding(firmware.profile))
    return int(inst["stream_index"]), time_us, field_ut, present


def apply_affine(affine: tuple[np.ndarray, np.ndarray], streamed_ut: np.ndarray) -> np.ndarray:
    """``raw = L·streamed + c`` for rows (N, 3), column by column (elementwise operations only),
    so a row gives the same bits whether it is un-applied alone or among many."""
    L, c = affine
    s = streamed_ut
    return s[:, 0:1] * L[:, 0] + s[:, 1:2] * L[:, 1] + s[:, 2:3] * L[:, 2] + c


def apply_affine_row(affine_rows: tuple[list[list[float]], list[float]], streamed_ut: list[float]) -> list[float]:
    """:func:`apply_affine` of one reading in plain floats (the live path, a message at a time):
    the same products and sums in the same order, so the same bits."""
    (l0, l1, l2), c = affine_rows
    s0, s1, s2 = streamed_ut
    return [s0 * l0[0] + s1 * l0[1] + s2 * l0[2] + c[0],
            s0 * l1[0] + s1 * l1[1] + s2 * l1[2] + c[1],
            s0 * l2[0] + s1 * l2[1] + s2 * l2[2] + c[2]]


class MagDecoder:
    """Turns magnetometer messages into samples for one vehicle (pinned interface, BRIEF §4)."""

    def __init__(self, firmware: Firmware, params: Mapping[str, float] | None = None) -> None:
        self.firmware = firmware
        self.params: dict[str, float] = dict(params or {})
        self.motor = MotorState()
        self._pending: dict[str, set[int]] = {}  # parameter → stream indices waiting for its echo
        self._cal_reports: dict[int, Any] = {}  # PX4 MAG_CAL_REPORT per compass_id, for device ids
        # Per (stream index, motor state), the un-apply as raw = L @ streamed + c, or why it is
        # unknown; dropped when a parameter changes.
        self._affine: dict[tuple[int, MotorState], tuple[np.ndarray, np.ndarray] | str] = {}
        self._affine_rows: dict[tuple[int, MotorState], Any] = {}  # the same as plain floats, for decode
        self._motor_free: dict[int, bool] = {}  # stream index → its un-apply ignores the motor state
        self._mapped = frozenset(firmware.known_params())

    def update_param(self, name: str, value: float) -> None:
        """Record a parameter value in force (from PARAM_VALUE, or a fetch)."""
        name = _name(name)
        if self.params.get(name) == float(value) and name not in self._pending:
            return  # the value already in force (a parameter download): the cached un-applies hold
        self.params[name] = float(value)
        self._pending.pop(name, None)
        if name in self._mapped:  # the un-apply reads only parameters the profile maps
            self._forget()

    def expect_change(self, name: str) -> None:
        """A PARAM_SET of ``name`` went out: its compass is unknown until the echo."""
        name = _name(name)
        indices = self.firmware.affects_unapply(name)
        if indices:
            self._pending[name] = set(indices)
            self._forget()

    def _forget(self) -> None:
        """The parameters in force changed: every cached un-apply is void."""
        self._affine.clear()
        self._affine_rows.clear()
        self._motor_free.clear()

    def update_motor(self, *, throttle: float | None = None, current_a: float | None = None,
                     armed: bool | None = None) -> None:
        """Set what is known of the motor state (None keeps the current value)."""
        m = self.motor
        new = MotorState(
            throttle=m.throttle if throttle is None else float(throttle),
            current_a=m.current_a if current_a is None else float(current_a),
            armed=m.armed if armed is None else bool(armed),
        )
        self.motor = new

    def _observe(self, msg: Any, kind: str) -> None:
        if kind == "PARAM_VALUE":
            self.update_param(msg.param_id, self.firmware.param_from_wire(msg.param_value, msg.param_type))
        elif kind == "PARAM_SET":
            self.expect_change(msg.param_id)
        elif kind == "HEARTBEAT":
            if msg.autopilot != _MAV_AUTOPILOT_INVALID and msg.type != _MAV_TYPE_GCS:
                self.update_motor(armed=bool(msg.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED))
        elif kind == "SYS_STATUS":
            if msg.current_battery >= 0:  # cA; −1 = not measured
                self.update_motor(current_a=msg.current_battery / 100.0)
        elif kind == "VFR_HUD":
            self.update_motor(throttle=msg.throttle / 100.0)
        elif kind == "MAG_CAL_REPORT":
            self._cal_reports[int(msg.compass_id)] = msg

    @property
    def device_ids(self) -> dict[int, int]:
        """Stream index → device id where the vehicle has told (PX4 MAG_CAL_REPORT; see
        ``PX4Firmware.device_ids_from_reports``); pass it to ``compass_slots(params, device_ids)``."""
        learn = getattr(self.firmware, "device_ids_from_reports", None)
        return learn(self._cal_reports, self.params) if learn is not None and self._cal_reports else {}

    def decode(self, msg: Any) -> Sample | None:
        """A :class:`Sample` for a magnetometer message; None for anything else (state is tracked)."""
        kind = msg.get_type()
        decoded = self.firmware.decode(msg)
        if decoded is None:
            self._observe(msg, kind)
            return None
        index, streamed = decoded
        time_us = self.firmware.message_time_us(msg)
        key = (index, self.motor)
        rows = self._affine_rows.get(key)
        if rows is None:
            affine = self.affine_at(index, self.motor)
            rows = affine if isinstance(affine, str) else (affine[0].tolist(), affine[1].tolist())
            self._affine_rows[key] = rows
        if isinstance(rows, str):
            return Sample(time_us, index, streamed.copy(), streamed, False, rows)
        return Sample(time_us, index, np.array(apply_affine_row(rows, streamed.tolist())), streamed, True, None)

    def unapply_rows(self, index: int, streamed_ut: np.ndarray) -> tuple[np.ndarray, bool, str | None]:
        """The bulk form of :meth:`decode` for rows (N, 3) of stream ``index`` streamed while the
        current state (parameters, pending writes, motor) was in force: (raw (N, 3), known, reason).
        """
        affine = self.affine_at(index, self.motor)
        if isinstance(affine, str):
            return streamed_ut.copy(), False, affine
        return apply_affine(affine, streamed_ut), True, None

    def affine_at(self, index: int, motor: MotorState) -> tuple[np.ndarray, np.ndarray] | str:
        """Stream ``index``'s un-apply ``(L, c)`` under the parameters in force and ``motor``, or
        the reason it is unknown (a write awaiting its echo, a parameter not read …); cached."""
        key = (index, motor)
        affine = self._affine.get(key)
        if affine is None:
            waiting = [name for name, indices in self._pending.items() if index in indices]
            if waiting:
                affine = f"waiting for the echo of {', '.join(sorted(waiting))}"
            else:
                try:
                    affine = self.firmware.unapply_affine(self.params, index, motor=motor)
                except CalibrationUnknownError as err:
                    affine = str(err)
            if len(self._affine) >= _MAX_CACHED:  # a long flight: currents and throttles without end
                self._affine.clear()
                self._affine_rows.clear()
            self._affine[key] = affine
        return affine

    def motor_matters(self, index: int) -> bool:
        """Whether stream ``index``'s un-apply depends on the motor state under the parameters in
        force (False lets a bulk reader skip following every throttle and current change).

        Both firmware models add the motor term linearly (MOT × throttle or × current) and
        otherwise only refuse some states (armed with per-motor compensation, an unknown
        throttle or current): so the un-apply ignores the motor state exactly when it is the same
        at the current state, at zero and at full throttle and current, armed or not, and at an
        unknown state, and none of them is refused.
        """
        free = self._motor_free.get(index)
        if free is None:
            probes = (self.motor, MotorState(0.0, 0.0, False), MotorState(1.0, 100.0, True), MotorState())
            try:
                maps = [self.firmware.unapply_affine(self.params, index, motor=m) for m in probes]
            except CalibrationUnknownError:
                free = False
            else:
                free = all(np.array_equal(L, maps[0][0]) and np.array_equal(c, maps[0][1]) for L, c in maps)
            self._motor_free[index] = free
        return not free

"""MagDecoder: messages in, :class:`Sample` out, with the calibration in force at each sample.

The decoder keeps its own copy of the vehicle's parameters and follows every PARAM_VALUE it is
shown, so a tlog that writes a calibration mid-session is un-applied with the values in force
at each sample's time. It also follows the vehicle state the motor term needs (HEARTBEAT armed
flag, SYS_STATUS battery current, VFR_HUD throttle), and on PX4 the MAG_CAL_REPORTs that tell
which calibration slot each stream's sensor uses.

A PARAM_SET seen for a parameter the un-apply depends on (the tool's own writes, recorded in
the tlog) makes that compass's samples *unknown* until the matching PARAM_VALUE arrives:
ArduPilot applies a value before it echoes it, so in between nobody knows which was in force.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from gcs_magcal.firmware.base import CalibrationUnknownError, Firmware, MotorState, Sample

_MAV_MODE_FLAG_SAFETY_ARMED = 128
_MAV_AUTOPILOT_INVALID = 8
_MAV_TYPE_GCS = 6


def _name(param_id: Any) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).rstrip("\0")


class MagDecoder:
    """Turns magnetometer messages into samples for one vehicle (pinned interface, BRIEF §4)."""

    def __init__(self, firmware: Firmware, params: Mapping[str, float] | None = None) -> None:
        self.firmware = firmware
        self.params: dict[str, float] = dict(params or {})
        self.motor = MotorState()
        self._pending: dict[str, set[int]] = {}  # parameter → stream indices waiting for its echo
        self._cal_reports: dict[int, Any] = {}  # PX4 MAG_CAL_REPORT per compass_id, for device ids
        # Per stream index, the un-apply as raw = L @ streamed + c; dropped on any state change.
        self._affine: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def update_param(self, name: str, value: float) -> None:
        """Record a parameter value in force (from PARAM_VALUE, or a fetch)."""
        name = _name(name)
        self.params[name] = float(value)
        self._pending.pop(name, None)
        self._affine.clear()

    def expect_change(self, name: str) -> None:
        """A PARAM_SET of ``name`` went out: its compass is unknown until the echo."""
        name = _name(name)
        indices = self.firmware.affects_unapply(name)
        if indices:
            self._pending[name] = set(indices)

    def update_motor(self, *, throttle: float | None = None, current_a: float | None = None,
                     armed: bool | None = None) -> None:
        """Set what is known of the motor state (None keeps the current value)."""
        m = self.motor
        new = MotorState(
            throttle=m.throttle if throttle is None else float(throttle),
            current_a=m.current_a if current_a is None else float(current_a),
            armed=m.armed if armed is None else bool(armed),
        )
        if new != m:
            self.motor = new
            self._affine.clear()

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
        waiting = [name for name, indices in self._pending.items() if index in indices]
        if waiting:
            return Sample(time_us, index, streamed.copy(), streamed, False,
                          f"waiting for the echo of {', '.join(sorted(waiting))}")
        affine = self._affine.get(index)
        if affine is None:
            try:
                affine = self.firmware.unapply_affine(self.params, index, motor=self.motor)
            except CalibrationUnknownError as err:
                return Sample(time_us, index, streamed.copy(), streamed, False, str(err))
            self._affine[index] = affine
        L, c = affine
        return Sample(time_us, index, L @ streamed + c, streamed, True)

"""From MAVLink messages (live or replayed) to session events, in arrival order.

One ordered stream matters: a PARAM_VALUE that changes the calibration in force must reach the
decoder before the next magnetometer message is un-applied, so magnetometer, attitude, position
and parameter messages all come through a single subscription and :class:`MessageEvents` turns
each into events. Attitude is taken from ATTITUDE_QUATERNION ([w, x, y, z], body → NED) or,
when only ATTITUDE is streamed, from its ZYX Euler angles; position from GLOBAL_POSITION_INT
(1e-7 deg, mm) or a GPS_RAW_INT with at least a 2D fix.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from gcs_magcal.attitude import q_from_euler
from gcs_magcal.session import events as ev

ATTITUDE_TYPES = frozenset({"ATTITUDE_QUATERNION", "ATTITUDE"})
POSITION_TYPES = frozenset({"GLOBAL_POSITION_INT", "GPS_RAW_INT"})
#: what MagDecoder follows besides the magnetometers (parameters, arming, current, throttle)
DECODER_TYPES = frozenset({"PARAM_VALUE", "PARAM_SET", "HEARTBEAT", "SYS_STATUS", "VFR_HUD", "MAG_CAL_REPORT"})
#: MAVLink message ids the runner asks the vehicle to stream besides the magnetometers
AUX_MESSAGE_IDS = {"ATTITUDE_QUATERNION": 31, "ATTITUDE": 30, "GLOBAL_POSITION_INT": 33, "MAG_CAL_REPORT": 192}


def message_types(firmware: Any) -> set[str]:
    """Every message type a session subscribes to for ``firmware``."""
    return set(firmware.mag_messages) | ATTITUDE_TYPES | POSITION_TYPES | DECODER_TYPES


def _param_name(msg: Any) -> str:
    name = msg.param_id
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    return name.rstrip("\x00")


class MessageEvents:
    """Turns messages into events; ``decoder`` (a ``MagDecoder``) sees every message, in order."""

    def __init__(self, firmware: Any, decoder: Any) -> None:
        self.firmware = firmware
        self.decoder = decoder
        self._have_quaternion = False
        self._device_ids: dict[int, int] = {}
        self.counts: dict[str, int] = {}

    def events(self, msg: Any) -> Iterator[Any]:
        kind = msg.get_type()
        self.counts[kind] = self.counts.get(kind, 0) + 1
        # the decoder sees every message: it follows parameters, arming, current and throttle
        sample = self.decoder.decode(msg)
        if sample is not None:
            yield ev.SampleEvent(sample)
        elif kind == "PARAM_VALUE":
            yield ev.ParamEvent(_param_name(msg), self.firmware.param_from_wire(float(msg.param_value),
                                                                                int(msg.param_type)))
        elif kind == "MAG_CAL_REPORT":
            ids = dict(self.decoder.device_ids)  # PX4: the report names the slot, so the sensor
            if ids and ids != self._device_ids:
                self._device_ids = ids
                yield ev.DeviceIdsEvent(ids)
        elif kind == "ATTITUDE_QUATERNION":
            self._have_quaternion = True
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
            if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
                yield ev.AttitudeEvent(int(msg.time_boot_ms) * 1000, q / np.linalg.norm(q))
        elif kind == "ATTITUDE" and not self._have_quaternion:
            angles = (msg.roll, msg.pitch, msg.yaw)
            if np.all(np.isfinite(angles)):
                yield ev.AttitudeEvent(int(msg.time_boot_ms) * 1000, q_from_euler(*angles))
        elif kind == "GLOBAL_POSITION_INT":
            if msg.lat != 0 or msg.lon != 0:
                yield ev.PositionEvent(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
        elif kind == "GPS_RAW_INT" and msg.fix_type >= 2:
            yield ev.PositionEvent(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)

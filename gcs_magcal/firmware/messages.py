"""From MAVLink messages (live or replayed) to session events, in arrival order.

One ordered stream matters: a PARAM_VALUE that changes the calibration in force must reach the
decoder before the next magnetometer message is un-applied, so magnetometer, attitude, position
and parameter messages all come through a single subscription and :class:`MessageEvents` turns
each into events. Attitude is taken from ATTITUDE_QUATERNION ([w, x, y, z], body → NED) or,
when only ATTITUDE is streamed, from its ZYX Euler angles; position from GLOBAL_POSITION_INT
(1e-7 deg, mm) or a GPS_RAW_INT with at least a 2D fix.

The autopilot's own calibrator (MAG_CAL_PROGRESS / MAG_CAL_REPORT, the MAG_CAL commands and
their COMMAND_ACKs, PX4's ``[cal]`` STATUSTEXT protocol) and the firmware version
(AUTOPILOT_VERSION, the version STATUSTEXT) become :class:`~.events.OnboardEvent` and
:class:`~.events.FirmwareVersionEvent` through :class:`gcs_magcal.firmware.onboard.OnboardMonitor`.

Only the vehicle's messages count as the vehicle's. With ``target_system`` given, a message
from another system is ignored, except a COMMAND_LONG addressed to the vehicle: in a tlog that is
a ground station's request (system 255 …), and it says who started or accepted a calibration.
A reader that wants those subscribes with ``any_system=True`` and passes ``target_system``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from gcs_magcal import events as ev
from gcs_magcal.attitude import q_from_euler
from gcs_magcal.firmware.onboard import OnboardMonitor

ATTITUDE_TYPES = frozenset({"ATTITUDE_QUATERNION", "ATTITUDE"})
POSITION_TYPES = frozenset({"GLOBAL_POSITION_INT", "GPS_RAW_INT"})
#: what MagDecoder follows besides the magnetometers (parameters, arming, current, throttle)
DECODER_TYPES = frozenset({"PARAM_VALUE", "PARAM_SET", "HEARTBEAT", "SYS_STATUS", "VFR_HUD", "MAG_CAL_REPORT"})
#: the onboard calibrator's traffic and the firmware's version
ONBOARD_TYPES = frozenset({"MAG_CAL_PROGRESS", "MAG_CAL_REPORT", "COMMAND_LONG", "COMMAND_ACK", "STATUSTEXT",
                           "AUTOPILOT_VERSION"})
#: MAVLink message ids the runner asks the vehicle to stream besides the magnetometers
AUX_MESSAGE_IDS = {"ATTITUDE_QUATERNION": 31, "ATTITUDE": 30, "GLOBAL_POSITION_INT": 33, "MAG_CAL_PROGRESS": 191,
                   "MAG_CAL_REPORT": 192}


def message_types(firmware: Any) -> set[str]:
    """Every message type a session subscribes to for ``firmware``."""
    return set(firmware.mag_messages) | ATTITUDE_TYPES | POSITION_TYPES | DECODER_TYPES | ONBOARD_TYPES


def _param_name(msg: Any) -> str:
    name = msg.param_id
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    return name.rstrip("\x00")


class MessageEvents:
    """Turns messages into events; ``decoder`` sees every message of the vehicle, in order.

    ``decoder`` is a ``MagDecoder`` (or anything with ``decode(msg) → Sample | None``: a first
    pass that only collects parameters passes one that decodes nothing). ``target_system``: the
    vehicle's system id (None: every message delivered is the vehicle's). ``params``: the
    parameters known before the first message (PX4's MAG_CAL_REPORT is matched against them to
    learn which sensor sits in which CAL_MAG slot); PARAM_VALUEs seen later update them.
    """

    def __init__(self, firmware: Any, decoder: Any, *, target_system: int | None = None,
                 params: Mapping[str, float] | None = None) -> None:
        self.firmware = firmware
        self.decoder = decoder
        self.target_system = target_system
        self.onboard = OnboardMonitor(firmware.name)
        self.params: dict[str, float] = dict(params if params is not None else getattr(decoder, "params", {}))
        self._have_quaternion = False
        self._device_ids: dict[int, int] = {}
        self._cal_reports: dict[int, Any] = {}  # PX4 MAG_CAL_REPORT per compass_id (slot contents)
        self.time_us: int | None = None  # the vehicle's latest time (µs since boot)
        self.counts: dict[str, int] = {}

    def _from_vehicle(self, msg: Any) -> bool:
        return self.target_system is None or msg.get_srcSystem() == self.target_system

    def events(self, msg: Any) -> Iterator[Any]:
        kind = msg.get_type()
        if not self._from_vehicle(msg):
            # another system: only a ground station's command to the vehicle means anything here
            if kind == "COMMAND_LONG" and int(msg.target_system) in (0, self.target_system):
                yield from self.onboard.observe(msg, from_vehicle=False, time_us=self.time_us)
            return
        self.counts[kind] = self.counts.get(kind, 0) + 1
        # the decoder sees every message: it follows parameters, arming, current and throttle
        sample = self.decoder.decode(msg)
        if sample is not None:
            self.time_us = int(sample.time_us)
            yield ev.SampleEvent(sample)
            return
        if kind in ONBOARD_TYPES:
            yield from self.onboard.observe(msg, from_vehicle=kind != "COMMAND_LONG", time_us=self.time_us)
        if kind == "PARAM_VALUE":
            name = _param_name(msg)
            value = self.firmware.param_from_wire(float(msg.param_value), int(msg.param_type))
            self.params[name] = value
            yield ev.ParamEvent(name, value)
        elif kind == "MAG_CAL_REPORT":
            yield from self._device_ids_event(msg)
        elif kind == "ATTITUDE_QUATERNION":
            self._have_quaternion = True
            self.time_us = int(msg.time_boot_ms) * 1000
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
            if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
                yield ev.AttitudeEvent(self.time_us, q / np.linalg.norm(q))
        elif kind == "ATTITUDE":
            self.time_us = int(msg.time_boot_ms) * 1000
            angles = (msg.roll, msg.pitch, msg.yaw)
            if not self._have_quaternion and np.all(np.isfinite(angles)):
                yield ev.AttitudeEvent(self.time_us, q_from_euler(*angles))
        elif kind == "GLOBAL_POSITION_INT":
            if msg.lat != 0 or msg.lon != 0:
                yield ev.PositionEvent(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
        elif kind == "GPS_RAW_INT" and msg.fix_type >= 2:
            yield ev.PositionEvent(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)

    def note_text(self, text: str) -> None:
        """The vehicle's STATUSTEXT ``text`` that says nothing here
        (``OnboardMonitor.text_says_nothing``), read in bulk: counted and noted as :meth:`events`
        would (it gives no event)."""
        self.counts["STATUSTEXT"] = self.counts.get("STATUSTEXT", 0) + 1
        self.onboard.note_text(text)

    def _device_ids_event(self, msg: Any) -> Iterator[Any]:
        """PX4: the report names the slot holding each stream's sensor (``device_ids_from_reports``)."""
        learn = getattr(self.firmware, "device_ids_from_reports", None)
        if learn is None:
            return
        self._cal_reports[int(msg.compass_id)] = msg
        ids = dict(learn(self._cal_reports, self.params))
        if ids and ids != self._device_ids:
            self._device_ids = ids
            yield ev.DeviceIdsEvent(ids)

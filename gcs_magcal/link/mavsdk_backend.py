"""A second backend on the ``mavsdk`` package (4.x, ctypes over libmavsdk) behind the Link interface.

MAVSDK owns the connection (heartbeats, component discovery, retransmissions). This adapter
turns what its plugins deliver back into pymavlink messages and dispatches them like the
pymavlink link does, so :func:`~gcs_magcal.link.samples.stream_samples` and the firmware's
MagDecoder run unchanged:

* compass 0 from the **telemetry plugin**: ``scaled_imu`` (PX4 SCALED_IMU) or ``raw_imu``
  (ArduPilot RAW_IMU). Its ``magnetic_field_frd.*_gauss`` fields are not reliably gauss:
  px4-gcs-peers.md §3.3 documents MAVSDK copying the message's milligauss unconverted, and
  the installed mavsdk 4.1 was seen converting ``scaled_imu`` (0.224 for xmag 224) but not
  ``raw_imu`` (−9.0 for xmag −9). The unit is therefore decided per stream from the first
  reading: an Earth-field magnetometer reads 0.2–6 G, i.e. 200–6000 mG, so a norm above 20
  can only be mG. The values are turned back into the message's int16 mG.
* attitude (``attitude_euler``) → ATTITUDE, position → GLOBAL_POSITION_INT.
* **The telemetry plugin has no SCALED_IMU2/SCALED_IMU3** (compasses 1 and 2). They are read
  through MAVSDK's MavlinkDirect plugin (raw messages as JSON); ``limitations`` says so.
* parameters through the **param plugin** (:class:`MavsdkParams`); MAVSDK does the PX4
  bytewise encoding and its own retries; every set is read back before it counts as confirmed.
* commands (and SET_MESSAGE_INTERVAL for streams the telemetry plugin has no rate call for)
  through MavlinkDirect ``send_command``; ``send`` through its ``send_message``.
* The session tlog holds what MAVSDK delivered, re-encoded as MAVLink: a HEARTBEAT naming
  the autopilot, the parameters as PARAM_VALUE, the synthesized sensor messages — so it
  replays like any other (a raw capture of the wire is not possible through MAVSDK).
* No MAVLink signing with this backend.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.errors import InputError, LinkError
from gcs_magcal.link.base import Link
from gcs_magcal.link.params import ParamResult, param_value_frame, values_match
from gcs_magcal.link.tlog import TlogWriter
from gcs_magcal.link.url import Endpoint

log = logging.getLogger("gcs_magcal.mavsdk")

MG_NORM_THRESHOLD = 20.0  # |reading| above this can only be milligauss (see module docstring)
_MAVSDK_AUTOPILOTS = {"PX4": "px4", "ARDUPILOT": "ardupilot"}
# MAVSDK has a rate call of its own for these; anything else goes by SET_MESSAGE_INTERVAL.
_TELEMETRY_RATE_CALLS = {
    mavlink2.MAVLINK_MSG_ID_SCALED_IMU: "set_rate_scaled_imu",
    mavlink2.MAVLINK_MSG_ID_RAW_IMU: "set_rate_raw_imu",
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: "set_rate_attitude_euler",
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "set_rate_position",
}
# compasses 2 and 3; the autopilot's HEARTBEAT for its armed flag (no upload while armed: upload.armed)
_DIRECT_MESSAGES = ("SCALED_IMU2", "SCALED_IMU3", "HEARTBEAT")
LIMITATIONS = (
    "MAVSDK's telemetry plugin streams only the first IMU message (SCALED_IMU / RAW_IMU): "
    "compasses 2 and 3 (SCALED_IMU2/SCALED_IMU3) come through MAVSDK's MavlinkDirect plugin",
    "no MAVLink signing with the mavsdk backend, and its tlog holds the messages MAVSDK delivered, "
    "re-encoded (use the default pymavlink backend for a raw capture)",
)
_REFUSED_RESULTS = {"DOES_NOT_EXIST", "VALUE_OUT_OF_RANGE", "PERMISSION_DENIED", "READ_ONLY", "WRONG_TYPE",
                    "TYPE_UNSUPPORTED", "TYPE_MISMATCH", "PARAM_NAME_TOO_LONG", "PARAM_VALUE_TOO_LONG"}

_log_routed = False
_LOG_LEVELS = {"DEBUG": logging.DEBUG, "INFO": logging.DEBUG, "WARN": logging.WARNING, "ERROR": logging.ERROR}


def _route_mavsdk_log() -> None:
    """Send libmavsdk's console log to Python logging (it prints to stdout otherwise)."""
    global _log_routed
    if _log_routed:
        return
    from mavsdk import log_subscribe

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        log.log(_LOG_LEVELS.get(level.name, logging.INFO), "%s", message)
        return True  # suppress the default printing

    log_subscribe(handler)
    _log_routed = True


def _message(cls: Any, src: tuple[int, int], *args: Any) -> Any:
    msg = cls(*args)
    # (not msg.id: RAW_IMU has a field called ``id`` that shadows the message id)
    msg._header.srcSystem, msg._header.srcComponent = src
    return msg


def message_from_json(name: str, fields_json: str, src: tuple[int, int]) -> Any | None:
    """A pymavlink message from MavlinkDirect's JSON fields (None for types pymavlink lacks)."""
    msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}", None)
    if msg_id is None:
        return None
    cls = mavlink2.mavlink_map[msg_id]
    fields = json.loads(fields_json)
    args = []
    for field, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        value = fields.get(field, 0)
        args.append(value.encode("ascii", "replace") if ftype == "char" and isinstance(value, str) else value)
    return _message(cls, src, *args)


def _to_mg(vector: Any, unit: str) -> list[int]:
    scale = 1.0 if unit == "mG" else 1000.0
    return [round(v * scale) for v in (vector.forward_gauss, vector.right_gauss, vector.down_gauss)]


class MavsdkLink(Link):
    """The Link interface over libmavsdk (see module docstring)."""

    limitations = LIMITATIONS

    def __init__(self, endpoint: Endpoint, *, sysid: int | None = None, heartbeat_timeout_s: float = 10.0,
                 tlog_path: str | Path | None = None) -> None:
        super().__init__(endpoint.url)
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.param.param import Param
        from mavsdk.plugins.telemetry.telemetry import Telemetry

        from gcs_magcal.firmware import get_firmware

        _route_mavsdk_log()
        self.endpoint = endpoint
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self._closed = False
        try:
            result = self._mavsdk.add_any_connection(endpoint.mavsdk_url())
            if result.name != "SUCCESS":
                raise LinkError(f"MAVSDK cannot open {endpoint.mavsdk_url()} ({result.name}).",
                                hint="is the port free and the address right?")
            self._system = self._wait_for_autopilot(sysid, heartbeat_timeout_s)
            name = self._system.autopilot_type().name
            if name not in _MAVSDK_AUTOPILOTS:
                raise LinkError(f"MAVSDK reports autopilot type {name} on {self.url}; gcs-magcal supports "
                                "ArduPilot and PX4.")
        except BaseException:
            self._mavsdk.destroy()
            raise
        self.autopilot = _MAVSDK_AUTOPILOTS[name]
        self.firmware = get_firmware(self.autopilot)
        self.target_system = self._system.get_system_id()
        self.target_component = mavlink2.MAV_COMP_ID_AUTOPILOT1
        self._src = (self.target_system, self.target_component)
        self._lock = threading.Lock()
        self.tlog = TlogWriter(tlog_path) if tlog_path is not None else None
        self._recorder = mavlink2.MAVLink(None, srcSystem=self.target_system, srcComponent=self.target_component)
        autopilot_id = mavlink2.MAV_AUTOPILOT_PX4 if self.autopilot == "px4" else mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
        self._record(self._recorder.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, autopilot_id, 0, 0,
                                                     mavlink2.MAV_STATE_STANDBY))
        self._telemetry = Telemetry(self._system)
        self._direct = MavlinkDirect(self._system)
        self.params = MavsdkParams(self, Param(self._system))
        self.units: dict[str, str] = {}  # telemetry stream → "gauss" | "mG", decided on first reading
        self._changed_rates: set[int] = set()
        self._subscribe_streams()

    def _wait_for_autopilot(self, sysid: int | None, timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        if sysid is None:
            system = self._mavsdk.first_autopilot(timeout_s)
            if system is not None:
                return system
        else:
            while time.monotonic() < deadline:
                for system in self._mavsdk.get_systems():
                    if system.has_autopilot() and system.get_system_id() == sysid:
                        return system
                time.sleep(0.1)
        others = [s.get_system_id() for s in self._mavsdk.get_systems()]
        heard = f"heard only system(s) {', '.join(map(str, others))}" if others else "heard nothing"
        raise LinkError(f"No autopilot heartbeat on {self.url} within {timeout_s:g} s (mavsdk backend): {heard}.",
                        hint="is the vehicle sending MAVLink to this address?")

    # --- recording ------------------------------------------------------------------------------
    def _record(self, msg: Any) -> None:
        if self.tlog is not None:
            with self._lock:
                self.tlog.write(msg.pack(self._recorder))

    def record_param(self, name: str, value: float, kind: str) -> None:
        """Write a parameter MAVSDK reported into the tlog as PARAM_VALUE (so replay knows it)."""
        if self.tlog is None:
            return
        try:
            ptype = self.firmware.param_type(name)
        except InputError:
            ptype = mavlink2.MAV_PARAM_TYPE_REAL32 if kind == "float" else mavlink2.MAV_PARAM_TYPE_INT32
        with self._lock:
            self.tlog.write(param_value_frame(self._recorder, name, value, ptype, self.autopilot == "px4"))

    def dispatch(self, msg: Any) -> None:
        self._record(msg)
        super().dispatch(msg)

    def announce_param_set(self, name: str, value: float, param_type: int) -> None:
        """Our own PARAM_SET, recorded and shown to subscribers as the pymavlink backend does.

        MAVSDK sends the real frame itself, so without this neither the tlog nor a live
        MagDecoder would know a calibration change is on its way: samples the vehicle already
        corrects with the new value would be un-applied with the old one until the read-back.
        """
        from gcs_magcal.link.params import param_set_message

        self.dispatch(param_set_message(self.target_system, self.target_component, name, value, param_type,
                                        self.autopilot == "px4"))

    # --- receiving: plugin callbacks → pymavlink messages → subscriptions ------------------------
    def _unit(self, stream: str, vector: Any) -> str:
        unit = self.units.get(stream)
        if unit is None:
            norm = math.sqrt(vector.forward_gauss ** 2 + vector.right_gauss ** 2 + vector.down_gauss ** 2)
            if not math.isfinite(norm) or norm == 0.0:
                return "gauss"  # undecidable reading; the next one decides
            unit = self.units[stream] = "mG" if norm > MG_NORM_THRESHOLD else "gauss"
        return unit

    def _on_scaled_imu(self, imu: Any, _: Any) -> None:
        mag = _to_mg(imu.magnetic_field_frd, self._unit("scaled_imu", imu.magnetic_field_frd))
        self.dispatch(_message(mavlink2.MAVLink_scaled_imu_message, self._src, imu.timestamp_us // 1000,
                               0, 0, 0, 0, 0, 0, *mag, 0))

    def _on_raw_imu(self, imu: Any, _: Any) -> None:
        mag = _to_mg(imu.magnetic_field_frd, self._unit("raw_imu", imu.magnetic_field_frd))
        self.dispatch(_message(mavlink2.MAVLink_raw_imu_message, self._src, imu.timestamp_us,
                               0, 0, 0, 0, 0, 0, *mag, 0, 0))

    def _on_attitude(self, euler: Any, _: Any) -> None:
        self.dispatch(_message(mavlink2.MAVLink_attitude_message, self._src, euler.timestamp_us // 1000,
                               math.radians(euler.roll_deg), math.radians(euler.pitch_deg),
                               math.radians(euler.yaw_deg), 0.0, 0.0, 0.0))

    def _on_position(self, pos: Any, _: Any) -> None:
        if not (math.isfinite(pos.latitude_deg) and math.isfinite(pos.longitude_deg)):
            return
        alt = pos.absolute_altitude_m if math.isfinite(pos.absolute_altitude_m) else 0.0
        rel = pos.relative_altitude_m if math.isfinite(pos.relative_altitude_m) else 0.0
        self.dispatch(_message(mavlink2.MAVLink_global_position_int_message, self._src, 0,
                               round(pos.latitude_deg * 1e7), round(pos.longitude_deg * 1e7),
                               round(alt * 1000), round(rel * 1000), 0, 0, 0, 65535))

    def _on_direct(self, raw: Any, _: Any) -> None:
        msg = message_from_json(raw.message_name, raw.fields_json, (raw.system_id, raw.component_id))
        if msg is not None:
            self.dispatch(msg)

    def _subscribe_streams(self) -> None:
        tel = self._telemetry
        if self.autopilot == "px4":
            tel.subscribe_scaled_imu(self._on_scaled_imu)
        else:
            tel.subscribe_raw_imu(self._on_raw_imu)
        tel.subscribe_attitude_euler(self._on_attitude)
        tel.subscribe_position(self._on_position)
        for name in _DIRECT_MESSAGES:
            self._direct.subscribe_message(name, self._on_direct)

    # --- sending ----------------------------------------------------------------------------
    def _direct_message(self, msg: Any) -> Any:
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkMessage

        fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        return MavlinkMessage(msg.get_type(), 0, 0, getattr(msg, "target_system", 0),
                              getattr(msg, "target_component", 0), json.dumps(fields))

    def send(self, msg: Any) -> None:
        """Send a pymavlink message through MAVSDK's MavlinkDirect plugin."""
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirectError

        try:
            self._direct.send_message(self._direct_message(msg))
        except MavlinkDirectError as err:
            raise LinkError(f"MAVSDK could not send {msg.get_type()} ({err.result.name}).") from None

    def command_long(self, command: int, params: tuple[float, ...] = (0.0,) * 7, timeout_s: float = 3.0,
                     *, retries: int = 2) -> int | None:
        """COMMAND_LONG via MavlinkDirect (MAVSDK retransmits and waits for the final ACK itself)."""
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirectError

        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        msg = self.mav.command_long_encode(self.target_system, self.target_component, command, 0, *p)
        try:
            ack = self._direct.send_command(self._direct_message(msg))
        except MavlinkDirectError:
            return None
        return int(json.loads(ack.fields_json)["result"])

    def set_message_rate(self, msg_id: int, rate_hz: float) -> bool:
        from mavsdk.plugins.telemetry.telemetry import TelemetryError

        self._changed_rates.add(msg_id)
        call = _TELEMETRY_RATE_CALLS.get(msg_id)
        if call is not None:
            try:
                getattr(self._telemetry, call)(float(rate_hz))
                return True
            except TelemetryError:
                return False
        interval = -1 if rate_hz <= 0 else round(1e6 / rate_hz)
        return self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval)) == \
            mavlink2.MAV_RESULT_ACCEPTED

    def restore_rates(self) -> None:
        """Every changed stream back to the firmware default (interval 0): MAVSDK keeps no prior rate."""
        for msg_id in sorted(self._changed_rates):
            self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 0))
        self._changed_rates.clear()

    @property
    def lost(self) -> bool:
        return self._closed or not self._system.is_connected()

    def close(self) -> None:
        if self._closed:
            return
        if not self.lost:
            self.restore_rates()
        self._closed = True
        super().close()
        self._mavsdk.destroy()
        if self.tlog is not None:
            self.tlog.close()


class MavsdkParams:
    """The ParamClient API over MAVSDK's param plugin (MAVSDK retries and matches echoes itself).

    A set only counts as ``confirmed`` when a read-back afterwards reports the requested
    value; MAVSDK's TIMEOUT is ``unknown``, a PARAM_ERROR-style result ``refused``.
    """

    def __init__(self, link: MavsdkLink, plugin: Any) -> None:
        self._link = link
        self._plugin = plugin
        self.cache: dict[str, float] = {}
        self.kinds: dict[str, str] = {}  # name → "int" | "float"
        self.count: int | None = None
        # get_all_params reports neither param_count nor indices, so a whole list cannot be
        # proven: a calibration parameter missing from it stays unknown, never "absent"
        self.complete = False

    def fetch_all(self, timeout_s: float = 30.0, **_: Any) -> dict[str, float]:
        """All parameters (MAVSDK's get_all_params; it applies its own timeout)."""
        everything = self._plugin.get_all_params()
        for p in everything.int_params:
            self._learn(p.name, float(p.value), "int")
        for p in everything.float_params:
            self._learn(p.name, float(p.value), "float")
        self.count = len(everything.int_params) + len(everything.float_params)
        if not self.count:
            raise LinkError(f"MAVSDK returned no parameters from {self._link.url}.", hint="check the link")
        return dict(self.cache)

    def _learn(self, name: str, value: float, kind: str) -> None:
        self.cache[name], self.kinds[name] = value, kind
        self._link.record_param(name, value, kind)

    def param_type(self, name: str) -> int | None:
        """MAV_PARAM_TYPE: the firmware profile's, else REAL32/INT32 from what MAVSDK reported."""
        try:
            return int(self._link.firmware.param_type(name))
        except InputError:
            pass
        kind = self.kinds.get(name)
        if kind is None:
            return None
        return mavlink2.MAV_PARAM_TYPE_REAL32 if kind == "float" else mavlink2.MAV_PARAM_TYPE_INT32

    def _kind(self, name: str) -> str:
        if name in self.kinds:
            return self.kinds[name]
        try:
            ptype = self._link.firmware.param_type(name)
        except InputError:
            return "float"
        return "float" if ptype == mavlink2.MAV_PARAM_TYPE_REAL32 else "int"

    def _get(self, name: str) -> tuple[float | None, str | None]:
        from mavsdk.plugins.param.param import ParamError

        kind = self._kind(name)
        for k in (kind, "float" if kind == "int" else "int"):
            try:
                value = self._plugin.get_param_int(name) if k == "int" else self._plugin.get_param_float(name)
            except ParamError as err:
                if err.result.name == "WRONG_TYPE":
                    continue
                return None, err.result.name
            self._learn(name, float(value), k)
            return float(value), None
        return None, "WRONG_TYPE"

    def read(self, names: Iterable[str], timeout_s: float = 5.0) -> dict[str, float | None]:
        return {name: self._get(name)[0] for name in dict.fromkeys(names)}

    def set(self, name: str, value: float, *, timeout_s: float = 5.0, retries: int = 3) -> ParamResult:
        from mavsdk.plugins.param.param import ParamError

        value = float(value)
        if not math.isfinite(value):
            return ParamResult(name, value, "refused", None, 0, "not a finite number; nothing was sent")
        kind = self._kind(name)
        if kind == "int" and value != int(value):
            return ParamResult(name, value, "refused", None, 0, "an integer parameter; nothing was sent")
        ptype = mavlink2.MAV_PARAM_TYPE_REAL32 if kind == "float" else mavlink2.MAV_PARAM_TYPE_INT32
        self._link.announce_param_set(name, value, ptype)
        try:
            if kind == "int":
                self._plugin.set_param_int(name, int(value))
            else:
                self._plugin.set_param_float(name, value)
        except ParamError as err:
            state = "refused" if err.result.name in _REFUSED_RESULTS else "unknown"
            return ParamResult(name, value, state, None, 1, f"MAVSDK: {err.result.name}")
        now, why = self._get(name)
        if now is None:
            return ParamResult(name, value, "unknown", None, 1, f"set acknowledged, read-back failed ({why})")
        if values_match(now, value, ptype):
            return ParamResult(name, value, "confirmed", now, 1, "confirmed by read-back")
        return ParamResult(name, value, "mismatch", now, 1, f"the vehicle reports {now:g}")

    def set_many(self, mapping: Mapping[str, float], *, timeout_s: float = 5.0,
                 retries: int = 3) -> list[ParamResult]:
        return [self.set(name, value, timeout_s=timeout_s, retries=retries) for name, value in mapping.items()]

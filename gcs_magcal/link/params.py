"""The MAVLink parameter protocol, done carefully enough to write a calibration to a vehicle.

* ``fetch_all``: PARAM_REQUEST_LIST, then PARAM_REQUEST_READ by index for every gap once the
  stream goes quiet (lossy radios drop some of hundreds of PARAM_VALUEs); keyed on names,
  since counts and indices change between boots (px4-gcs-peers.md §8). ``complete`` then says
  whether every index 0 … param_count−1 arrived: only a complete list shows that a parameter
  is absent from the firmware (``Firmware.for_vehicle``), not merely unread.
* ``read``: PARAM_REQUEST_READ by name, re-requested with back-off.
* ``set``: PARAM_SET, then wait for a PARAM_VALUE whose name **and** value match — ArduPilot
  answers a set of COMPASS_OFS_X with all three OFS elements, two still old (ardupilot.md §9),
  and PX4 often sends a duplicate echo. No matching echo after the retries ⇒ a final read-back;
  still nothing ⇒ ``unknown``, never ``confirmed``. PARAM_ERROR (newer ArduPilot) ⇒ ``refused``.
  PX4 does not answer unknown names or wrong types at all, so those end ``unknown``.

Value encoding in the float field (MAVLink param spec): ArduPilot C-casts (the float carries
the number), PX4 is bytewise (an INT32 travels as its four bytes, px4-gcs-peers.md §8: a
C-cast PRIO=75 was stored as 1117126656). Bytewise values are read from and written to the
raw frame bytes, because a float round trip would quiet signalling-NaN bit patterns.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.errors import InputError, LinkError

if TYPE_CHECKING:
    from gcs_magcal.link.base import Link

ParamState = Literal["confirmed", "unknown", "refused", "mismatch"]

REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
# Integer MAV_PARAM_TYPEs → struct code of their bytes at the start of the 4-byte union.
_INT_CODES = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "<B", mavlink2.MAV_PARAM_TYPE_INT8: "<b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "<H", mavlink2.MAV_PARAM_TYPE_INT16: "<h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "<I", mavlink2.MAV_PARAM_TYPE_INT32: "<i",
}
_PARAM_ERRORS = {
    mavlink2.MAV_PARAM_ERROR_DOES_NOT_EXIST: "the vehicle has no such parameter",
    mavlink2.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE: "the value is out of the parameter's range",
    mavlink2.MAV_PARAM_ERROR_PERMISSION_DENIED: "the vehicle does not allow setting it",
    mavlink2.MAV_PARAM_ERROR_COMPONENT_NOT_FOUND: "no such component",
    mavlink2.MAV_PARAM_ERROR_READ_ONLY: "the parameter is read-only",
}
_NO_INDEX = 65535  # PX4 (and ArduPilot with −1 as uint16) for replies to a read by name


@dataclass(frozen=True)
class ParamResult:
    """Outcome of one PARAM_SET: ``state`` says what the vehicle reported, ``value`` what it holds.

    confirmed — a PARAM_VALUE carried the requested value (echo or read-back);
    mismatch — the vehicle reported a different value (rounded, clamped, write denied);
    refused — PARAM_ERROR, or the request was not sendable (non-finite value);
    unknown — no answer: the parameter may or may not have changed.
    """

    name: str
    requested: float
    state: ParamState
    value: float | None
    attempts: int
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.state == "confirmed"


def _raw_param_bits(msg: Any) -> bytes:
    """The four bytes of PARAM_VALUE.param_value exactly as sent (float offset 0 in the payload)."""
    buf = bytes(msg.get_msgbuf())
    start = 10 if buf[0] == mavlink2.PROTOCOL_MARKER_V2 else 6
    length = buf[1]
    return (buf[start:start + min(4, length)] + b"\0\0\0\0")[:4]  # MAVLink 2 trims trailing zeros


def decode_param_value(msg: Any, bytewise: bool) -> float:
    """PARAM_VALUE → number. Integers are bytewise (PX4) or C-cast (ArduPilot) per ``bytewise``."""
    code = _INT_CODES.get(msg.param_type)
    if code is None or not bytewise:
        return float(msg.param_value)
    size = struct.calcsize(code)
    return float(struct.unpack(code, _raw_param_bits(msg)[:size])[0])


def encode_param_bits(value: float, param_type: int, bytewise: bool) -> bytes:
    """The four bytes of the float field of PARAM_SET for ``value`` of ``param_type``."""
    code = _INT_CODES.get(param_type)
    if code is None or not bytewise:
        return struct.pack("<f", value)
    return struct.pack(code, int(value)).ljust(4, b"\0")


class _ParamSetRaw(mavlink2.MAVLink_param_set_message):
    """PARAM_SET packed from raw value bytes, so bytewise integers reach the wire untouched."""

    def __init__(self, target_system: int, target_component: int, name: str, value_bits: bytes,
                 param_type: int) -> None:
        super().__init__(target_system, target_component, name.encode("ascii"),
                         struct.unpack("<f", value_bits)[0], param_type)
        self._value_bits = value_bits

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self._value_bits + struct.pack("<BB16sB", self.target_system, self.target_component,
                                                 self._param_id_raw, self.param_type)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


def param_set_message(target_system: int, target_component: int, name: str, value: float, param_type: int,
                      bytewise: bool) -> Any:
    """PARAM_SET of ``value`` as the firmware expects it on the wire (PX4: integers bytewise)."""
    return _ParamSetRaw(target_system, target_component, name, encode_param_bits(value, param_type, bytewise),
                        param_type)


def param_value_frame(mav: Any, name: str, value: float, param_type: int, bytewise: bool,
                      count: int = 0, index: int = _NO_INDEX) -> bytes:
    """A packed PARAM_VALUE frame (bytes exact, as :class:`_ParamSetRaw`) — for recording a tlog."""
    payload = encode_param_bits(value, param_type, bytewise) + struct.pack(
        "<HH16sB", count, index, name.encode("ascii"), param_type)
    msg = mavlink2.MAVLink_param_value_message(name.encode("ascii"), 0.0, param_type, count, index)
    return msg._pack(mav, msg.crc_extra, payload)


def values_match(echo: float, requested: float, param_type: int) -> bool:
    """Equal as the vehicle stores them: integers exactly, REAL32 within a float32 rounding."""
    if param_type in _INT_CODES:
        return echo == requested
    f32 = struct.unpack("<f", struct.pack("<f", requested))[0]
    return math.isclose(echo, f32, rel_tol=3e-7, abs_tol=1e-30)


def _name_of(msg: Any) -> str:
    return msg.param_id.rstrip("\0")


class ParamClient:
    """Parameters of the link's target; ``cache``/``types`` hold every PARAM_VALUE seen."""

    def __init__(self, link: Link, *, bytewise: bool, default_types: Any = None) -> None:
        """``bytewise``: integer encoding (PX4 True, ArduPilot False); ``default_types(name) -> int``
        gives the MAV_PARAM_TYPE of a name never seen on the link (the firmware profile)."""
        self._link = link
        self.bytewise = bytewise
        self._default_types = default_types
        self.cache: dict[str, float] = {}
        self.types: dict[str, int] = {}
        self.count: int | None = None
        self.complete = False  # the last fetch_all saw every index of the list
        self._lock = threading.Lock()
        link.add_listener(self._on_message)

    def _on_message(self, msg: Any) -> None:
        if msg.get_type() != "PARAM_VALUE":
            return
        name = _name_of(msg)
        with self._lock:
            self.cache[name] = decode_param_value(msg, self.bytewise)
            self.types[name] = int(msg.param_type)
            self.count = int(msg.param_count)

    def _request_read(self, name: str = "", index: int = -1) -> None:
        link = self._link
        link.send(link.mav.param_request_read_encode(link.target_system, link.target_component,
                                                     name.encode("ascii"), index))

    # --- list -------------------------------------------------------------------------------
    def fetch_all(self, timeout_s: float = 30.0, *, allow_partial: bool = False,
                  quiet_s: float = 0.5, batch: int = 32) -> dict[str, float]:
        """Every parameter: PARAM_REQUEST_LIST, then re-request missing indices after a quiet gap.

        Raises LinkError if the list is still incomplete after ``timeout_s`` (unless
        ``allow_partial``) — a partial list silently used as complete could hide a compass.
        """
        link = self._link
        got: set[int] = set()
        count: int | None = None
        deadline = time.monotonic() + timeout_s
        with link.subscribe({"PARAM_VALUE"}) as sub:
            link.send(link.mav.param_request_list_encode(link.target_system, link.target_component))
            last_rx = time.monotonic()
            while (now := time.monotonic()) < deadline:
                msg = sub.get(min(0.1, deadline - now))
                if msg is not None:
                    count = int(msg.param_count)
                    if msg.param_index != _NO_INDEX and msg.param_index < count:
                        got.add(int(msg.param_index))
                    last_rx = time.monotonic()
                    if len(got) >= count:
                        break
                    continue
                if link.ended:
                    break
                if time.monotonic() - last_rx < quiet_s:
                    continue
                if count is None:  # the list request itself (or every reply) was lost
                    link.send(link.mav.param_request_list_encode(link.target_system, link.target_component))
                else:
                    missing = [i for i in range(count) if i not in got][:batch]
                    for index in missing:
                        self._request_read(index=index)
                last_rx = time.monotonic()
        self.complete = count is not None and 0 < count <= len(got)
        if count is None or len(got) < count:
            have = len(got)
            if not allow_partial:
                total = "an unknown number" if count is None else str(count)
                raise LinkError(f"Parameter list incomplete on {link.url}: got {have} of {total} "
                                f"after {timeout_s:.0f} s.", hint="check the link quality and try again")
        with self._lock:
            return dict(self.cache)

    # --- read -------------------------------------------------------------------------------
    def read(self, names: Iterable[str], timeout_s: float = 5.0) -> dict[str, float | None]:
        """Current values by name (PARAM_REQUEST_READ, re-sent with back-off); None = no answer."""
        wanted = list(dict.fromkeys(names))
        result: dict[str, float | None] = dict.fromkeys(wanted)
        pending = set(wanted)
        deadline = time.monotonic() + timeout_s
        wait_s = 0.3
        link = self._link
        with link.subscribe({"PARAM_VALUE"}) as sub:
            while pending and time.monotonic() < deadline:
                for name in pending:
                    self._request_read(name)
                attempt_end = min(deadline, time.monotonic() + wait_s)
                while pending and (left := attempt_end - time.monotonic()) > 0:
                    msg = sub.get(left)
                    if msg is not None and (name := _name_of(msg)) in pending:
                        result[name] = decode_param_value(msg, self.bytewise)
                        pending.discard(name)
                if link.ended:
                    break
                wait_s = min(wait_s * 2, 2.0)
        return result

    # --- set --------------------------------------------------------------------------------
    def param_type(self, name: str) -> int | None:
        """MAV_PARAM_TYPE: as the vehicle last reported it, else from the firmware profile."""
        with self._lock:
            if name in self.types:
                return self.types[name]
        if self._default_types is not None:
            try:
                return int(self._default_types(name))
            except (InputError, KeyError):  # the profile does not know this name
                return None
        return None

    def set(self, name: str, value: float, *, timeout_s: float = 5.0, retries: int = 3) -> ParamResult:
        """PARAM_SET ``name`` = ``value`` and wait for the vehicle to report it (see module doc)."""
        value = float(value)
        if not math.isfinite(value):
            return ParamResult(name, value, "refused", None, 0, "not a finite number; nothing was sent")
        if len(name.encode("ascii", "replace")) > 16:
            return ParamResult(name, value, "refused", None, 0, "names are at most 16 characters; nothing was sent")
        link = self._link
        deadline = time.monotonic() + timeout_s
        ptype = self.param_type(name)
        if ptype is None:  # never seen and not in the profile: learn the stored type first
            self.read([name], timeout_s=min(2.0, timeout_s / 3))
            ptype = self.param_type(name)
        if ptype is None:
            if self.bytewise:  # PX4 ignores a PARAM_SET of the wrong type: sending would prove nothing
                return ParamResult(name, value, "unknown", None, 0,
                                   "the vehicle did not report this parameter; nothing was sent")
            ptype = REAL32  # C-cast firmware (ArduPilot) stores by its own type whatever we say
        if ptype in _INT_CODES and value != int(value):
            return ParamResult(name, value, "refused", None, 0, "an integer parameter; nothing was sent")
        bits = encode_param_bits(value, ptype, self.bytewise)
        attempts = 0
        other: float | None = None
        wait_s = 0.5
        with link.subscribe({"PARAM_VALUE", "PARAM_ERROR"}) as sub:
            while attempts <= retries and time.monotonic() < deadline:
                link.send(_ParamSetRaw(link.target_system, link.target_component, name, bits, ptype))
                attempts += 1
                attempt_end = min(deadline, time.monotonic() + wait_s)
                while (left := attempt_end - time.monotonic()) > 0:
                    msg = sub.get(left)
                    if msg is None or _name_of(msg) != name:
                        continue  # e.g. the other two elements of a vector parameter
                    if msg.get_type() == "PARAM_ERROR":
                        why = _PARAM_ERRORS.get(msg.error, f"error {msg.error}")
                        return ParamResult(name, value, "refused", self.cache.get(name), attempts, why)
                    echo = decode_param_value(msg, self.bytewise)
                    if values_match(echo, value, ptype):
                        return ParamResult(name, value, "confirmed", echo, attempts)
                    other = echo  # an old echo still in flight, or the vehicle's own value
                if link.ended:
                    break
                wait_s = min(wait_s * 2, 2.0)
        remaining = deadline - time.monotonic()
        if remaining > 0.05 and not link.ended:
            now = self.read([name], timeout_s=remaining).get(name)
            if now is not None:
                if values_match(now, value, ptype):
                    return ParamResult(name, value, "confirmed", now, attempts, "confirmed by read-back")
                return ParamResult(name, value, "mismatch", now, attempts, f"the vehicle reports {now:g}")
        if other is not None:
            return ParamResult(name, value, "mismatch", other, attempts, f"the vehicle reported {other:g}")
        return ParamResult(name, value, "unknown", None, attempts,
                           f"no PARAM_VALUE for {name} after {attempts} attempts")

    def set_many(self, mapping: Mapping[str, float], *, timeout_s: float = 5.0,
                 retries: int = 3) -> list[ParamResult]:
        """``set`` each entry in order (order matters: ardupilot.md §6 writes DIA/ODI before OFS)."""
        return [self.set(name, value, timeout_s=timeout_s, retries=retries) for name, value in mapping.items()]

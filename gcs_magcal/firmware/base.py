"""What every firmware profile offers, and the pieces shared by ArduPilot and PX4.

A :class:`Firmware` turns magnetometer messages into fields in µT, reads the calibration in
force from parameters, un-applies it (``unapply``), models it forward (``apply``), and encodes a
:class:`~gcs_magcal.calibration.Calibration` (``corrected = A (raw − b)``, µT) into the
firmware's own parameters, signs and units. Everything here is pure: no sockets, no clocks.

Device ids (``COMPASS_DEV_IDn``, ``CAL_MAGn_ID``) use the same bit layout on both firmwares
(ArduPilot ``AP_HAL::Device::DeviceStructure``, PX4 ``device::Device::DeviceStructure``), least
significant bits first: ``bus_type:3 | bus:5 | address:8 | devtype:8`` — 24 bits, so the id
travels exactly in a float. Only the names of the bus types and devtypes differ (profiles).

Firmware generations: older builds lack some calibration parameters altogether (ArduPilot
before soft iron has no COMPASS_DIA/ODI, before 4.0 no COMPASS_SCALE; PX4 before 1.12 no
CAL_MAGn_xODIAG). :meth:`FirmwareBase.for_vehicle` binds a mapping to the vehicle's whole
parameter list: a name the profile maps but the complete list lacks is *absent* and takes the
firmware's identity default (offset 0, scale 1, off-diagonal 0, no motor term), and the mapping
never encodes it. Without a complete list a missing value stays *unknown*.
"""

from __future__ import annotations

import copy
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.errors import InputError
from gcs_magcal.firmware.profile import Profile

MAV_PARAM_TYPE_REAL32 = 9
_INT_PARAM_TYPES = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}  # bytewise layouts

# Field units the profiles may name, as µT per unit.
UT_PER_UNIT = {"uT": 1.0, "mG": 0.1, "G": 100.0}
#: how the firmware turns its float field into the message's integer counts (profile
#: ``stream_rounding``): "toward_zero" (a C cast: ArduPilot and PX4) or "nearest"
STREAM_ROUNDINGS = ("toward_zero", "nearest")

#: the calibration models a firmware can hold, from least to most (the fit's model names)
MODELS_BY_SIZE = ("offset", "diagonal", "full")


class FirmwareError(InputError):
    """A firmware mapping cannot be done as asked (unknown autopilot, parameter, slot)."""


class CalibrationUnknownError(FirmwareError):
    """The calibration in force cannot be determined from the parameters (and state) known."""


class SlotError(FirmwareError):
    """No calibration parameter slot belongs to the compass."""


# ---------------------------------------------------------------------------------------------
# Device ids


@dataclass(frozen=True)
class DeviceId:
    """A decoded device id: bus type, bus instance, address on the bus, driver devtype."""

    device_id: int
    bus_type: int
    bus: int
    address: int
    devtype: int
    bus_type_name: str
    devtype_name: str | None

    def __str__(self) -> str:
        driver = self.devtype_name or f"devtype 0x{self.devtype:02X}"
        return f"{driver} on {self.bus_type_name} bus {self.bus} address 0x{self.address:02X} (id {self.device_id})"


def decode_device_id(
    device_id: int,
    bus_types: Mapping[int, str] | None = None,
    devtypes: Mapping[int, str] | None = None,
    *,
    wide_layout: bool = False,
    sensor_index_bus_types: tuple[int, ...] = (),
) -> DeviceId:
    """Split a device id into ``bus_type:3 | bus:5 | address:8 | devtype:8`` (LSB first).

    ``wide_layout`` (ArduPilot only): newer ArduPilot headers widen ``bus_type`` to 4 bits; GCC
    then moves ``bus`` to the second byte and the id grows to 32 bits (devtype in the top byte).
    Ids ≥ 2²⁴ can only come from that layout, so they are decoded that way; smaller ids always
    use the 24-bit layout every released firmware writes. On ``sensor_index_bus_types``
    (ArduPilot DroneCAN) devtype is the node's sensor index + 1, not a driver.
    """
    dev = int(device_id) & 0xFFFFFFFF
    if wide_layout and dev >= 1 << 24:
        bus_type, bus, address, devtype = dev & 0xF, (dev >> 8) & 0x1F, (dev >> 16) & 0xFF, dev >> 24
    else:
        bus_type, bus, address, devtype = dev & 0x7, (dev >> 3) & 0x1F, (dev >> 8) & 0xFF, (dev >> 16) & 0xFF
    return DeviceId(
        device_id=dev,
        bus_type=bus_type,
        bus=bus,
        address=address,
        devtype=devtype,
        bus_type_name=(bus_types or {}).get(bus_type, f"bus type {bus_type}"),
        devtype_name=f"sensor {devtype - 1}" if bus_type in sensor_index_bus_types else (devtypes or {}).get(devtype),
    )


# ---------------------------------------------------------------------------------------------
# Value types


@dataclass(frozen=True)
class MotorState:
    """What the motor-interference term needs: throttle 0..1, battery current (A), armed.

    ``None`` means unknown. Disarmed (or unknown arming) with no throttle known counts as
    throttle 0; a current is never guessed. ``logged_term_mg``: the motor term (mG, body frame)
    the firmware recorded itself (ArduPilot DataFlash MAG ``MOX..Z`` / ``MOfsX..Z``); when given it
    is the term, used as is, in the place the firmware's correction adds it (ArduPilot only).
    """

    throttle: float | None = None
    current_a: float | None = None
    armed: bool | None = None
    logged_term_mg: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class CompassSlot:
    """One compass as the firmware sees it, matched to its calibration parameters.

    ``param_slot``: ArduPilot's parameter set (0 = COMPASS_OFS…, 1 = COMPASS_OFS2…, equal to the
    stream/priority index); PX4's CAL_MAGk index (None when no CAL_MAGk_ID holds the device).
    ``slot_assumed``: the match is a convention, not proven by a device id (see the profile docs).
    ``names``: role → parameter name(s) as spelled on this vehicle.
    """

    stream_index: int
    message: str
    param_slot: int | None
    device_id: int
    device: DeviceId | None
    present: bool
    enabled: bool
    external: bool | None = None
    orientation: int | None = None
    priority: int | None = None
    slot_assumed: bool = False
    names: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    source: str = ""  # where the pilot finds it: PX4 its slot "CAL_MAG1", ArduPilot its message

    def label(self) -> str:
        """``compass 1 (CAL_MAG1, id 197644)``: the compass, where it lives, its device id."""
        where = [part for part in (self.source, f"id {self.device_id}" if self.device_id else "") if part]
        return f"compass {self.stream_index}" + (f" ({', '.join(where)})" if where else "")

    def describe(self) -> str:
        """One line for a pilot, e.g. ``compass 1 (SCALED_IMU2): LSM303D on SPI bus 4 address 0x03
        (id 131874), internal, enabled, parameters set 1``."""
        if not self.present:
            return f"compass {self.stream_index} ({self.message}): not present"
        parts = [str(self.device) if self.device is not None else f"device id {self.device_id}"]
        if self.external is not None:
            parts.append("external" if self.external else "internal")
        parts.append("enabled" if self.enabled else "disabled")
        if self.param_slot is None:
            parts.append("no calibration slot")
        else:
            parts.append(f"parameters set {self.param_slot}" + (" (assumed)" if self.slot_assumed else ""))
        return f"compass {self.stream_index} ({self.message}): " + ", ".join(parts)



# ---------------------------------------------------------------------------------------------
# The protocol


@runtime_checkable
class Firmware(Protocol):
    """The firmware mapping (pinned interface, BRIEF §4).

    Slot-aware methods take an optional ``device_ids`` (stream index → sensor device id): PX4
    uses it to find the CAL_MAGk slot; ArduPilot ignores it. ``motor`` (a :class:`MotorState`)
    feeds the motor-interference term where the firmware has one.
    """

    name: str
    mag_messages: dict[str, int]
    mag_message_ids: dict[str, int]
    limits: dict[str, float]

    def decode(self, msg: Any) -> tuple[int, NDArray[np.float64]] | None: ...

    def message_time_us(self, msg: Any) -> int: ...

    def compass_slots(
        self, params: Mapping[str, float], device_ids: Mapping[int, int] | None = None
    ) -> list[CompassSlot]: ...

    def names(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None = None
    ) -> dict[str, Any]: ...

    def decode_device_id(self, device_id: int) -> DeviceId: ...

    def for_vehicle(self, param_names: Iterable[str], *, complete: bool) -> Firmware: ...

    def model_capacity(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None = None
    ) -> str: ...

    def capacity_note(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None = None
    ) -> str | None: ...

    def with_device_ids(self, device_ids: Mapping[int, int]) -> Firmware: ...

    def current_calibration(self, params: Mapping[str, float], stream_index: int, **kw: Any) -> Calibration: ...

    def unapply(
        self, streamed_ut: ArrayLike, params: Mapping[str, float], stream_index: int, **kw: Any
    ) -> NDArray[np.float64]: ...

    def unapply_affine(
        self, params: Mapping[str, float], stream_index: int, **kw: Any
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...

    def apply(
        self, raw_ut: ArrayLike, params: Mapping[str, float], stream_index: int, **kw: Any
    ) -> NDArray[np.float64]: ...

    def correct(
        self, raw_ut: ArrayLike, params: Mapping[str, float], stream_index: int, **kw: Any
    ) -> NDArray[np.float64]: ...

    def encode(
        self, calibration: Calibration, params: Mapping[str, float], stream_index: int, **kw: Any
    ) -> dict[str, float]: ...

    def check(
        self, encoded: Mapping[str, float], params: Mapping[str, float], stream_index: int, **kw: Any
    ) -> list[str]: ...

    def param_type(self, name: str) -> int: ...

    def affects_unapply(self, name: str) -> set[int]: ...

    def known_params(self) -> set[str]: ...

    def param_from_wire(self, value: float, param_type: int) -> float: ...

    def param_to_wire(self, value: float, param_type: int) -> float: ...


class FirmwareBase:
    """Shared mechanics driven by a :class:`Profile`: message decoding, names, types, wire values."""

    def __init__(self, profile: Profile) -> None:
        self.profile = profile
        self.name: str = profile.name
        self.limits: dict[str, float] = profile.limits
        self._instances = {inst["stream_index"]: inst for inst in profile.instances}
        self.mag_messages: dict[str, int] = {inst["message"]: i for i, inst in self._instances.items()}
        self.mag_message_ids: dict[str, int] = {
            inst["message"]: inst["message_id"] for inst in self._instances.values()
        }
        self._stream_scale = UT_PER_UNIT[profile.data["stream_unit"]]
        self._stream_rounding = stream_rounding(profile)
        self._bytewise = profile.data.get("param_encoding", "c_cast") == "bytewise"
        self._types: dict[str, int] = {}
        self._roles: dict[str, tuple[str, int | None]] = {}  # name → (role, stream index or None)
        #: the vehicle's whole parameter list (names), when it is known to be complete; else None
        self.vehicle_params: frozenset[str] | None = None

    # -- the vehicle's parameter list ------------------------------------------------------------

    def for_vehicle(self, param_names: Iterable[str], *, complete: bool) -> Self:
        """A copy bound to this vehicle's parameter list (the shared instance is never changed).

        ``complete``: the list is the vehicle's whole list (param_count known, every index seen).
        Only then is a mapped parameter missing from it *absent* from this firmware generation
        (:meth:`absent`); with ``complete=False`` the copy behaves like the unbound mapping.
        """
        bound = copy.copy(self)
        bound.vehicle_params = frozenset(param_names) if complete else None
        return bound

    @property
    def params_complete(self) -> bool:
        """True when bound to a complete parameter list (:meth:`for_vehicle`)."""
        return self.vehicle_params is not None

    def absent(self, name: str) -> bool:
        """The vehicle's complete parameter list lacks ``name``: this firmware has no such parameter."""
        return self.vehicle_params is not None and name not in self.vehicle_params

    def _value(self, params: Mapping[str, float], name: str, default: float) -> float | None:
        """``params[name]``; the identity ``default`` when the firmware has no such parameter;
        None (unknown) when it has one that was not read."""
        value = params.get(name)
        if value is not None:
            return float(value)
        return default if self.absent(name) else None

    def _values(self, params: Mapping[str, float], names: Iterable[str], default: float) -> list[float | None]:
        return [self._value(params, name, default) for name in names]

    #: the role holding the matrix diagonal in this firmware's slot names (ArduPilot DIA, PX4 SCALE)
    _DIAGONAL_ROLE = "diagonal"

    def model_capacity(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None = None
    ) -> str:
        """The largest calibration model the vehicle's parameters can hold for this compass:
        ``"full"`` (diagonal and off-diagonal soft iron), ``"diagonal"`` (no off-diagonal
        parameters) or ``"offset"`` (no soft-iron parameters at all) — the fit's model names.
        Only a complete parameter list (:meth:`for_vehicle`) can show a parameter absent."""
        n = self.names(params, stream_index, device_ids)  # type: ignore[attr-defined]
        if any(self.absent(name) for name in n.get(self._DIAGONAL_ROLE, ())):
            return "offset"
        if any(self.absent(name) for name in n.get("offdiagonal", ())):
            return "diagonal"
        return "full"

    def capacity_note(
        self, params: Mapping[str, float], stream_index: int, device_ids: Mapping[int, int] | None = None
    ) -> str | None:
        """One line for the report when the firmware cannot hold a full soft-iron matrix."""
        capacity = self.model_capacity(params, stream_index, device_ids)
        n = self.names(params, stream_index, device_ids)  # type: ignore[attr-defined]
        if capacity == "offset":
            return f"this firmware holds offsets only (no {n[self._DIAGONAL_ROLE][0]}): fitted offsets only"
        if capacity == "diagonal":
            return f"firmware holds offsets and scales only (no {n['offdiagonal'][0]}): fitted only those"
        return None

    def _representable(self, matrix: NDArray[np.float64], capacity: str, stream_index: int) -> None:
        """Refuse to encode a matrix the firmware cannot hold (its parameters would be dropped)."""
        tol = 1e-6 * max(1.0, float(np.abs(matrix).max()))
        off = matrix - np.diag(np.diag(matrix))
        if capacity == "offset" and np.abs(matrix - np.mean(np.diag(matrix)) * np.eye(3)).max() > tol:
            raise FirmwareError(f"compass {stream_index}: this firmware holds offsets only, but the "
                                f"calibration has a soft-iron matrix", hint="fit with model='offset'")
        if capacity == "diagonal" and np.abs(off).max() > tol:
            raise FirmwareError(f"compass {stream_index}: this firmware holds no off-diagonal soft iron, but "
                                f"the calibration has some", hint="fit with model='diagonal'")

    def _listed(self, params: Mapping[str, float]) -> Any:
        """What name resolution looks in: the values read, plus the vehicle's list when known
        (so a spelling is recognised before its PARAM_VALUE arrives, e.g. in a replay)."""
        return params if self.vehicle_params is None else _Either(params, self.vehicle_params)

    # -- names and types ---------------------------------------------------------------------

    def _register(self, role: str, names: Any, stream_index: int | None) -> None:
        for name in names if isinstance(names, list) else [names]:
            self._types[name] = int(self.profile.param_types[role])
            self._roles[name] = (role, stream_index)

    def param_type(self, name: str) -> int:
        """MAV_PARAM_TYPE of a parameter this profile knows."""
        try:
            return self._types[name]
        except KeyError:
            raise FirmwareError(f"{self.name} profile does not know the parameter {name!r}") from None

    def known_params(self) -> set[str]:
        """Every parameter name (all spellings) the profile maps."""
        return set(self._types)

    def param_from_wire(self, value: float, param_type: int) -> float:
        """The numeric value carried in PARAM_VALUE.param_value (PX4 sends integers bytewise)."""
        if self._bytewise and param_type in _INT_PARAM_TYPES:
            raw = struct.pack("<f", value)
            fmt = _INT_PARAM_TYPES[param_type]
            return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])
        return float(value)

    def param_to_wire(self, value: float, param_type: int) -> float:
        """The float to put in PARAM_SET.param_value (inverse of :meth:`param_from_wire`)."""
        if self._bytewise and param_type in _INT_PARAM_TYPES:
            fmt = _INT_PARAM_TYPES[param_type]
            raw = struct.pack(fmt, int(value)).ljust(4, b"\0")
            return struct.unpack("<f", raw)[0]
        return float(value)

    @staticmethod
    def _resolve(params: Mapping[str, float], canonical: Any, alternate: Any) -> Any:
        """The spelling present on this vehicle: canonical if listed, else the alternate if listed."""
        if isinstance(canonical, list):
            alts = alternate if isinstance(alternate, list) else [None] * len(canonical)
            return [FirmwareBase._resolve(params, c, a) for c, a in zip(canonical, alts, strict=True)]
        if canonical in params or alternate is None or alternate not in params:
            return canonical
        return alternate

    # -- messages ----------------------------------------------------------------------------

    def decode(self, msg: Any) -> tuple[int, NDArray[np.float64]] | None:
        """(stream index, field µT as streamed) for a magnetometer message, else None.

        None also for a message without magnetometer data: an all-zero int16 triple (the
        firmware fills zeros when the compass is absent; Earth's field is never exactly 0) and
        a RAW_IMU from an IMU other than the first (its ``id`` extension field).
        """
        kind = msg.get_type()
        index = self.mag_messages.get(kind)
        if index is None:
            return None
        if kind == "RAW_IMU" and getattr(msg, "id", 0) not in (0, None):
            return None
        counts = [float(getattr(msg, f)) for f in self._instances[index]["fields"]]
        if not any(counts):
            return None
        return index, np.array(counts_to_ut_row(counts, self._stream_scale, self._stream_rounding))

    def message_time_us(self, msg: Any) -> int:
        """Vehicle time of a magnetometer message in µs (time_usec, or time_boot_ms × 1000)."""
        index = self.mag_messages[msg.get_type()]
        time_field = self._instances[index]["time_field"]
        value = int(getattr(msg, time_field))
        return value if time_field == "time_usec" else value * 1000

    # -- helpers for subclasses --------------------------------------------------------------

    def _check_index(self, stream_index: int) -> dict[str, Any]:
        try:
            return self._instances[int(stream_index)]
        except (KeyError, ValueError, TypeError):
            raise FirmwareError(
                f"{self.name} has no compass stream index {stream_index!r}",
                hint=f"valid indices: {sorted(self._instances)}",
            ) from None


class _Either:
    """``in`` over two containers (a parameter dict and the vehicle's list of names)."""

    __slots__ = ("_a", "_b")

    def __init__(self, a: Any, b: Any) -> None:
        self._a, self._b = a, b

    def __contains__(self, name: object) -> bool:
        return name in self._a or name in self._b


def int_param(value: float | None, default: int | None = 0) -> int | None:
    """An integer parameter's value (device id, priority, orientation, type); ``default`` when it
    is missing or not a finite number (only a damaged log holds one: the firmware stores ints)."""
    return default if value is None or not np.isfinite(value) else int(value)


def float32(value: float) -> float:
    """The value as the firmware stores it (IEEE single), back as a Python float (no −0.0)."""
    return float(np.float32(value)) + 0.0


def matrix_params(diagonal_names: Iterable[str], offdiagonal_names: Iterable[str], matrix: ArrayLike,
                  capacity: str) -> dict[str, float]:
    """The soft-iron entries a firmware generation holds, float32-exact: the diagonal unless it
    holds offsets only, the off-diagonals (xy, xz, yz) only when it holds a full matrix."""
    m = np.asarray(matrix, dtype=float)
    out: dict[str, float] = {}
    if capacity != "offset":
        out.update({name: float32(value) for name, value in zip(diagonal_names, np.diag(m), strict=True)})
    if capacity == "full":
        out.update({name: float32(value)
                    for name, value in zip(offdiagonal_names, (m[0, 1], m[0, 2], m[1, 2]), strict=True)})
    return out


def symmetric_matrix(matrix: ArrayLike, what: str) -> NDArray[np.float64]:
    """``matrix`` symmetrised; refuses one that is not symmetric (firmwares store only 6 numbers)."""
    m = np.asarray(matrix, dtype=float).reshape(3, 3)
    if not np.allclose(m, m.T, rtol=1e-6, atol=1e-9 * max(1.0, float(np.abs(m).max()))):
        raise FirmwareError(
            f"the {what} matrix is not symmetric, so it cannot be stored in the firmware's 6 parameters",
            hint="fit with the symmetric (SPD root) soft-iron form",
        )
    return (m + m.T) / 2.0


def stream_rounding(profile: Profile) -> str:
    """The profile's ``stream_rounding`` (default "nearest"), checked."""
    rounding = profile.data.get("stream_rounding", "nearest")
    if rounding not in STREAM_ROUNDINGS:
        raise FirmwareError(f"profile {profile.name}: unknown stream_rounding {rounding!r}",
                            hint=f"use one of {', '.join(STREAM_ROUNDINGS)}")
    return rounding


def counts_to_ut(counts: ArrayLike, ut_per_count: float, rounding: str) -> NDArray[np.float64]:
    """Integer field counts off the wire → the expected field in µT.

    A count truncated toward zero (``int16(x)`` of a float x in counts: RAW_IMU / SCALED_IMU*
    on ArduPilot and PX4) stands for x ∈ [n, n + 1) when n > 0 and x ∈ (n − 1, n] when n < 0:
    its expected value is n + ½·sign(n), not n. Taking n itself biases every axis by half a
    count toward zero (0.05 µT at 1 mG a count), which shifts a fitted offset by about as
    much. n = 0 covers (−1, 1), whose centre is 0. Rounded counts ("nearest") are centred.
    """
    n = np.asarray(counts, dtype=float)
    if rounding == "toward_zero":
        n = n + 0.5 * np.sign(n)
    return n * ut_per_count


def counts_to_ut_row(counts: list[float], ut_per_count: float, rounding: str) -> list[float]:
    """:func:`counts_to_ut` of one reading in plain floats (the live path, a message at a time):
    the same operations in the same order, so the same bits."""
    if rounding == "toward_zero":
        return [(n + (0.5 if n > 0 else -0.5 if n < 0 else 0.0)) * ut_per_count for n in counts]
    return [n * ut_per_count for n in counts]


def quantize_int16_mg(field_mg: NDArray[np.float64]) -> NDArray[np.float64]:
    """A field (mG) as both firmwares put it on the wire: int16 milligauss, truncated toward zero
    (RAW_IMU/SCALED_IMU* xmag..zmag)."""
    return np.clip(np.trunc(field_mg), -32768, 32767)


def as_rows(values: ArrayLike) -> tuple[NDArray[np.float64], bool]:
    """(N, 3) float rows and whether the input was a single (3,) vector."""
    arr = np.asarray(values, dtype=float)
    single = arr.ndim == 1
    rows = arr.reshape(-1, 3)
    return rows, single

"""ArduPilot DataFlash logs (``.bin``), every generation → session events.

The log's own FMT rows define every other row, so old and new layouts read alike. What the rows
carry, by generation (AP_Logger LogStructure.h):

* **time**: ``TimeUS`` (µs since boot, ArduPilot ≥ 3.3) or ``TimeMS`` (ms, older logs);
* **magnetometer**: ``MAG`` with an instance column ``I`` (≥ 4.0), or ``MAG`` / ``MAG2`` /
  ``MAG3`` for compasses 0 / 1 / 2 (older). ``MagX..Z`` is the *corrected* field in mG, as the
  firmware uses it; ``MOX..Z`` (≥ 4.0) or ``MOfsX..Z`` (older) the motor term it added;
* **parameters**: ``PARM`` rows (``Name``, ``Value``, and ``Default`` since 4.1: ignored). The
  firmware writes its whole parameter table when a log starts and a row on every change, so the
  rows before the first reading are the vehicle's whole list unless that part is damaged;
* **motor state**, for rows without a motor column: battery current ``BAT.Curr`` (A) and the
  throttle ``CTUN.ThO`` (0…1);
* **position** ``GPS`` (Status ≥ 3, Lat/Lng/Alt) and **attitude** ``ATT`` (Roll/Pitch/Yaw °).

Each reading is un-applied with the PARM values in force at its own time, the motor term the
row itself records (the exact offset the firmware added) taken out where the firmware put it in:
before the matrix before 4.0, after it since (``firmware.ardupilot``).

The rows are framed here, the way pymavlink's ``DFReader_binary._parse_next`` frames them (a row
is ``A3 95``, a type some FMT row defined, then that FMT's length; anything else is skipped up
to the next such header), but only the rows a reader asks for are decoded, with pymavlink's own
``DFFormat`` / ``DFMessage`` (its column types and multipliers). A flight log is mostly rows no
calibration reads (EKF, IMU, barometer …): framing them without decoding makes a read several
times faster than DFReader's, and nothing is printed, so nothing reaches the user's screen.
The damage met is counted instead (``Recording.damaged``: damaged stretches skipped).
"""

from __future__ import annotations

import array
import math
import mmap
import struct
from collections.abc import Callable, Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gcs_magcal import events as ev
from gcs_magcal.errors import InputError
from gcs_magcal.logs.summary import Recording, is_simulator_param

_MG_TO_UT = 0.1
_HEAD1, _HEAD2 = 0xA3, 0x95
_HEADER = bytes((_HEAD1, _HEAD2))
_FMT_TYPE = 0x80
_MOTOR_COLUMNS = (("MOX", "MOY", "MOZ"), ("MOfsX", "MOfsY", "MOfsZ"))
_INSTANCES = (0, 1, 2)  # ArduPilot's compass streams / COMPASS_* parameter sets
_MAG_KINDS = frozenset({"MAG", "MAG2", "MAG3"})
#: the rows replay reads (MAG* always: their clock tells junk read as rows from real ones)
REPLAY_KINDS = frozenset({"PARM", "GPS", "ATT", "BAT", "CTUN"}) | _MAG_KINDS
_TAIL_BYTES = 528  # DFReader: "APM logs often contain garbage at end"; a skip this close to it is no stretch
_MAX_JUMP_US = 60_000_000


class DataFlashMessages:
    """The rows of a DataFlash log, in order, as pymavlink ``DFMessage`` objects: those of
    ``kinds`` (every row when None). The file is memory-mapped, never read whole.

    Damage is counted as it is met (``damaged``): a stretch skipped to the next row header, a row
    whose FMT cannot frame it, a row cut short by junk, a run of magnetometer rows whose clock
    cannot be right."""

    def __init__(self, path: Path, kinds: Collection[str] | None = None) -> None:
        self.path = path
        self.kinds = None if kinds is None else frozenset(kinds) | _MAG_KINDS
        self.stretches = 0  # skips to the next header (not at the end of the file), unframeable rows
        self.tail_junk = False  # junk at the end of the file, or an FMT row that defines nothing
        self.implausible = 0  # stretches of rows whose time cannot be right (junk read as rows)
        self.cut = 0  # rows cut by junk (each also makes the framing skip bytes: the same stretch)
        self.offset = 0
        self._clock: int | None = None
        self._rejected = 0
        try:
            with open(path, "rb") as f:
                self._size = f.seek(0, 2)
        except OSError as err:
            raise InputError(f"{path} is not a readable DataFlash log ({err.strerror or err})",
                             hint="download the log again from the vehicle") from None

    @property
    def damaged(self) -> int:
        return max(self.stretches or int(self.tail_junk), self.cut) + self.implausible

    @property
    def fraction(self) -> float:
        return min(1.0, self.offset / (self._size or 1))

    def __iter__(self) -> Iterator[Any]:
        if not self._size:
            return
        with open(self.path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            yield from self._rows(data)

    def _rows(self, data: mmap.mmap) -> Iterator[Any]:
        """DFReader_binary._parse_next's framing: header, a known type, that type's length; a row
        whose FMT's columns do not fill its length is skipped by its 3 header bytes."""
        from pymavlink.DFReader import DFFormat, DFMessage

        fmt_format = DFFormat(_FMT_TYPE, "FMT", 89, "BBnNZ", "Type,Length,Name,Format,Columns")
        formats: dict[int, Any] = {}
        lengths: dict[int, int] = {}  # type → row length, for the types whose FMT frames its rows
        unframed: set[int] = set()  # types defined by an FMT whose columns are not its length
        unpackers: dict[int, Callable[[bytes], tuple]] = {}
        wanted: set[int] = set()

        def define(fmt: Any) -> None:
            t = fmt.type
            formats[t] = fmt
            size = struct.calcsize(fmt.msg_struct)
            if size + 3 == fmt.len:
                lengths[t], unpackers[t] = fmt.len, struct.Struct(fmt.msg_struct).unpack
                unframed.discard(t)
            else:
                lengths.pop(t, None)
                unframed.add(t)
            if self.kinds is None or fmt.name in self.kinds or t == _FMT_TYPE:
                wanted.add(t)
            else:
                wanted.discard(t)

        define(fmt_format)
        n, p = len(data), 0
        while n - p >= 3:
            t = data[p + 2]
            if data[p] != _HEAD1 or data[p + 1] != _HEAD2 or (t not in lengths and t not in unframed):
                p = self._resynchronise(data, p + 1, lengths, unframed)
                continue
            if t in unframed:  # DFReader: "Failed to parse", then on from the byte after the header
                if n - p - 3 < _TAIL_BYTES:
                    break
                self.stretches += 1
                p += 3
                continue
            length = lengths[t]
            if n - p < length:
                break  # a row cut by the end of the file
            start, p = p, p + length
            self.offset = p
            # DataFlash rows carry no checksum: junk after a row may have cut into it
            cut = n - p >= 2 and (data[p] != _HEAD1 or data[p + 1] != _HEAD2)
            if t not in wanted:
                self.cut += cut
                continue
            fmt = formats[t]
            elements = list(unpackers[t](data[start + 3:p]))
            for i in fmt.a_indexes:
                elements[i] = array.array("h", elements[i])
            if t == _FMT_TYPE:  # in force from here on, even when junk follows the row (as in DFReader)
                defined = _format(elements, formats.get(elements[0]), DFFormat)
                if defined is None:
                    self.tail_junk = True  # DFReader: the FMT row is skipped by its header bytes
                    p = start + 3
                    continue
                define(defined)
            self.cut += cut
            if cut:
                continue
            msg = DFMessage(fmt, elements, True, None)
            if self._plausible(msg):
                yield msg
        self.offset = n

    def _resynchronise(self, data: mmap.mmap, p: int, lengths: Mapping[int, int], unframed: set[int]) -> int:
        """The next row header after damaged bytes at ``p - 1`` (the end of the file if none).
        As in DFReader, each ``A3 95`` met ends a stretch, even one of a type no FMT defined
        (rows of a type whose FMT was damaged are each a stretch)."""
        n = len(data)
        while True:
            p = data.find(_HEADER, p)
            if p < 0 or n - p < 3:
                self.tail_junk = True
                return n
            if n - p >= _TAIL_BYTES:
                self.stretches += 1
            else:
                self.tail_junk = True
            if data[p + 2] in lengths or data[p + 2] in unframed:
                return p
            p += 1

    def _plausible(self, msg: Any) -> bool:
        """False for a row read out of damaged bytes: the framing resynchronises on any ``A3 95``
        followed by a known type, so junk can pass as a row, but its time column is then random.
        A magnetometer row must not run backwards nor jump more than a minute ahead of the ones
        before it (a log is one boot: its clock only runs forward); after many rows that all
        disagree, the clock is taken to have been the damaged one. (Only MAG rows: old GPS rows'
        ``TimeMS`` is GPS time of week, another clock.)"""
        time_us = _time_us(msg) if _mag_instance(msg) is not None else None
        if time_us is None:
            return True
        if self._clock is None or self._clock <= time_us <= self._clock + _MAX_JUMP_US or self._rejected > 50:
            self._clock, self._rejected = time_us, 0
            return True
        if not self._rejected:
            self.implausible += 1  # a new damaged stretch
        self._rejected += 1
        return False


def _format(elements: list, old: Any, dfformat: Callable[..., Any]) -> Any:
    """The DFFormat an FMT row defines (Type, Length, Name, Format, Columns); None for one that
    cannot be (a format character pymavlink does not know, a length shorter than the header, not
    one column name per format character, as AP_Logger's structure check demands; text where a
    number should be)."""
    from pymavlink.DFReader import FORMAT_TO_STRUCT, null_term

    try:
        ftype, length, name, form, columns = elements[:5]
        form, name, columns = null_term(form), null_term(name), null_term(columns)
        if not isinstance(ftype, int) or not isinstance(length, int) or length < 3 or \
                any(c not in FORMAT_TO_STRUCT for c in form) or len(columns.split(",")) != max(1, len(form)):
            return None
        return dfformat(ftype, name, length, form, columns, oldfmt=old)
    except Exception:  # DFFormat raises bare Exceptions on what damage makes of an FMT row
        return None


#: a century of uptime: a larger boot time is a damaged byte, not a clock
_MAX_BOOT_US = 100 * 365 * 86400 * 10**6


def _number(msg: Any, name: str) -> float | None:
    """A row's column as a finite number; None when the row lacks it or holds something else
    (a row whose FMT was damaged has other columns, or text where a number should be)."""
    try:
        value = float(getattr(msg, name, None))
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _time_us(msg: Any) -> int | None:
    """The row's boot time in µs; None when it has none, or one no boot can reach (negative, or
    past ``_MAX_BOOT_US``): a damaged byte in a TimeUS column, which must not reach the session."""
    stamp = _number(msg, "TimeUS")
    if stamp is None:
        stamp = _number(msg, "TimeMS")
        stamp = None if stamp is None else stamp * 1000
    return None if stamp is None or not 0 <= stamp < _MAX_BOOT_US else int(stamp)


def _parameter(msg: Any) -> tuple[str, float] | None:
    """(name, value) of a PARM row, None for a damaged one or a simulator parameter."""
    name, value = getattr(msg, "Name", None), _number(msg, "Value")
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    if not isinstance(name, str) or value is None:
        return None
    name = name.rstrip("\0")
    return None if not name or is_simulator_param(name) else (name, value)


def _mag_instance(msg: Any) -> int | None:
    """The compass (stream index 0…2) of a MAG / MAG2 / MAG3 row; None for any other row, and for
    an instance the MAVLink streams and parameter sets do not have (a 4th compass, or a row read
    out of damaged bytes)."""
    kind = msg.get_type()
    if kind == "MAG":
        instance = getattr(msg, "I", 0) or 0
    elif kind in ("MAG2", "MAG3"):
        instance = int(kind[-1]) - 1
    else:
        return None
    return int(instance) if instance in _INSTANCES else None


def _motor_term_mg(msg: Any) -> np.ndarray | None:
    for names in _MOTOR_COLUMNS:
        values = [_number(msg, n) for n in names]
        if all(v is not None for v in values):
            return np.array(values, dtype=float)
    return None


def scan(path: Path, initial_params: Mapping[str, float]) -> Recording:
    """First pass: final parameters, whether the whole list is there, compasses."""
    from gcs_magcal.firmware import get_firmware

    params = dict(initial_params)
    in_log: set[str] = set()
    instances: set[int] = set()
    messages = DataFlashMessages(path, ("PARM",))  # and the MAG rows, always read
    damaged_before_first_reading = None
    for msg in messages:
        kind = msg.get_type()
        if kind == "PARM":
            parameter = _parameter(msg)
            if parameter is not None:
                params[parameter[0]] = parameter[1]
                in_log.add(parameter[0])
        else:
            instance = _mag_instance(msg)
            if instance is not None:
                instances.add(instance)
                if damaged_before_first_reading is None:  # the parameter block is before it
                    damaged_before_first_reading = messages.stretches + messages.implausible + messages.cut
    complete = bool(in_log) and not damaged_before_first_reading
    return Recording(path, "dataflash", get_firmware("ardupilot"), params, instances, params_complete=complete,
                     params_in_log=len(in_log), initial_params=dict(initial_params), damaged=messages.damaged)


class _Unapply:
    """``firmware.unapply`` of one row, from maps computed once per compass and parameter set:
    ``raw = L·streamed + c + K·term`` (µT; ``term`` the row's logged motor term, mG). Exact up to
    rounding: both firmware models are affine in the field and add the motor term linearly
    (see ``MagDecoder.motor_matters``), so L, c and K come from the firmware's own un-apply at a
    zero and at unit terms. A row without a motor column is un-applied under its motor state
    (from current / throttle), one map per state met. ``forget()`` on a parameter change."""

    _MAX_MAPS = 4096  # a long flight's currents and throttles without end

    def __init__(self, firmware: Any, params: Mapping[str, float]) -> None:
        self.firmware, self.params = firmware, params
        self._maps: dict[tuple[int, Any], tuple[np.ndarray, np.ndarray, np.ndarray | None] | str] = {}

    def forget(self) -> None:
        self._maps.clear()

    def __call__(self, streamed_ut: np.ndarray, instance: int, motor_mg: np.ndarray | None,
                 motor: Any) -> tuple[np.ndarray, bool, str | None]:
        """(raw µT, known, why not)."""
        from gcs_magcal.firmware.decoder import apply_affine

        key = (instance, None if motor_mg is not None else motor)
        found = self._maps.get(key)
        if found is None:
            if len(self._maps) >= self._MAX_MAPS:
                self._maps.clear()
            found = self._maps[key] = self._map(instance, motor_mg is not None, motor)
        if isinstance(found, str):
            return streamed_ut, False, found
        L, c, K = found
        raw = apply_affine((L, c), streamed_ut.reshape(1, 3))[0]
        if K is not None:
            raw = raw + apply_affine((K, np.zeros(3)), motor_mg.reshape(1, 3))[0]
        return raw, True, None

    def _map(self, instance: int, logged: bool, motor: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | str:
        from gcs_magcal.firmware.base import FirmwareError, MotorState

        try:
            if not logged:
                return (*self.firmware.unapply_affine(self.params, instance, motor=motor), None)
            L, c = self.firmware.unapply_affine(self.params, instance, motor=MotorState(logged_term_mg=(0.0, 0.0, 0.0)))
            unit_terms = [self.firmware.unapply(np.zeros(3), self.params, instance,
                                                motor=MotorState(logged_term_mg=tuple(e))) for e in np.eye(3)]
            return L, c, np.stack(unit_terms, axis=1) - c[:, None]
        except (FirmwareError, ValueError, np.linalg.LinAlgError) as err:
            return str(err)


def events(recording: Recording, *, progress: Callable[[float], None] | None = None) -> Iterator[Any]:
    """Events of a DataFlash log: PARM → ParamEvent, MAG* → SampleEvent, GPS → position, ATT → attitude."""
    from gcs_magcal.attitude import q_from_euler
    from gcs_magcal.events import Sample
    from gcs_magcal.firmware.base import MotorState

    firmware = recording.decoder_firmware()
    params: dict[str, float] = dict(recording.initial_params)
    unapply = _Unapply(firmware, params)
    throttle: float | None = None
    current_a: float | None = None
    messages = DataFlashMessages(recording.path, REPLAY_KINDS)
    for n, msg in enumerate(messages):
        if progress is not None and n % 20_000 == 0:
            progress(messages.fraction)
        kind = msg.get_type()
        if kind == "PARM":
            parameter = _parameter(msg)
            if parameter is not None:
                if params.get(parameter[0]) != parameter[1]:
                    params[parameter[0]] = parameter[1]
                    unapply.forget()
                yield ev.ParamEvent(*parameter)
        elif kind == "GPS":
            lat, lon, alt, status = (_number(msg, c) for c in ("Lat", "Lng", "Alt", "Status"))
            if status is not None and status >= 3 and None not in (lat, lon, alt) and (lat, lon) != (0, 0):
                yield ev.PositionEvent(lat, lon, alt)
        elif kind == "ATT":
            angles = [_number(msg, a) for a in ("Roll", "Pitch", "Yaw")]
            time_us = _time_us(msg)
            if time_us is not None and None not in angles:
                yield ev.AttitudeEvent(time_us, q_from_euler(*(math.radians(a) for a in angles)))
        elif kind == "BAT" and _number(msg, "Curr") is not None:
            current_a = _number(msg, "Curr")
        elif kind == "CTUN" and _number(msg, "ThO") is not None:
            throttle = _number(msg, "ThO")
        else:
            instance = _mag_instance(msg)
            time_us = _time_us(msg)
            field_mg = [_number(msg, c) for c in ("MagX", "MagY", "MagZ")]
            if instance is None or time_us is None or None in field_mg:
                continue
            streamed = np.array(field_mg, dtype=float) * _MG_TO_UT
            if not np.any(streamed):
                continue  # an absent compass logs zeros
            motor_mg = _motor_term_mg(msg)
            # the row's own motor column is the exact term; the firmware model puts it before M
            # (before 4.0) or after it; without one, the term from current / throttle
            motor = MotorState(throttle=throttle, current_a=current_a) if motor_mg is None else None
            raw, known, reason = unapply(streamed, instance, motor_mg, motor)
            yield ev.SampleEvent(Sample(time_us, instance, np.asarray(raw, dtype=float), streamed, known, reason))
    if progress is not None:
        progress(1.0)

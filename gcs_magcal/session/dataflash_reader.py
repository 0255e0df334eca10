"""ArduPilot DataFlash logs (``.bin``), every generation → session events.

Read with pymavlink's DFReader (the log's own FMT rows define every other row, so old and new
layouts read alike). What the rows carry, by generation (AP_Logger LogStructure.h):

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

Each reading is un-applied with the PARM values in force at its own time, after removing the
motor term the row itself records (the exact offset the firmware added).

DFReader prints its complaints about damaged bytes ("bad header", "Skipped N bad bytes" …) on
stdout and stderr; here they are caught and only counted (``Recording.damaged``: damaged
stretches skipped), and an exception inside DFReader skips ahead instead of ending the read.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gcs_magcal.errors import InputError
from gcs_magcal.session import events as ev
from gcs_magcal.session.recording import Recording, is_simulator_param

_MG_TO_UT = 0.1
_HEADER = b"\xa3\x95"
_MOTOR_COLUMNS = (("MOX", "MOY", "MOZ"), ("MOfsX", "MOfsY", "MOfsZ"))
_INSTANCES = (0, 1, 2)  # ArduPilot's compass streams / COMPASS_* parameter sets
_MAX_SKIPS = 10_000
_MAX_JUMP_US = 60_000_000  # exceptions inside DFReader skipped over before the rest of the file is given up


class _Complaints(io.StringIO):
    """What DFReader prints, kept from the screen and counted as damaged stretches: one per
    "Skipped N bad bytes" / failed parse while reading (the indexing pass's per-byte "bad header"
    lines describe the same stretches; counted only if nothing else is)."""

    def _lines(self) -> list[str]:
        return [line for line in self.getvalue().splitlines() if line.strip() and "dfindexer" not in line
                and "pip install" not in line]

    def reading(self) -> int:
        """Complaints of the reading pass (one per damaged stretch)."""
        return sum(1 for line in self._lines() if line.startswith(("Skipped", "Failed to parse", "bad msg")))

    def stretches(self) -> int:
        return self.reading() or (1 if self._lines() else 0)


@contextlib.contextmanager
def _captured(sink: io.StringIO) -> Iterator[None]:
    """What is printed meanwhile goes to ``sink``, not the screen: Python's ``print`` and also
    what a C extension writes to file descriptors 1 and 2 (pymavlink's fast DataFlash indexer
    reports every bad header byte that way)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with tempfile.TemporaryFile() as spool:
            os.dup2(spool.fileno(), 1)
            os.dup2(spool.fileno(), 2)
            try:
                with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
                    yield
            finally:
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
                spool.seek(0)
                sink.write(spool.read().decode("utf-8", "replace"))
    finally:
        for fd in saved:
            os.close(fd)


class DataFlashMessages:
    """The rows of a DataFlash log, in order; ``complaints`` what the reader said of damage."""

    def __init__(self, path: Path) -> None:
        from pymavlink import DFReader

        self.path = path
        self.complaints = _Complaints()
        self.skips = 0
        self.implausible = 0  # stretches of rows whose time cannot be right (junk read as rows)
        self.cut = 0  # rows cut by junk (each also makes DFReader skip bytes: the same stretch)
        self._clock: int | None = None
        self._rejected = 0
        with _captured(self.complaints):
            try:
                self.reader = DFReader.DFReader_binary(str(path))
            except Exception as err:  # DFReader raises bare Exceptions on malformed FMT records
                raise InputError(f"{path} is not a readable DataFlash log ({err})",
                                 hint="download the log again from the vehicle") from None

    @property
    def damaged(self) -> int:
        return max(self.complaints.stretches(), self.cut) + self.skips + self.implausible

    @property
    def fraction(self) -> float:
        size = getattr(self.reader, "data_len", 0) or 1
        return min(1.0, getattr(self.reader, "offset", 0) / size)

    def __iter__(self) -> Iterator[Any]:
        reader = self.reader
        while True:
            with contextlib.redirect_stdout(self.complaints), contextlib.redirect_stderr(self.complaints):
                try:
                    msg = reader.recv_msg()
                except Exception:  # a damaged row DFReader cannot take apart: skip a byte, resynchronise
                    self.skips += 1
                    offset = int(getattr(reader, "offset", 0)) + 1
                    if self.skips > _MAX_SKIPS or offset >= reader.data_len:
                        return
                    reader.offset, reader.remaining = offset, reader.data_len - offset
                    continue
            if msg is None:
                return
            if self._followed_by_a_row() and self._plausible(msg):
                yield msg

    def _followed_by_a_row(self) -> bool:
        """DataFlash rows carry no checksum; a row that junk cut into is recognised by what
        follows it: not the next row's ``A3 95`` header (nor the end of the file)."""
        reader = self.reader
        after = reader.data_map[reader.offset:reader.offset + 2]
        if len(after) < 2 or after == _HEADER:
            return True
        self.cut += 1
        return False

    def _plausible(self, msg: Any) -> bool:
        """False for a row read out of damaged bytes: DFReader resynchronises on any ``A3 95``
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
    messages = DataFlashMessages(path)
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
                    damaged_before_first_reading = messages.skips + messages.implausible + messages.cut + \
                        messages.complaints.reading()
    complete = bool(in_log) and not damaged_before_first_reading
    return Recording(path, "dataflash", get_firmware("ardupilot"), params, instances, params_complete=complete,
                     params_in_log=len(in_log), initial_params=dict(initial_params), damaged=messages.damaged)


def events(recording: Recording, *, progress: Callable[[float], None] | None = None) -> Iterator[Any]:
    """Events of a DataFlash log: PARM → ParamEvent, MAG* → SampleEvent, GPS → position, ATT → attitude."""
    from gcs_magcal.attitude import q_from_euler
    from gcs_magcal.firmware.base import FirmwareError, MotorState, Sample

    firmware = recording.decoder_firmware()
    params: dict[str, float] = dict(recording.initial_params)
    still_motor = MotorState(throttle=0.0, current_a=0.0)  # the logged motor term already is the motor term
    throttle: float | None = None
    current_a: float | None = None
    messages = DataFlashMessages(recording.path)
    for n, msg in enumerate(messages):
        if progress is not None and n % 20_000 == 0:
            progress(messages.fraction)
        kind = msg.get_type()
        if kind == "PARM":
            parameter = _parameter(msg)
            if parameter is not None:
                params[parameter[0]] = parameter[1]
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
            if motor_mg is None:  # no motor column: the firmware's own term from current / throttle
                field, motor = streamed, MotorState(throttle=throttle, current_a=current_a)
            else:
                field, motor = streamed - motor_mg * _MG_TO_UT, still_motor
            try:
                raw = firmware.unapply(field, params, instance, motor=motor)
                known, reason = True, None
            except (FirmwareError, ValueError, np.linalg.LinAlgError) as err:
                raw, known, reason = streamed, False, str(err)
            yield ev.SampleEvent(Sample(time_us, instance, np.asarray(raw, dtype=float), streamed, known, reason))
    if progress is not None:
        progress(1.0)

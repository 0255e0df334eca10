"""Offline calibration: any recording → per-compass samples through the session's own code.

Two kinds of recording are read:

* **tlogs** (this tool, Mission Planner, QGroundControl, MAVProxy — all the same format) are
  opened as a link (``open_link(path)``, LINK's replay) and their messages go through
  :class:`~gcs_magcal.session.sources.MessageEvents`, exactly as in a live session: each
  PARAM_VALUE updates the decoder before the next magnetometer message, so every sample is
  un-applied with the calibration in force at its own time, and samples before the calibration
  is known are refused by the session (not silently mixed).
* **ArduPilot DataFlash logs** (``.bin``) are read with pymavlink's DFReader. MAG (with an
  instance column ``I``) or MAG/MAG2/MAG3 carry the corrected field in mG; PARM rows set the
  parameters in force as they appear, and the field is un-applied through the ArduPilot firmware
  mapping after removing the motor term the log itself records (MOX/MOY/MOZ, the exact offset the
  firmware added). GPS gives the position (for the expected field), ATT the attitude.

Both are read twice: a first pass learns the final parameters and which compasses appear (so
the session can open its compasses as after a live parameter download), the second feeds the
events. Anything unreadable is an :class:`~gcs_magcal.errors.InputError` naming the problem.
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs_magcal.errors import GcsMagcalError, InputError
from gcs_magcal.session import events as ev
from gcs_magcal.session.machine import CalibrationSession, SessionConfig

_DATAFLASH_MAGIC = b"\xa3\x95"
_MG_TO_UT = 0.1


@dataclass
class Recording:
    """What the first pass learnt about a recording."""

    path: Path
    kind: str  # "tlog" | "dataflash"
    firmware: Any
    params: dict[str, float]  # the values in force at the end
    instances: set[int] = field(default_factory=set)  # magnetometer stream indices seen

    @property
    def autopilot(self) -> str:
        return self.firmware.name


def detect_kind(path: Path) -> str:
    """"dataflash" or "tlog", from the first bytes (extensions lie: .log, .BIN, .tlog.1 …)."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except FileNotFoundError:
        raise InputError(f"{path} does not exist", hint="check the file name") from None
    except IsADirectoryError:
        raise InputError(f"{path} is a folder, not a recording", hint="give a .tlog or .bin file") from None
    except OSError as err:
        raise InputError(f"{path} cannot be read ({err.strerror})", hint="check the file's permissions") from None
    if not head:
        raise InputError(f"{path} is empty", hint="the recording was not written; use another file")
    if head.startswith(_DATAFLASH_MAGIC):
        return "dataflash"
    if path.suffix.lower() in (".bin", ".log") and head[8:9] not in (b"\xfd", b"\xfe"):
        raise InputError(f"{path} is not an ArduPilot DataFlash log (it does not start with a log header)",
                         hint="give a .bin log as downloaded from the vehicle, or a .tlog")
    return "tlog"


# ---------------------------------------------------------------------------------------------
# tlogs


def _open_tlog(path: Path) -> Any:
    from gcs_magcal.link import open_link

    try:
        return open_link(str(path))
    except GcsMagcalError as err:  # a recording that is not a vehicle's: bad input, not a bad link
        raise InputError(str(err), hint=err.hint or "check that it is a telemetry log (.tlog) of a vehicle") from None


def scan_tlog_recording(path: Path) -> Recording:
    from gcs_magcal.session.sources import MessageEvents, message_types

    link = _open_tlog(path)
    try:
        firmware = link.firmware
        params: dict[str, float] = {}
        instances: set[int] = set()
        probe = MessageEvents(firmware, _NullDecoder())
        with link.subscribe(message_types(firmware), maxsize=100_000) as sub:
            while (msg := sub.get(timeout_s=5.0)) is not None:
                for event in probe.events(msg):
                    if isinstance(event, ev.ParamEvent):
                        params[event.name] = event.value
                decoded = firmware.decode(msg) if msg.get_type() in firmware.mag_messages else None
                if decoded is not None:
                    instances.add(decoded[0])
    finally:
        link.close()
    return Recording(path, "tlog", firmware, params, instances)


class _NullDecoder:
    """Stands in for a MagDecoder while only parameters are being collected."""

    def decode(self, msg: Any) -> None:
        return None


def tlog_events(recording: Recording) -> Iterator[Any]:
    """The recording's events in order, each sample un-applied with the calibration then in force."""
    from gcs_magcal.firmware import MagDecoder
    from gcs_magcal.session.sources import MessageEvents, message_types

    link = _open_tlog(recording.path)
    try:
        source = MessageEvents(recording.firmware, MagDecoder(recording.firmware, {}))
        with link.subscribe(message_types(recording.firmware), maxsize=100_000) as sub:
            while (msg := sub.get(timeout_s=5.0)) is not None:
                yield from source.events(msg)
    finally:
        link.close()


# ---------------------------------------------------------------------------------------------
# DataFlash


def _dataflash_reader(path: Path) -> Any:
    from pymavlink import DFReader

    # DFReader prints its complaints about bad bytes on stdout; keep stdout for the report.
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            return DFReader.DFReader_binary(str(path))
        except Exception as err:  # DFReader raises bare Exceptions on malformed FMT records
            raise InputError(f"{path} is not a readable DataFlash log ({err})",
                             hint="download the log again from the vehicle") from None


def _dataflash_messages(path: Path) -> Iterator[Any]:
    reader = _dataflash_reader(path)
    while True:
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                msg = reader.recv_msg()
            except Exception as err:
                raise InputError(f"{path} is corrupt at byte {getattr(reader, 'offset', '?')} ({err})",
                                 hint="the log may be truncated or damaged; try another copy") from None
        if msg is None:
            return
        yield msg


def _mag_instance(msg: Any) -> int | None:
    kind = msg.get_type()
    if kind == "MAG":
        return int(getattr(msg, "I", 0) or 0)
    if kind in ("MAG2", "MAG3"):
        return int(kind[-1]) - 1
    return None


def scan_dataflash(path: Path) -> Recording:
    from gcs_magcal.firmware import get_firmware

    params: dict[str, float] = {}
    instances: set[int] = set()
    for msg in _dataflash_messages(path):
        kind = msg.get_type()
        if kind == "PARM":
            params[str(msg.Name)] = float(msg.Value)
        else:
            instance = _mag_instance(msg)
            if instance is not None:
                instances.add(instance)
    return Recording(path, "dataflash", get_firmware("ardupilot"), params, instances)


def dataflash_events(recording: Recording) -> Iterator[Any]:
    """Events of a DataFlash log: PARM → ParamEvent, MAG* → SampleEvent, GPS → position, ATT → attitude."""
    from gcs_magcal.attitude import q_from_euler
    from gcs_magcal.firmware.base import FirmwareError, MotorState, Sample

    firmware = recording.firmware
    params: dict[str, float] = {}
    still_motor = MotorState(throttle=0.0, current_a=0.0)  # the logged MO* already is the motor term
    for msg in _dataflash_messages(recording.path):
        kind = msg.get_type()
        if kind == "PARM":
            params[str(msg.Name)] = float(msg.Value)
            yield ev.ParamEvent(str(msg.Name), float(msg.Value))
        elif kind == "GPS":
            if int(getattr(msg, "Status", 0)) >= 3 and (msg.Lat, msg.Lng) != (0, 0):
                yield ev.PositionEvent(float(msg.Lat), float(msg.Lng), float(msg.Alt))
        elif kind == "ATT":
            yield ev.AttitudeEvent(int(msg.TimeUS),
                                   q_from_euler(*(math.radians(getattr(msg, a)) for a in ("Roll", "Pitch", "Yaw"))))
        else:
            instance = _mag_instance(msg)
            if instance is None:
                continue
            streamed = np.array([msg.MagX, msg.MagY, msg.MagZ], dtype=float) * _MG_TO_UT
            if not np.any(streamed):
                continue  # an absent compass logs zeros
            motor = np.array([getattr(msg, f, 0.0) for f in ("MOX", "MOY", "MOZ")], dtype=float) * _MG_TO_UT
            try:
                raw = firmware.unapply(streamed - motor, params, instance, motor=still_motor)
                known, reason = True, None
            except FirmwareError as err:
                raw, known, reason = streamed, False, str(err)
            yield ev.SampleEvent(Sample(int(msg.TimeUS), instance, np.asarray(raw, dtype=float), streamed,
                                        known, reason))


# ---------------------------------------------------------------------------------------------
# Running a recording through a session


def scan(path: str | Path) -> Recording:
    """First pass over any recording (raises InputError when it is unusable)."""
    path = Path(path)
    kind = detect_kind(path)
    recording = scan_dataflash(path) if kind == "dataflash" else scan_tlog_recording(path)
    if not recording.instances:
        raise InputError(f"{path} contains no magnetometer readings",
                         hint="record with the compass messages streamed (RAW_IMU / SCALED_IMU* or a MAG log)")
    return recording


def recording_events(recording: Recording) -> Iterator[Any]:
    return dataflash_events(recording) if recording.kind == "dataflash" else tlog_events(recording)


def replay(path: str | Path, *, config: SessionConfig | None = None,
           progress: Any = None) -> tuple[CalibrationSession, Recording]:
    """Calibrate from a recording: returns the session (in REVIEW, or FAILED) and what was read.

    ``config.compasses`` selects compasses (default: every one that appears in the recording);
    ``progress(n_events)`` is called now and then for a progress display.
    """
    import dataclasses

    recording = scan(path)
    config = config or SessionConfig()
    wanted = config.compasses if config.compasses is not None else frozenset(recording.instances)
    missing = sorted(set(wanted) - recording.instances)
    if missing:
        raise InputError(f"{recording.path} has no readings of compass {', '.join(map(str, missing))} "
                         f"(it has {', '.join(map(str, sorted(recording.instances)))})",
                         hint="choose one of those with --compass, or --compass all")
    config = dataclasses.replace(config, compasses=frozenset(wanted), live_fit=False, compasses_seen=True)
    session = CalibrationSession(recording.firmware, config=config)
    session.handle(ev.Connected(recording.autopilot, 0))
    # the final parameters, so the compass slots open as after a live parameter download
    session.handle(ev.ParamsRead(dict(recording.params)))
    for n, event in enumerate(recording_events(recording)):
        session.handle(event)
        if session.ended or session.state.value != "collect":
            break
        if progress is not None and n % 2000 == 0:
            progress(n)
    if session.state.value == "collect":
        session.handle(ev.StopCollect("end of the recording"))
    return session, recording

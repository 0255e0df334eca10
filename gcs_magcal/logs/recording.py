"""A recording (tlog or DataFlash log) as the session reads it: what it holds, then its events.

:func:`scan` makes the first pass: which kind of file it is (:func:`detect_kind`), the firmware,
the parameters in force at the end, whether the vehicle's whole parameter list is in it, and
which compasses stream. :func:`events` then gives the recording's events in order, each sample
un-applied with the calibration in force at its own time. The readers themselves are
:mod:`~gcs_magcal.logs.tlog` and :mod:`~gcs_magcal.logs.dataflash`; replay
and ``calibrate --resume`` both read recordings through here.

``params_file`` (``replay --params FILE``): a Mission Planner / MAVProxy ``.param`` or a
QGroundControl ``.params`` saved from the vehicle. Its values are taken as the parameters in
force from the start of the recording (QGroundControl caches the parameters and often records
no download); the recording's own PARAM_VALUE / PARM rows still update them as they come. A file
is not the vehicle's whole list as the vehicle sent it, so only the recording's own download can
make the list complete.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from gcs_magcal import events as ev
from gcs_magcal.errors import InputError
from gcs_magcal.logs import dataflash as dataflash_reader
from gcs_magcal.logs import tlog as tlog_reader
from gcs_magcal.logs.param_file import read_param_file
from gcs_magcal.logs.summary import Recording, is_simulator_param

_DATAFLASH_MAGIC = b"\xa3\x95"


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


def read_params_file(path: str | Path) -> dict[str, float]:
    """``--params FILE``: a Mission Planner / MAVProxy ``.param`` or QGroundControl ``.params``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"the parameter file {path} does not exist" if not path.exists()
                         else f"{path} is not a parameter file", hint="give the .param / .params file saved "
                                                                      "from this vehicle")
    return {k: v for k, v in read_param_file(path).items() if not is_simulator_param(k)}


def scan(path: str | Path, *, params_file: str | Path | None = None) -> Recording:
    """First pass over any recording (raises InputError when it is unusable)."""
    path = Path(path)
    kind = detect_kind(path)
    initial = read_params_file(params_file) if params_file is not None else {}
    reader = dataflash_reader if kind == "dataflash" else tlog_reader
    recording = reader.scan(path, initial)
    if params_file is not None:
        recording.params_file = Path(params_file)
    if not recording.instances:
        raise InputError(f"{path} contains no magnetometer readings",
                         hint="record with the compass messages streamed (RAW_IMU / SCALED_IMU* or a MAG log)")
    return recording


def events(recording: Recording, *, progress: Callable[[float], None] | None = None) -> Iterator[Any]:
    """The recording's events in order (tlogs in bulk: :class:`~.events.SampleBatch`; use
    :func:`single_events` where each sample must come on its own). ``progress(fraction)`` is
    called as the file is read."""
    reader = dataflash_reader if recording.kind == "dataflash" else tlog_reader
    return reader.events(recording, progress=progress)


def single_events(recording: Recording) -> Iterator[Any]:
    """:func:`events` with every batch given event by event (for a live session's resume)."""
    for event in events(recording):
        if isinstance(event, ev.SampleBatch):
            yield from event.events()
        else:
            yield event

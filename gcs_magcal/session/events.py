"""What drives a calibration session: events from the link, the pilot and the upload.

The link side (live or replayed) turns MAVLink messages into :class:`SampleEvent`,
:class:`AttitudeEvent`, :class:`PositionEvent`, :class:`ParamEvent` and :class:`LinkLostEvent`;
the runner adds the results of the slow actions it performs (:class:`ParamsRead`,
:class:`ReviewDecision`, :class:`UploadFinished`, :class:`VerifyFinished`) and the pilot's
:class:`StopCollect`. Timestamps are the vehicle's (µs since boot), never the wall clock.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Connected:
    """The autopilot's heartbeat was heard."""

    autopilot: str
    target_system: int


@dataclass(frozen=True)
class ParamsRead:
    """The vehicle's parameters (every name the session may need).

    ``complete``: the vehicle's whole parameter list was received (``param_count`` known and
    every index 0 … count−1 seen). Only then may a calibration parameter that is missing be
    taken as absent from this firmware (its identity default), rather than unknown.
    """

    params: Mapping[str, float]
    complete: bool = False


@dataclass(frozen=True)
class SampleEvent:
    """One magnetometer reading decoded by ``gcs_magcal.firmware.MagDecoder`` (a ``Sample``)."""

    sample: Any  # Sample(time_us, instance, raw_ut, streamed_ut, calibration_known)


@dataclass(frozen=True)
class AttitudeEvent:
    time_us: int
    q_wxyz: NDArray[np.float64]  # body → NED, Hamilton


@dataclass(frozen=True)
class PositionEvent:
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class ParamEvent:
    """A PARAM_VALUE seen on the link (an echo, another GCS's write, a replayed change)."""

    name: str
    value: float


@dataclass(frozen=True)
class DeviceIdsEvent:
    """The vehicle said which sensor is which stream (PX4's MAG_CAL_REPORT): stream index → device id."""

    device_ids: Mapping[int, int]


@dataclass(frozen=True)
class FirmwareVersionEvent:
    """What the vehicle said of its firmware (AUTOPILOT_VERSION, or the version STATUSTEXT such
    as ``ArduCopter V4.1.1 BETA5 (66c674c1)``): a name and a version string, either may be empty."""

    name: str
    version: str


@dataclass(frozen=True)
class OnboardEvent:
    """Traffic of the autopilot's own calibrator, as seen on the link (live or replayed).

    ``kind``: ``"started"`` / ``"accepted"`` / ``"cancelled"`` (a command we or another GCS
    sent, or the firmware's own announcement), ``"progress"`` (ArduPilot MAG_CAL_PROGRESS;
    PX4 ``[cal] … progress <n>``), ``"report"`` (a real result: ArduPilot MAG_CAL_REPORT; PX4
    placeholder reports never become one), ``"status"`` (a PX4 ``[cal]`` STATUSTEXT line) and
    ``"failed"``. ``compass_id`` is the firmware's compass number (None: every compass / not
    said). ``data`` holds the fields of the message as plain Python values (µT for fields,
    firmware units otherwise, named in the key: ``offset_ut``, ``fitness_mg`` …).
    """

    time_us: int | None
    kind: str
    compass_id: int | None = None
    text: str = ""
    data: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class LinkLostEvent:
    reason: str = "no message from the vehicle"


@dataclass(frozen=True)
class StopCollect:
    """Stop collecting and fit what there is (the pilot pressed Enter, or the recording ended)."""

    reason: str


@dataclass(frozen=True)
class ReviewDecision:
    """The pilot's yes/no on the parameter plan (``--yes`` answers yes)."""

    upload: bool


@dataclass(frozen=True)
class UploadFinished:
    ok: bool
    message: str = ""
    details: Any = None  # the upload module's result


@dataclass(frozen=True)
class VerifyFinished:
    ok: bool
    message: str = ""
    details: Any = None
    hint: str | None = None  # what to do when it did not verify (restore the backup)


@dataclass(frozen=True)
class Failed:
    """Something the runner could not do (connect, read parameters, Ctrl-C …)."""

    reason: str
    hint: str | None = None
    exit_code: int | None = None


@dataclass(frozen=True)
class Transition:
    """A state change, as observers see it."""

    old: str
    new: str
    reason: str

"""What drives a calibration session: events from the link, the pilot and the upload.

The link side (live or replayed) turns MAVLink messages into :class:`SampleEvent`,
:class:`AttitudeEvent`, :class:`PositionEvent`, :class:`ParamEvent` and :class:`LinkLostEvent`;
the runner adds the results of the slow actions it performs (:class:`ParamsRead`,
:class:`ReviewDecision`, :class:`UploadFinished`, :class:`VerifyFinished`) and the pilot's
:class:`StopCollect`. Timestamps are the vehicle's (µs since boot), never the wall clock.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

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


@dataclass(frozen=True, eq=False)
class Sample:
    """One magnetometer reading: vehicle time, stream index, raw field in the fitting frame (µT),
    the field as streamed (µT), and whether the calibration in force at that moment was known.

    When ``calibration_known`` is False, ``raw_ut`` is just the streamed field and ``reason``
    says what was missing; such samples must not be mixed with un-applied ones.
    """

    time_us: int
    instance: int
    raw_ut: NDArray[np.float64]
    streamed_ut: NDArray[np.float64]
    calibration_known: bool
    reason: str | None = None


@dataclass(frozen=True)
class SampleEvent:
    """One magnetometer reading decoded by ``gcs_magcal.firmware.MagDecoder`` (a :class:`Sample`)."""

    sample: Any  # Sample(time_us, instance, raw_ut, streamed_ut, calibration_known)


@dataclass(frozen=True, eq=False)
class SampleBatch:
    """A stretch of a recording in bulk, in arrival order: the bulk form of consecutive
    :class:`SampleEvent`, :class:`AttitudeEvent` and :class:`PositionEvent` (replay speed).

    ``order`` holds one code per event in arrival order (0 sample, 1 attitude, 2 position).
    Samples (N): ``time_us``, ``instance``, ``raw_ut`` (N, 3), ``streamed_ut`` (N, 3), ``known``
    and ``reasons`` (None when every sample is known, else one str | None each), as in a
    ``Sample``. Attitudes (M): ``attitude_time_us``, ``attitude_q`` (M, 4, [w, x, y, z]).
    Positions (P): ``position`` (P, 3) latitude °, longitude °, altitude m. :meth:`events`
    gives the same events one by one, for consumers that take them singly.
    """

    order: NDArray[np.int8]
    time_us: NDArray[np.int64]
    instance: NDArray[np.int64]
    raw_ut: NDArray[np.float64]
    streamed_ut: NDArray[np.float64]
    known: NDArray[np.bool_]
    reasons: tuple[str | None, ...] | None
    attitude_time_us: NDArray[np.int64]
    attitude_q: NDArray[np.float64]
    position: NDArray[np.float64]

    SAMPLE: ClassVar[int] = 0
    ATTITUDE: ClassVar[int] = 1
    POSITION: ClassVar[int] = 2

    def __len__(self) -> int:
        return len(self.order)

    def events(self) -> Iterator[Any]:
        n = {self.SAMPLE: 0, self.ATTITUDE: 0, self.POSITION: 0}
        for code in self.order.tolist():
            k = n[code]
            n[code] = k + 1
            if code == self.SAMPLE:
                yield SampleEvent(Sample(int(self.time_us[k]), int(self.instance[k]), self.raw_ut[k],
                                         self.streamed_ut[k], bool(self.known[k]),
                                         None if self.reasons is None else self.reasons[k]))
            elif code == self.ATTITUDE:
                yield AttitudeEvent(int(self.attitude_time_us[k]), self.attitude_q[k])
            else:
                lat, lon, alt = self.position[k].tolist()
                yield PositionEvent(lat, lon, alt)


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
    """The pilot's yes/no on the parameter plan (``--yes`` answers yes); ``reason`` says why
    nothing is uploaded when the pilot chose otherwise (the onboard result, say)."""

    upload: bool
    reason: str = ""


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

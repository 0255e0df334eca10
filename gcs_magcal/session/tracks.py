"""What the session keeps per compass: its accepted samples and their times, the attitudes, and
the track that ties them to the compass's coverage, live fit and coach."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


class SampleStore:
    """Accepted raw samples (µT) in one growing (N, 3) array: 24 bytes a sample, so a long
    recording's samples stay small. Reads like a list of (3,) rows; ``np.asarray`` gives (N, 3).
    ``width=None`` stores scalars instead (an (N,) array: the samples' times, say)."""

    def __init__(self, width: int | None = 3, dtype: Any = float) -> None:
        self._shape = () if width is None else (width,)
        self._rows = np.empty((1024, *self._shape), dtype=dtype)
        self._n = 0

    def _reserve(self, extra: int) -> None:
        if self._n + extra > len(self._rows):
            grown = np.empty((max(2 * len(self._rows), self._n + extra), *self._shape), dtype=self._rows.dtype)
            grown[:self._n] = self._rows[:self._n]
            self._rows = grown

    def append(self, row: Any) -> None:
        self._reserve(1)
        self._rows[self._n] = row
        self._n += 1

    def extend(self, rows: Any) -> None:
        rows = np.asarray(rows, dtype=self._rows.dtype).reshape(-1, *self._shape)
        self._reserve(len(rows))
        self._rows[self._n:self._n + len(rows)] = rows
        self._n += len(rows)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, index: Any) -> Any:
        return self._rows[:self._n][index]

    def __iter__(self) -> Any:
        return iter(self._rows[:self._n])

    def __array__(self, dtype: Any = None, copy: Any = None) -> NDArray[Any]:
        return self._rows[:self._n].astype(dtype or self._rows.dtype, copy=True)


class AttitudeLog:
    """The session's attitudes (vehicle µs, q_wxyz body → NED) in growing arrays (40 bytes
    each; a 2-hour log has ~300 k). Iterates as ``(time_us, q)`` pairs; ``times_us`` and ``q``
    are the arrays the rotation check pairs with."""

    def __init__(self) -> None:
        self._times = SampleStore(None, np.int64)
        self._q = SampleStore(4)

    def append(self, time_us: int, q_wxyz: Any) -> None:
        self._times.append(time_us)
        self._q.append(q_wxyz)

    def extend(self, times_us: Any, q_wxyz: Any) -> None:
        self._times.extend(times_us)
        self._q.extend(q_wxyz)

    @property
    def times_us(self) -> NDArray[np.int64]:
        return self._times[:]

    @property
    def q(self) -> NDArray[np.float64]:
        return self._q[:]

    def __len__(self) -> int:
        return len(self._times)

    def __iter__(self) -> Any:
        return zip(self._times[:].tolist(), self._q[:], strict=True)


@dataclass
class CompassTrack:
    """One compass being calibrated."""

    instance: int
    device_id: int | None
    coverage: Any  # gcs_magcal.coach.coverage.CoverageMap
    raw: SampleStore = field(default_factory=lambda: SampleStore())  # every accepted raw sample
    first_time_us: int | None = None
    last_time_us: int | None = None
    last_fit_time_us: int | None = None
    fit: Any = None  # latest FitResult (live or final)
    fit_error: str | None = None
    coach: Any = None  # gcs_magcal.coach.tumble.Coach of this compass (None: not coached)
    advice: Any = None  # latest coach Advice
    rejected: Counter = field(default_factory=Counter)
    fit_basis: tuple | None = None  # what the last live fit knew (CalibrationSession._fit_basis)
    fit_lit_high: int = 0  # the most sections lit at a live fit so far
    section_cache: tuple | None = None  # (section of each accepted sample binned so far, the estimate used)
    fit_samples_ut: NDArray[np.float64] | None = None  # what ``fit`` was fitted on (None: coverage.kept_ut)
    times_us: SampleStore = field(default_factory=lambda: SampleStore(None, np.int64))  # vehicle time (µs) of
    #                                           each accepted sample (pairs the attitude)
    frame_rotation: NDArray[np.float64] | None = None  # sensor → the frame ``raw`` is in (the mount in force)
    silent: bool = False  # listed by the parameters, but no reading arrived (see SessionConfig)
    label: str = ""  # "compass 1 (CAL_MAG1, id 197644)", for what is said about it

    @property
    def n_samples(self) -> int:
        return len(self.raw)

    @property
    def n_readings(self) -> int:
        """Every reading of this compass that reached the session, accepted or not."""
        return len(self.raw) + sum(self.rejected.values())

    @property
    def done(self) -> bool:
        return bool(self.advice is not None and self.advice.done)

    def rate_hz(self) -> float:
        if self.first_time_us is None or self.last_time_us is None or self.last_time_us <= self.first_time_us:
            return 0.0
        return (len(self.raw) - 1) / ((self.last_time_us - self.first_time_us) * 1e-6)

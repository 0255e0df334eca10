"""The snapshot the session hands to the views: immutable, cheap, everything a screen needs.

Views draw only the latest snapshot, so a slow screen never holds up the sample stream.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage import NUM_DISPLAY_CELLS, NUM_SECTIONS, CoverageMap
from gcs_magcal.coach.tumble import Advice
from gcs_magcal.fit import FitResult


@dataclass(frozen=True)
class CompassStatus:
    """One compass: coverage, fit quality, stream health."""

    instance: int
    device_id: int | None = None
    label: str = ""
    mask: tuple[bool, ...] = (False,) * NUM_SECTIONS
    display_mask: tuple[bool, ...] = (False,) * NUM_DISPLAY_CELLS
    fraction: float = 0.0
    progress: float = 0.0
    samples: int = 0
    kept: int = 0
    rate_hz: float = 0.0
    residual_ut: float | None = None
    heading_error_deg: float | None = None
    field_ut: float | None = None
    done: bool = False
    warnings: tuple[str, ...] = ()
    target_direction: tuple[float, float, float] | None = None
    silent: bool = False  # listed by the parameters, but no reading came: left out of the session
    kept_ut: NDArray[np.float64] | None = field(default=None, repr=False, compare=False)  # the kept cloud, µT
    calibration: Calibration | None = field(default=None, repr=False, compare=False)  # what the coverage is judged with
    fit: FitResult | None = field(default=None, repr=False, compare=False)
    onboard_mask: tuple[bool, ...] | None = None  # --onboard, ArduPilot: the autopilot's own coverage
    own_mask: tuple[bool, ...] | None = None  # ours, where ``mask`` shows the autopilot's instead

    @property
    def sections_lit(self) -> int:
        return sum(self.mask)


@dataclass(frozen=True)
class CompassResult:
    """One compass's verdict once the gate has judged it (the report's ``accepted`` / ``reasons``)."""

    instance: int
    accepted: bool
    reasons: tuple[str, ...] = ()
    heading_error_deg: float | None = None


@dataclass(frozen=True)
class LiveStatus:
    """The whole screen: session state, every compass, the advice to show, the attitude."""

    state: str
    compasses: tuple[CompassStatus, ...] = ()
    advice: Advice | None = None
    attitude_q: tuple[float, float, float, float] | None = None
    elapsed_s: float = 0.0
    autopilot: str = ""
    message: str = ""
    results: tuple[CompassResult, ...] = ()  # per compass, once fitted and gated
    verified: bool | None = None  # after the write: whether the corrected field verified

    @property
    def instruction(self) -> str:
        """The one instruction a screen shows: while collecting the coach's (else the status line
        or the state); after it, what the person holding the vehicle does now."""
        after = _AFTER_COLLECTION.get(self.state)
        if after is not None:
            return after[self.verified is True] if isinstance(after, tuple) else after
        if self.advice is not None:
            return self.advice.instruction
        return self.message or self.state.upper()


#: the instruction once collection is over, per session state (done: (not verified, verified))
_AFTER_COLLECTION: dict[str, str | tuple[str, str]] = {
    "fit": "Hold still: fitting",
    "review": "Put the vehicle down: the result is on the laptop",
    "upload": "Writing the calibration: keep the vehicle powered",
    "verify": "Hold the vehicle still: verifying",
    "done": ("Done: nothing more to do", "Verified: the calibration is done"),
    "failed": "Stopped: see the laptop",
}


def compass_status(
    instance: int,
    coverage: CoverageMap,
    fit_result: FitResult | None = None,
    advice: Advice | None = None,
    *,
    device_id: int | None = None,
    label: str = "",
    rate_hz: float = 0.0,
    field_ut: float | None = None,
    silent: bool = False,
) -> CompassStatus:
    """Build a :class:`CompassStatus` from the live objects of one compass."""
    heading = None if fit_result is None else fit_result.heading_error_deg
    target = None
    if advice is not None and advice.target_direction is not None:
        target = tuple(float(v) for v in advice.target_direction)
    return CompassStatus(
        instance=instance,
        device_id=device_id,
        label=label,
        mask=tuple(bool(m) for m in coverage.mask),
        display_mask=tuple(bool(m) for m in coverage.display_mask),
        fraction=coverage.fraction,
        progress=advice.progress if advice is not None else 0.0,
        samples=coverage.n_seen,
        kept=coverage.n_kept,
        rate_hz=float(rate_hz),
        residual_ut=None if fit_result is None else float(fit_result.residual_rms),
        heading_error_deg=None if heading is None else float(heading),
        field_ut=None if field_ut is None or not np.isfinite(field_ut) else float(field_ut),
        done=bool(advice.done) if advice is not None else False,
        warnings=tuple(advice.warnings) if advice is not None else (),
        target_direction=target,
        silent=bool(silent),
        kept_ut=coverage.kept_ut,
        calibration=coverage.calibration,
        fit=fit_result,
    )


def compass_result(outcome: Any) -> CompassResult:
    """A :class:`CompassResult` from the session's outcome of one compass (report.CompassOutcome)."""
    fit = outcome.fit
    heading = None if fit is None else getattr(fit, "heading_error_deg", None)
    return CompassResult(instance=int(outcome.instance), accepted=bool(outcome.accepted),
                         reasons=tuple(str(r) for r in outcome.reasons),
                         heading_error_deg=None if heading is None or not np.isfinite(heading) else float(heading))

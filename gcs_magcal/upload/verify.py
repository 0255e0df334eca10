"""After the write: is the new calibration really in force, and does it make |B| steady?

Two checks:

* **read-back** — done by the writer (every parameter re-read by name);
* **field** — stream the magnetometers again for a few seconds of *vehicle* time and look at the
  corrected magnitude: its median must be within ``tolerance`` of the expected strength and its
  spread (RMS of |B|/median − 1) below ``steadiness``. On ArduPilot the stream is already
  corrected by the parameters just written (ardupilot.md §9: a change shows on the next sample),
  so it is used as is. PX4's SCALED_IMU* is raw, so the firmware's own correction
  (``Firmware.correct`` with the new parameters) is applied here; HIGHRES_IMU must not be used
  (it subtracts the EKF's wandering bias, px4-gcs-peers.md §8).

A still vehicle only tests one direction; the angular spread of the samples is reported so a
pilot can tell a "steady because it did not move" from a "steady while rotating".
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class FieldCheck:
    """The field check of one compass after an upload."""

    stream_index: int
    samples: int
    median_ut: float
    spread: float  # RMS of |B|/median − 1
    expected_ut: float
    direction_spread_deg: float  # largest angle between a sample direction and their mean
    ok: bool
    message: str

    def to_dict(self) -> dict[str, Any]:
        return {"stream_index": self.stream_index, "samples": self.samples, "median_ut": self.median_ut,
                "spread": self.spread, "expected_ut": self.expected_ut,
                "direction_spread_deg": self.direction_spread_deg, "verified": self.ok, "message": self.message}


def judge_field(stream_index: int, corrected_ut: np.ndarray, expected_ut: float, *, tolerance: float = 0.05,
                steadiness: float = 0.03, min_samples: int = 10) -> FieldCheck:
    """Pure verdict on corrected readings (N, 3) µT of one compass."""
    field = np.asarray(corrected_ut, dtype=float).reshape(-1, 3)
    n = len(field)
    if n < min_samples:
        return FieldCheck(stream_index, n, float("nan"), float("nan"), expected_ut, 0.0, False,
                          f"compass {stream_index}: only {n} readings arrived after the upload "
                          f"({min_samples} needed), so the new calibration could not be checked")
    magnitude = np.linalg.norm(field, axis=1)
    median = float(np.median(magnitude))
    spread = float(np.sqrt(np.mean((magnitude / median - 1.0) ** 2)))
    mean_dir = field.sum(axis=0)
    mean_dir /= np.linalg.norm(mean_dir) or 1.0
    cosines = np.clip((field / magnitude[:, None]) @ mean_dir, -1.0, 1.0)
    direction_spread = float(np.degrees(np.arccos(cosines.min())))
    off = median / expected_ut - 1.0
    problems = []
    if abs(off) > tolerance:
        problems.append(f"the corrected field is {median:.1f} µT, {abs(off):.0%} "
                        f"{'above' if off > 0 else 'below'} the expected {expected_ut:.1f} µT")
    if spread > steadiness:
        problems.append(f"its strength varies by {spread:.1%} (at most {steadiness:.0%} expected)")
    if problems:
        return FieldCheck(stream_index, n, median, spread, expected_ut, direction_spread, False,
                          f"compass {stream_index}: NOT verified — " + "; ".join(problems)
                          + ". Something magnetic may be near the vehicle; if it persists, restore the backup")
    return FieldCheck(stream_index, n, median, spread, expected_ut, direction_spread, True,
                      f"compass {stream_index}: verified, {median:.1f} µT (expected {expected_ut:.1f}), "
                      f"steady within {spread:.1%}")


#: below this angular spread of the readings, a field check has seen only one direction
STILL_SPREAD_DEG = 20.0


def still_note(checks: list[FieldCheck]) -> str | None:
    """Said once after the field checks when the vehicle hardly moved while they ran: a steady
    field seen from one direction does not prove the calibration for the others."""
    still = [c.stream_index for c in checks  # (NaN median: too few readings to judge at all)
             if np.isfinite(c.median_ut) and c.direction_spread_deg <= STILL_SPREAD_DEG]
    if not still:
        return None
    which = "the vehicle" if len(still) == len(checks) else "compass " + ", ".join(map(str, still))
    return f"{which} hardly moved during the check, so only one direction was tested"


def corrected_field(firmware: Any, sample: Any, params: Mapping[str, float], motor: Any = None) -> np.ndarray:
    """The field after the firmware's correction with ``params``, for one :class:`Sample`;
    ``motor`` (a MotorState) is the current / throttle PX4's power compensation adds."""
    if firmware.profile.data.get("streamed") == "corrected":
        return np.asarray(sample.streamed_ut, dtype=float)
    return np.asarray(firmware.correct(sample.raw_ut, params, sample.instance, motor=motor), dtype=float).reshape(3)


def expected_after(firmware: Any, params: Mapping[str, float], outcomes: Any, *, tolerance: float = 0.05,
                   steadiness: float = 0.03) -> tuple[dict[int, float], dict[int, tuple[float, float]]]:
    """Per accepted compass, what the check should see once ``params`` are in force: the median
    |B| (µT) and the (tolerance, steadiness) bounds, from the calibration the firmware will hold
    applied to the fit's own samples. Where the firmware holds the whole fit that is the fit's H
    and the default bounds; where it holds less (offsets only: no DIA/ODI/SCALE, so |B| is the
    fitted radius and the soft iron it cannot hold remains as spread s) the check expects that
    radius, within max(tolerance, 2.5 s) — a few seconds see only some directions of the
    ellipsoid — and a spread of at most max(steadiness, 1.5 s)."""
    expected: dict[int, float] = {}
    bounds: dict[int, tuple[float, float]] = {}
    for o in outcomes:
        if not o.accepted or o.fit is None:
            continue
        magnitude = np.linalg.norm(firmware.current_calibration(params, o.instance).correct(o.raw_ut), axis=1)
        median = float(np.median(magnitude))
        left = float(np.sqrt(np.mean((magnitude / median - 1.0) ** 2)))
        expected[o.instance] = median
        bounds[o.instance] = (max(tolerance, 2.5 * left), max(steadiness, 1.5 * left))
    return expected, bounds


def verify_field(link: Any, params: Mapping[str, float], expected_ut: Mapping[int, float], *,
                 duration_s: float = 3.0, rate_hz: float = 50.0, timeout_s: float = 15.0,
                 tolerance: float = 0.05, steadiness: float = 0.03,
                 bounds: Mapping[int, tuple[float, float]] | None = None) -> list[FieldCheck]:
    """Stream every compass in ``expected_ut`` (stream index → µT) for ``duration_s`` of vehicle
    time (bounded by ``timeout_s`` of wall time) and judge the corrected field of each.

    ``params`` are the vehicle's parameters after the upload (they un-apply ArduPilot's stream
    and give PX4's correction, with ``link.firmware`` bound to the sensors as for the plan).
    """
    from gcs_magcal.errors import LinkError
    from gcs_magcal.firmware import MagDecoder
    from gcs_magcal.firmware.base import CalibrationUnknownError
    from gcs_magcal.link.samples import stream_samples

    firmware = link.firmware
    fields: dict[int, list[np.ndarray]] = {i: [] for i in expected_ut}
    first_us: dict[int, int] = {}
    last_us: dict[int, int] = {}
    wall_end = time.monotonic() + timeout_s
    span_us = int(duration_s * 1e6)
    try:
        decoder = MagDecoder(firmware, dict(params))  # follows the current, for a motor compensation
        with stream_samples(link, decoder, rate_hz=rate_hz, idle_timeout_s=min(5.0, timeout_s)) as samples:
            for sample in samples:
                try:
                    field = corrected_field(firmware, sample, params, decoder.motor) \
                        if sample.instance in fields and sample.calibration_known else None
                except CalibrationUnknownError:  # the current is not known yet (before its first SYS_STATUS)
                    field = None
                if field is not None:
                    first_us.setdefault(sample.instance, sample.time_us)
                    last_us[sample.instance] = sample.time_us
                    fields[sample.instance].append(field)
                done = all(last_us.get(i, 0) - first_us.get(i, 0) >= span_us for i in fields)
                if done or time.monotonic() > wall_end:
                    break
    except LinkError:
        pass  # judged below on what arrived: too few readings is reported as "not verified"
    bounds = bounds or {}
    return [judge_field(i, np.array(fields[i]).reshape(-1, 3), float(expected_ut[i]),
                        tolerance=bounds.get(i, (tolerance, steadiness))[0],
                        steadiness=bounds.get(i, (tolerance, steadiness))[1]) for i in sorted(fields)]


def notices(plan: Any, firmware: Any) -> list[str]:
    """What the pilot must know after an upload (reboots, arming blocks, PX4's own later edits)."""
    if firmware.name == "ardupilot":
        return ["ArduPilot uses the new values at once, no reboot needed. But after any onboard "
                "compass calibration since power-on (even a cancelled one) it refuses to arm with "
                "'Compass calibrated requires reboot' until you reboot it."]
    if firmware.name == "px4":
        later = [note for note in plan.notes if "after a reboot" in note]
        applied = "PX4 applies CAL_MAG changes at once while disarmed; no reboot is needed"
        if later:
            applied += " — except these small changes, which PX4 applies only after a reboot: " + "; ".join(later)
        return [applied, "PX4 adjusts the offsets itself after flights (in-flight learning, SENS_MAG_AUTOCAL), so "
                         "they will drift a little from the uploaded values; that is normal."]
    return []

"""Heavy mode (``--heavy``: a vehicle turned by yaw and a limited tilt only): the
gravity-referenced fit where the attitude and position allow it, and the note of what the samples
determined and what the calibration in force keeps. ``session`` is the
:class:`~gcs_magcal.session.machine.CalibrationSession` these rules serve."""

from __future__ import annotations

from typing import Any

import numpy as np


def aided_fit(session: Any, track: Any, model: str, jackknife: bool = False) -> Any:
    """Heavy mode's gravity-referenced fit on every sample with a fresh attitude (the rotation
    check's pairing), or None: no attitude or position, or a fit unsure of some parameter.
    ``jackknife``: its σ checked by refits leaving out a tenth each (the final fit only)."""
    from gcs_magcal.attitude import q_to_matrices
    from gcs_magcal.checks.rotation import pair_attitudes
    from gcs_magcal.fit import FitError
    from gcs_magcal.fit.aided import JACKKNIFE_BLOCKS, fit_aided
    from gcs_magcal.fit.select import REL_STD_MAX
    from gcs_magcal.session.flight import body_to_fit_frame

    if session.field_ned_ut is None or len(session.attitude_log) < 2 or not track.raw:
        return None
    q, fresh = pair_attitudes(track.times_us[:], session.attitude_log.times_us, session.attitude_log.q)
    if fresh.sum() < session.config.min_fit_samples:
        return None
    raw = np.asarray(track.raw, dtype=float).reshape(-1, 3)
    to_frame = body_to_fit_frame(session.firmware, session.params, track.instance, session.mounts)
    down = q_to_matrices(q[fresh])[:, 2, :] @ to_frame.T  # Rᵀ e_down, in the samples' frame
    try:
        result = fit_aided(raw[fresh], down, session.field_ned_ut, model=model,
                           jackknife_blocks=JACKKNIFE_BLOCKS if jackknife else 0)
    except FitError:
        return None
    return result if result.worst_relative_std <= REL_STD_MAX else None


def kept_note(result: Any) -> str:
    """Heavy mode: which parameters the samples determined and which the current calibration keeps."""
    kept = tuple(getattr(result, "kept_parameters", ()))
    held = " with the field strength held at IGRF's" if getattr(result, "radius_held", False) else ""
    if not kept:
        return f"yaw-and-tilt: the samples determined every parameter (model {result.model}{held}); nothing kept"
    return (f"yaw-and-tilt: the samples determined model {result.model}{held}; kept from the current "
            f"calibration: {', '.join(kept)}")

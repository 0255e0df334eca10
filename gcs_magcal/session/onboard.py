"""The onboard mode's rules (``calibrate --onboard``): while the autopilot's own calibrator runs,
when collection ends, and whether that run failed. The live driver that starts, follows and
accepts the run is :mod:`gcs_magcal.session.onboard_driver`. ``session`` is the
:class:`~gcs_magcal.session.machine.CalibrationSession` these rules serve."""

from __future__ import annotations

from typing import Any


def end_of_collection(session: Any) -> str | None:
    """After an onboard event while collecting: why collection ends now, or None.

    Collection ends when the autopilot's calibrator ends with a result, whatever our coach says:
    our fit is made of what was collected, and the reason states our coverage (PX4's six sides
    light only about 51 of 80 sections). When it ends with no result (failed, refused) before
    our coach is satisfied, collection goes on under our own coach, so a failed onboard run
    still ends with our result (issue 13)."""
    log = session.onboard
    if not session.config.onboard or log.state is None or pending(session):
        return None
    speaking = [t for _, t in sorted(session.tracks.items()) if not t.silent]
    covered = bool(speaking) and all(t.done for t in speaking)
    if not covered and session.coach_factory is not None and failed(session):
        return None  # the session ends collection once our coach says every compass is covered
    ours = "every compass is covered" if covered else "our coverage: " + \
        ", ".join(f"compass {t.instance} {t.coverage.n_lit}/80 sections" for t in speaking)
    outcome = log.state if log.state != "started" else ", ".join(
        sorted({r.status.replace("_", " ") for r in log.results.values()}))
    return f"the onboard calibrator has finished ({outcome}); {ours}"


def failed(session: Any) -> bool:
    """The autopilot's run ended with no result: PX4 or ArduPilot said failed or refused the
    start, or every ArduPilot report is a failure (a cancel is the pilot's, not a failure)."""
    log = session.onboard
    if log.state in ("failed", "refused"):
        return True
    return log.state == "started" and bool(log.results) and not any(r.succeeded for r in log.results.values())


def pending(session: Any) -> bool:
    """The autopilot's own calibrator is still running for a selected compass."""
    speaking = [i for i, t in session.tracks.items() if not t.silent]
    return session.config.onboard and not session.onboard.finished(session.firmware.name, speaking)

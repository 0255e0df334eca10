"""Offline calibration: a recording → the session's own acceptance, coverage, fit and gate.

The recording (a tlog from any ground station, or an ArduPilot DataFlash log) is read by
:mod:`gcs_magcal.logs.recording` (first pass, then its events in order, each sample
un-applied with the calibration in force at its own time) and fed to a
:class:`~gcs_magcal.session.machine.CalibrationSession`, exactly as a live session is fed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from gcs_magcal import events as ev
from gcs_magcal.errors import InputError
from gcs_magcal.logs.recording import Recording, detect_kind, events, scan
from gcs_magcal.session.machine import CalibrationSession, SessionConfig, State

__all__ = ["Recording", "detect_kind", "replay", "scan"]


def replay(path: str | Path, *, config: SessionConfig | None = None,
           progress: Callable[[float], None] | None = None,
           params_file: str | Path | None = None,
           final_judge: Callable[[CalibrationSession, Recording], None] | None = None,
           recording: Recording | None = None,
           ) -> tuple[CalibrationSession, Recording]:
    """Calibrate from a recording: returns the session (in REVIEW, or FAILED) and what was read.

    ``config.compasses`` selects compasses (default: every one that appears in the recording);
    ``progress(fraction)`` is called as the file is read; ``params_file``: the parameters in
    force from the start (``--params FILE``, see :mod:`gcs_magcal.logs.recording`);
    ``final_judge(session, recording)`` replaces the session's final fit and judgement
    (``replay --flight``: :func:`gcs_magcal.session.flight.calibrate_flight`);
    ``recording``: the first pass's result when the caller already has it (``scan(path)``: the
    fleet analysis reads the vehicle state from it before choosing the judgement), not read again.
    """
    if recording is None:
        recording = scan(path, params_file=params_file)
    config = config or SessionConfig()
    if config.compasses is None:
        # every compass seen, and every one the parameters list: one that never streams is
        # reported silent (the session's rule), never silently dropped
        listed = {slot.stream_index for slot in recording.decoder_firmware().compass_slots(recording.params)
                  if slot.present}
        wanted = frozenset(recording.instances | listed)
    else:
        wanted = config.compasses
        missing = sorted(set(wanted) - recording.instances)
        if missing:
            raise InputError(f"{recording.path} has no readings of compass {', '.join(map(str, missing))} "
                             f"(it has {', '.join(map(str, sorted(recording.instances)))})",
                             hint="choose one of those with --compass, or --compass all")
    config = dataclasses.replace(config, compasses=frozenset(wanted), live_fit=False, compasses_seen=True)
    session = CalibrationSession(recording.firmware, config=config)
    if final_judge is not None:
        session.final_judge = lambda s: final_judge(s, recording)
    session.handle(ev.Connected(recording.autopilot, 0))
    # the final parameters, so the compass slots open as after a live parameter download
    session.handle(ev.ParamsRead(dict(recording.params), complete=recording.params_complete))
    for event in events(recording, progress=progress):
        session.handle(event)
        if session.ended or session.state is not State.COLLECT:
            break
    if session.state is State.COLLECT:
        _refuse_without_parameters(session, recording)
        session.handle(ev.StopCollect("end of the recording"))
    return session, recording


def _refuse_without_parameters(session: CalibrationSession, recording: Recording) -> None:
    """A recording without the vehicle's parameter list and no ``--params``: nothing un-applies.

    QGroundControl keeps the parameters in a cache and often records no download, so a tlog
    can hold every reading and not the calibration they were corrected with (only the values
    changed during the session, if any). Said as such, with the fix, rather than as a missing
    COMPASS_* value.
    """
    if recording.params_complete or recording.params_file is not None:
        return
    tracks = [t for t in session.tracks.values() if t.n_readings]
    refused = sum(t.rejected.get("calibration in force unknown", 0) for t in tracks)
    if tracks and refused and not any(t.n_samples for t in tracks):
        has = (f"only {recording.params_in_log} parameter{'s' if recording.params_in_log != 1 else ''} and no "
               "download of the vehicle's list" if recording.params_in_log else "no parameter download")
        raise InputError(
            f"{recording.path} holds {has}, so the calibration in force while it was recorded is unknown and "
            f"none of its {refused} readings can be un-applied (QGroundControl keeps the parameters in a cache "
            f"and often records none)",
            hint="give the vehicle's parameters with --params FILE: a .param (Mission Planner, MAVProxy) or "
                 ".params (QGroundControl) file saved from this vehicle with the calibration then in force")

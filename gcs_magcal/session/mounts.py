"""The mount each compass is in, through a session: follow COMPASS_ORIENTn / CAL_MAGn_ROT as they
change, check the mount against the attitude once the fits are made (checks.rotation), and turn
that check into the calibration to write in the frame the firmware applies it. ``session`` is the
:class:`~gcs_magcal.session.machine.CalibrationSession` these rules serve."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.session.tracks import SampleStore


def follow_mounts(session: Any) -> None:
    """Keep every track's samples in the frame of the mount in force: an onboard calibrator
    (COMPASS_AUTO_ROT) or another GCS may change COMPASS_ORIENTn mid-session, and ArduPilot's
    samples after it are in the new body frame. The kept ones are moved there too,
    raw' = R_new R_old⁻¹ raw (rotation_check.reexpress's P), and the coverage rebuilt."""
    from gcs_magcal.checks.rotation import mount_in_force
    from gcs_magcal.coach.coverage import CoverageMap

    for index, track in session.tracks.items():
        frame = mount_in_force(session.firmware, session.params, index, session.mounts).frame_rotation
        if track.frame_rotation is not None and not np.allclose(frame, track.frame_rotation) and track.raw:
            p = frame @ np.linalg.inv(track.frame_rotation)
            moved = SampleStore()
            moved.extend(np.asarray(track.raw) @ p.T)
            track.raw = moved
            track.coverage = CoverageMap()
            for r in track.raw:
                track.coverage.add(r)
            track.fit = None
            track.section_cache = None
        track.frame_rotation = frame


def check_rotations(session: Any) -> None:
    """Check every fitted compass's mount rotation against the attitude (rotation_check).

    Each accepted sample is corrected with the final fit and paired with the attitude at its
    vehicle time (interpolated, at most 100 ms away, after the streams' skew is taken out:
    rotation_check.check_rotation_timed; the others are counted as stale)."""
    from gcs_magcal.checks.rotation import check_rotation_timed, check_with_reference, mount_in_force, not_checked
    from gcs_magcal.firmware.rotations import lookup

    session.rotation_checks = {}
    log = session.attitude_log
    log_times, log_q = log.times_us.astype(float), log.q  # once: a long log has ~300 k
    if np.any(log_times[1:] < log_times[:-1]):  # in time order once, not once per compass
        order = np.argsort(log_times, kind="stable")
        log_times, log_q = log_times[order], log_q[order]
    prepared: dict[int, tuple[Any, NDArray[np.float64], NDArray[np.float64]]] = {}
    pairings: dict = {}  # the lag search's, shared: compasses sampled at the same instants pair once
    for index, result in session.fits.items():
        track = session.tracks[index]
        mount = mount_in_force(session.firmware, session.params, index, session.mounts)
        if session.field_ned_ut is None:
            session.rotation_checks[index] = not_checked(mount.rotation, "the vehicle's position is not known, so "
                                                      "the field direction to compare with is not either")
            continue
        if not log:
            session.rotation_checks[index] = not_checked(mount.rotation, "the session has no attitude")
            continue
        # bounded work on a long session: a few thousand samples spread evenly over it decide
        # as well as all (a wrong mount is wrong on every sample; the scores are RMS and MAD)
        keep = slice(None, None, max(1, len(track.times_us) // 3000))
        times = track.times_us[keep].astype(float)
        in_force = mount.rotation if mount.rotation is not None else lookup(session.firmware.name, 0)
        corrected = result.calibration.correct(track.raw[keep])
        prepared[index] = (mount, times, corrected)
        session.rotation_checks[index] = check_rotation_timed(
            times, corrected, log_times, log_q, session.field_ned_ut,
            firmware=session.firmware.name, in_force=in_force, frame_rotation=mount.frame_rotation,
            field_strength_ut=result.calibration.field_strength, pairings=pairings)
    # an external compass the inclination cannot settle (a yawed-only vehicle): an internal
    # compass the attitude does not contradict gives the heading (its rotation is the board's)
    references = [i for i, (m, _, _) in prepared.items() if m.external is False and m.rotation is not None
                  and m.rotation.matrix is not None and session.rotation_checks[i].checked
                  and not session.rotation_checks[i].contradicts_in_force]
    for index, (mount, times, corrected) in prepared.items():
        check = session.rotation_checks[index]
        others = [i for i in references if i != index]
        if not (mount.external and check.status == "ambiguous" and others):
            continue
        ref = others[0]
        ref_mount, ref_times, ref_corrected = prepared[ref]
        ref_body = ref_corrected @ (ref_mount.rotation.matrix @ np.linalg.inv(ref_mount.frame_rotation)).T
        session.rotation_checks[index] = check_with_reference(
            times, corrected, log_times, log_q, session.field_ned_ut,
            lag_us=check.attitude_lag_ms * 1000.0, reference_time_us=ref_times, reference_body_ut=ref_body,
            reference_lag_us=session.rotation_checks[ref].attitude_lag_ms * 1000.0,
            reference_name=session.tracks[ref].label or f"compass {ref}", firmware=session.firmware.name,
            in_force=check.in_force, frame_rotation=mount.frame_rotation,
            field_strength_ut=session.fits[index].calibration.field_strength)


def apply_rotation_check(session: Any, index: int, outcome: Any,
                         calibration: Calibration) -> tuple[Calibration, dict[int, tuple[str, int]]]:
    """Gate the mount rotation (gate.judge_rotation) and return the calibration to write, in the
    frame the firmware applies it, with the rotation change to write (if any)."""
    from gcs_magcal.checks.gate import judge_rotation
    from gcs_magcal.checks.rotation import mount_in_force, reexpress
    from gcs_magcal.firmware.rotations import same_rotation

    check = session.rotation_checks.get(index)
    outcome.rotation = check
    if check is None:
        return calibration, {}
    mount = mount_in_force(session.firmware, session.params, index, session.mounts)
    if check.checked and mount.rotation is not None and not same_rotation(mount.rotation, check.in_force):
        # replay --upload to a vehicle told another mount than the recording's: the fit's
        # frame is not the one this vehicle applies
        outcome.accepted = False
        outcome.reasons.append(f"this vehicle's compass {index} has rotation {mount.rotation.describe()}, the "
                               f"recording's had {check.in_force.describe()}: the calibration is for another "
                               f"mounting")
        return calibration, {}
    verdict = judge_rotation(check, mount, force=session.config.force)
    outcome.reasons += list(verdict.reasons)
    outcome.warnings += list(verdict.warnings)
    outcome.accepted = outcome.accepted and not verdict.reasons
    if verdict.target is None:
        return calibration, {}
    outcome.rotation_target = verdict.target
    if session.firmware.name == "ardupilot":  # OFS/DIA/ODI are in the body frame after ORIENT
        calibration = reexpress(calibration, mount.frame_rotation, verdict.target.matrix)
    outcome.rotation_calibration = calibration
    return calibration, {index: (mount.param, verdict.target.value)}

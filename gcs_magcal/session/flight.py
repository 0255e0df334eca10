"""Calibrating from a flight log (``replay --flight``): the gravity-referenced fit per compass.

The session reads the recording as every replay does (each sample un-applied with the
calibration in force at its time, the attitude and the position, H7's per-sample pairing:
``CompassTrack.times_us`` and ``CalibrationSession.attitude_log``). A flight fit needs three
things more, in vehicle time: the motor input (battery current, or throttle), the height above
the take-off point and the GPS fix. :func:`read_vehicle_state` reads them in one light pass
(SYS_STATUS / BATTERY_STATUS / VFR_HUD / GLOBAL_POSITION_INT / GPS_RAW_INT / HEARTBEAT of a
tlog, decoded in bulk; BAT / CTUN / POS / GPS of a DataFlash log; never SIMSTATE or SIM). A
tlog message without a boot time gets one from the receive times of those that have one.

:func:`fit_flight` then pairs each sample with roll, pitch (never the yaw), the motor input and
the filters of :func:`gcs_magcal.fit.aided.flight_mask`, drops the stream's repeats, and fits
``fit_aided`` with the motor input's delay found from the data (:mod:`gcs_magcal.fit.pairing`).
:func:`judge_flight` runs the gate on the samples with the motor term removed and makes the
plan, motor compensation included (:func:`gcs_magcal.upload.plan.motor_changes`).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.fit.pairing import Series

#: ArduPilot's compass value is the mean of the driver's readings since the previous read
#: (10 Hz): it describes the field about half an interval before it is logged
_AVERAGING_DELAY_S = {"ardupilot": 0.05}


def averages_readings(firmware_name: str) -> bool:
    """Whether the firmware's compass value is the mean of the readings over its read interval
    (then a turning vehicle's values are shorter: :mod:`gcs_magcal.fit.averaging`)."""
    return firmware_name in _AVERAGING_DELAY_S


#: a log is a flight when the vehicle climbed at least this much above its start
FLIGHT_CLIMB_M = 3.0
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_MAV_TYPE_GCS = 6
#: fewer usable samples than this: not a flight the fit can use
_MIN_FLIGHT_SAMPLES = 50


@dataclass
class VehicleState:
    """What the vehicle said besides its compasses, as time series in vehicle time (s)."""

    current_a: Series | None = None
    throttle: Series | None = None  # 0..1
    height_m: Series | None = None  # above the take-off point
    gps_ok: Series | None = None  # 1 = 3D fix or better
    armed: Series | None = None
    body_rate: Series | None = None  # gyros, body frame (p, q, r) rad/s: the heading change

    @property
    def climbed_m(self) -> float:
        if self.height_m is None or not len(self.height_m.values):
            return 0.0
        return float(np.max(self.height_m.values) - np.min(self.height_m.values))

    @property
    def is_flight(self) -> bool:
        """Climbed :data:`FLIGHT_CLIMB_M` *while* powered (armed, or drawing current): a flight.

        Not a calibration dance, not a still vehicle whose height estimate wanders (PX4 SITL at
        rest, disarmed: 0.9 m), not one armed on the bench and carried up the stairs disarmed.
        Each height sample takes the arming and current last logged before it."""
        h = self.height_m
        if h is None or not len(h.values):
            return False
        powered = np.zeros(len(h.time_s), bool)
        for series, above in ((self.armed, 0.5), (self.current_a, 1.0)):
            if series is not None and len(series.values):
                last = np.clip(np.searchsorted(series.time_s, h.time_s, side="right") - 1, 0, None)
                powered |= series.values[last] > above
        climb = h.values[powered]
        return bool(len(climb)) and float(climb.max() - climb.min()) >= FLIGHT_CLIMB_M


def read_vehicle_state(recording: Any) -> VehicleState:
    """One pass over the recording for the motor input, height, GPS fix and arming (see module)."""
    if recording.kind == "dataflash":
        return _dataflash_state(recording.path)
    return _tlog_state(recording, int(getattr(recording, "target_system", 0) or 0))


def _series(rows: list[tuple[float, float]]) -> Series | None:
    if not rows:
        return None
    a = np.asarray(rows, dtype=float)
    return Series.of(a[:, 0], a[:, 1])


def _tlog_state(recording: Any, target_system: int) -> VehicleState:
    """The tlog's state messages in bulk (``tlog_reader.bulk_messages``: nothing else is decoded,
    over the first pass's walk of the file)."""
    from gcs_magcal.logs.tlog import bulk_messages

    types = ("ATTITUDE", "SYS_STATUS", "BATTERY_STATUS", "VFR_HUD", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
             "HEARTBEAT")
    messages = bulk_messages(recording, types)
    cols: dict[str, dict[str, NDArray[Any]]] = {}
    for name in types:
        c = messages.get(name) or {}
        if not c or not len(c.get("t_us", ())):
            cols[name] = {}
            continue
        own = c["sysid"] != 255
        if target_system:
            own &= c["sysid"] == target_system
        if name == "HEARTBEAT":
            own &= c["type"] != _MAV_TYPE_GCS
        cols[name] = {k: v[own] for k, v in c.items()}
    # receive time → boot time, from the messages that carry both
    clock = [(c["t_us"] * 1e-6, c["time_boot_ms"] * 1e-3) for c in (cols["ATTITUDE"], cols["GLOBAL_POSITION_INT"])
             if c]
    to_boot = _clock_map(np.concatenate([np.column_stack(p) for p in clock]) if clock else np.zeros((0, 2)))

    def series(name: str, values: Any, keep: Any = None) -> Series | None:
        c = cols[name]
        if not c:
            return None
        keep = np.ones(len(c["t_us"]), bool) if keep is None else keep
        return Series.of(to_boot(c["t_us"][keep] * 1e-6), np.asarray(values, dtype=float)[keep]) if keep.any() else None

    battery = cols["BATTERY_STATUS"]
    if battery:
        current = series("BATTERY_STATUS", battery["current_battery"] * 0.01,
                         (battery["current_battery"] >= 0) & (battery["id"] == 0))
    else:
        sys_status = cols["SYS_STATUS"]
        current = series("SYS_STATUS", sys_status["current_battery"] * 0.01,
                         sys_status["current_battery"] >= 0) if sys_status else None
    pos = cols["GLOBAL_POSITION_INT"]
    height = Series.of(pos["time_boot_ms"] * 1e-3, pos["relative_alt"] * 1e-3) if pos else None
    att = cols["ATTITUDE"]
    rates = Series.of(att["time_boot_ms"] * 1e-3, np.column_stack([att["rollspeed"], att["pitchspeed"],
                                                                  att["yawspeed"]])) if att else None
    return VehicleState(
        current,
        series("VFR_HUD", cols["VFR_HUD"]["throttle"] / 100.0) if cols["VFR_HUD"] else None,
        height,
        series("GPS_RAW_INT", cols["GPS_RAW_INT"]["fix_type"] >= 3) if cols["GPS_RAW_INT"] else None,
        series("HEARTBEAT", (cols["HEARTBEAT"]["base_mode"] & _MAV_MODE_FLAG_SAFETY_ARMED) != 0)
        if cols["HEARTBEAT"] else None, rates)


def _clock_map(pairs: NDArray[np.float64]) -> Any:
    """Receive time → boot time (s, vectorised), interpolated between messages that carry both
    (a reboot restarts the boot clock: only the pairs after the last restart are used)."""
    if not len(pairs):
        return lambda t: np.full(np.shape(t), np.nan)
    a = pairs[np.argsort(pairs[:, 0], kind="stable")]
    restart = np.flatnonzero(np.diff(a[:, 1]) < -1.0)
    if len(restart):
        a = a[restart[-1] + 1:]
    offset = a[:, 1] - a[:, 0]
    return lambda t: t + np.interp(t, a[:, 0], offset)


def _dataflash_state(path: Any) -> VehicleState:
    from gcs_magcal.logs.dataflash import DataFlashMessages, _number, _time_us

    current, throttle, height, gps, gyro = [], [], [], [], []
    for msg in DataFlashMessages(path, ("BAT", "CTUN", "POS", "GPS", "IMU")):  # only these rows decoded
        kind = msg.get_type()
        if kind not in ("BAT", "CTUN", "POS", "GPS", "IMU"):
            continue
        stamp_us = _time_us(msg)  # TimeUS, or TimeMS before ArduPilot 3.3; None on a damaged row
        if stamp_us is None:
            continue
        t = stamp_us * 1e-6
        instance = _number(msg, "Inst") if kind == "BAT" else _number(msg, "I")
        if kind == "BAT" and instance is None:
            instance = _number(msg, "Instance")
        if instance not in (None, 0.0):  # a second battery, GPS or IMU
            continue
        # a damaged row lacks its columns or holds text where a number should be: left out
        # (plain replay reads this too, to say whether a log is a flight)
        if kind == "BAT" and (value := _number(msg, "Curr")) is not None:
            current.append((t, value))
        elif kind == "CTUN" and (value := _number(msg, "ThO")) is not None:
            throttle.append((t, value))
        elif kind == "POS" and (value := _number(msg, "RelHomeAlt")) is not None:
            height.append((t, value))
        elif kind == "GPS" and (value := _number(msg, "Status")) is not None:
            gps.append((t, float(value >= 3)))
        elif kind == "IMU" and None not in (w := [_number(msg, c) for c in ("GyrX", "GyrY", "GyrZ")]):
            gyro.append((t, *w))
    # DataFlash logs while armed (LOG_DISARMED 0): a BAT row drawing current says armed
    armed = [(t, float(c > 0.5)) for t, c in current]
    rates = None
    if gyro:
        g = np.asarray(gyro, dtype=float)
        rates = Series.of(g[:, 0], g[:, 1:])
    return VehicleState(_series(current), _series(throttle), _series(height), _series(gps), _series(armed), rates)


def motor_kind(firmware_name: str, params: dict[str, float], state: VehicleState) -> str | None:
    """"current" or "throttle": what the firmware's compensation type in force uses, else the
    battery current when it was logged, else the throttle; None when neither was."""
    typ = params.get("COMPASS_MOTCT" if firmware_name == "ardupilot" else "CAL_MAG_COMP_TYP")
    kind = {1: "throttle", 2: "current", 3: "current"}.get(int(typ or 0))
    if kind == "throttle" and state.throttle is not None:
        return kind
    if state.current_a is not None and np.ptp(state.current_a.values) > 0:
        return "current"
    return "throttle" if state.throttle is not None else None


@dataclass
class FlightFit:
    """One compass's flight fit and the samples it rests on."""

    result: Any  # gcs_magcal.fit.aided.AidedFitResult
    lag_s: float
    raw_ut: NDArray[np.float64]  # the samples used (after the pre-filter), motor term included
    motor_input: NDArray[np.float64] | None  # per sample, at the chosen lag
    excluded: dict[str, int] = field(default_factory=dict)
    time_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))  # vehicle time per sample
    advice: list[str] = field(default_factory=list)  # what the flight lacked (coach.flight_missing)

    @property
    def raw_without_motor(self) -> NDArray[np.float64]:
        """The samples with the fitted motor term taken out: what the plain gate can judge."""
        k = self.result.motor_vector
        if k is None or self.motor_input is None:
            return self.raw_ut
        return self.raw_ut - np.outer(self.motor_input, k)


def _rates_dps(times_s: NDArray[np.float64], q: NDArray[np.float64]) -> Series:
    """Angular rate from consecutive attitudes: 2 acos|q_i · q_{i+1}| / Δt."""
    dot = np.abs(np.einsum("ij,ij->i", q[1:], q[:-1])) / (np.linalg.norm(q[1:], axis=1) *
                                                       np.linalg.norm(q[:-1], axis=1))
    dt = np.maximum(np.diff(times_s), 1e-3)
    rate = np.degrees(2 * np.arccos(np.clip(dot, -1.0, 1.0))) / dt
    return Series.of(0.5 * (times_s[1:] + times_s[:-1]), rate)


def _gyro_heading(rates: Series, att_t: NDArray[np.float64], att_q: NDArray[np.float64]) -> Series | None:
    """The gyros' heading (rad, up to a constant) over the log
    (:func:`gcs_magcal.fit.pairing.gyro_heading`, roll and pitch from the attitude log), or None
    without two gyro samples."""
    from gcs_magcal.fit.pairing import gyro_heading

    if len(rates.time_s) < 2:
        return None
    w, x, y, z = att_q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    return gyro_heading(rates.time_s, rates.values, np.interp(rates.time_s, att_t, roll),
                        np.interp(rates.time_s, att_t, pitch))


@dataclass
class _FlightAttitude:
    """What every compass of one flight shares: the attitude log sorted in time (s, quaternions),
    its angular rate and the gyros' heading (None without the gyros)."""

    time_s: NDArray[np.float64]
    q: NDArray[np.float64]
    rate_dps: Series
    heading: Series | None

    @classmethod
    def of(cls, log: Any, body_rate: Series | None) -> _FlightAttitude:
        att_t = np.asarray(log.times_us, dtype=float) * 1e-6
        att_q = np.asarray(log.q, dtype=float)
        order = np.argsort(att_t, kind="stable")
        att_t, att_q = att_t[order], att_q[order]
        heading = None if body_rate is None else _gyro_heading(body_rate, att_t, att_q)
        return cls(att_t, att_q, _rates_dps(att_t, att_q), heading)

    def heading_at(self, t: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """The gyros' heading at the sample times ``t``, or None when the gyros do not span them."""
        if self.heading is None or not np.all(self.heading.covers(t)):
            return None
        return self.heading.at(t)


def body_to_fit_frame(firmware: Any, params: Any, index: int, mounts: Any = None) -> NDArray[np.float64]:
    """Body → the frame a compass's samples are fitted in: T·R⁻¹ with R the mount in force and
    T = ``Mount.frame_rotation`` (ArduPilot: the body frame itself; PX4: the sensor frame)."""
    from gcs_magcal.checks.rotation import mount_in_force

    mount = mount_in_force(firmware, params, index, mounts)
    matrix = None if mount.rotation is None else mount.rotation.matrix
    return mount.frame_rotation @ (np.eye(3) if matrix is None else np.asarray(matrix, dtype=float).T)


def fit_flight(session: Any, state: VehicleState, instance: int, *, kind: str | None,
               attitude: _FlightAttitude | None = None) -> FlightFit:
    """The flight fit of one compass (raises a FitError / InputError with a hint when it cannot);
    ``attitude`` what the flight's compasses share (made from the session's log when not given)."""
    from gcs_magcal.attitude import q_to_matrices
    from gcs_magcal.checks.rotation import pair_attitudes
    from gcs_magcal.coach.tumble import flight_missing
    from gcs_magcal.errors import InputError
    from gcs_magcal.fit.aided import JACKKNIFE_BLOCKS, fit_aided, flight_mask
    from gcs_magcal.fit.pairing import fit_with_lag

    if session.field_ned_ut is None:
        raise InputError("the flight log has no GPS position, so the earth field is not known",
                         hint="log GLOBAL_POSITION_INT / GPS, or fly with a GPS fix")
    log = session.attitude_log
    if len(log) < 2:
        raise InputError("the flight log has no attitude (ATTITUDE / ATT)", hint="log the attitude stream")
    track = session.tracks[instance]
    raw = np.asarray(track.raw, dtype=float).reshape(-1, 3)
    t = np.asarray(track.times_us, dtype=float) * 1e-6 - _AVERAGING_DELAY_S.get(session.firmware.name, 0.0)
    fresh = np.r_[True, np.any(np.diff(raw, axis=0) != 0, axis=1)]  # a 20 Hz stream of a 10 Hz compass
    raw, t = raw[fresh], t[fresh]
    attitude = attitude or _FlightAttitude.of(log, state.body_rate)
    q, fresh_attitude = pair_attitudes(t * 1e6, attitude.time_s * 1e6, attitude.q)  # the rotation check's pairing
    rot = q_to_matrices(np.where(fresh_attitude[:, None], q, [1.0, 0, 0, 0]))
    to_fit = body_to_fit_frame(session.firmware, session.params, instance, getattr(session, "mounts", None))
    down = np.einsum("ij,nj->ni", to_fit, rot[:, 2, :])  # Rᵀ e_down (einsum: no BLAS threads for 3 columns)
    motor = None if kind is None else (state.current_a if kind == "current" else state.throttle)
    height = state.height_m
    mask, counts = flight_mask(
        len(t), rate_dps=attitude.rate_dps.at(t),
        height_m=None if height is None else height.at(t) - float(np.min(height.values)),
        gps_ok=None if state.gps_ok is None else state.gps_ok.at(t) > 0.5,
        attitude_age_s=np.where(fresh_attitude, 0.0, np.inf))
    if motor is not None:
        outside = ~motor.covers(t) & mask
        counts["no motor input"] = int(outside.sum())
        mask &= ~outside
    if mask.sum() < _MIN_FLIGHT_SAMPLES:
        left = ", ".join(f"{v} {k}" for k, v in counts.items() if v) or "none"
        raise InputError(f"only {int(mask.sum())} of {len(t)} samples are usable for a flight fit "
                         f"(left out: {left})",
                         hint="--flight needs a flight: above 3 m, turning slower than 30°/s; for a "
                              "calibration on the ground use replay without --flight")
    raw_m, down_m, t_m = raw[mask], down[mask], t[mask]
    # the gyros' heading, on one boot clock only (a log across a reboot repeats its times)
    heading = None if np.any(np.diff(t_m) <= 0) else attitude.heading_at(t_m)
    yaw_m = np.arctan2(rot[mask, 1, 0], rot[mask, 0, 0])  # for the advice only, never the fit
    roll_m = np.arctan2(rot[mask, 2, 1], rot[mask, 2, 2])
    ned = np.asarray(session.field_ned_ut, dtype=float)

    def fit_at(idx: NDArray[np.int64], motor_input: NDArray[np.float64] | None) -> tuple[float, Any]:
        res = fit_aided(raw_m[idx], down_m[idx], ned, motor_input, motor_kind=kind or "current",
                        excluded=counts, heading_rad=None if heading is None else heading[idx],
                        time_s=None if heading is None else t_m[idx], forward_axis=to_fit[:, 0],
                        jackknife_blocks=JACKKNIFE_BLOCKS)
        return res.noise_std, res

    def score_at(idx: NDArray[np.int64], motor_input: NDArray[np.float64]) -> float:
        # the norm's scatter needs no heading: the lag search fits without it (half the work)
        return fit_aided(raw_m[idx], down_m[idx], ned, motor_input, motor_kind=kind or "current").noise_std

    if motor is None:
        lag, result, motor_input = 0.0, fit_at(np.arange(len(t_m)), None)[1], None
    else:
        lag, result = fit_with_lag(t_m, motor, fit_at, score_at=score_at)
        motor_input = motor.at(t_m - lag)
    advice = flight_missing(yaw_m, roll_m, result.motor_vector is not None, kind)
    return FlightFit(result, lag, raw_m, motor_input, counts, t_m, advice)


def judge_flight(session: Any, fits: dict[int, FlightFit], errors: dict[int, str],
                 device_ids: Any = None) -> None:
    """Gate each flight fit and plan the writes (motor compensation included) into the session's
    ``outcomes`` and ``plan``, as its own judgement would.

    ``device_ids`` (stream index → id): the compasses of another vehicle the plan is for
    (``replay --flight --upload``, through ``session.rejudge``): a different id refuses, and the
    rotation checks stay those of the recording (a vehicle told another mount is refused by the
    session's rotation verdict)."""
    from gcs_magcal.checks.gate import evaluate
    from gcs_magcal.coach import coverage_need
    from gcs_magcal.coach.coverage import CoverageMap, sections_lit
    from gcs_magcal.firmware import FirmwareError
    from gcs_magcal.report import CompassOutcome
    from gcs_magcal.session.mounts import apply_rotation_check
    from gcs_magcal.upload.plan import make_plan

    need = coverage_need.flight(session.field_ned_ut)  # the flight coach counts the same (coach.flight)
    outcomes, accepted, motors, rotations = [], {}, {}, {}
    for index, track in sorted(session.tracks.items()):
        ff = fits.get(index)
        if ff is None:
            outcome = CompassOutcome(index, track.device_id, np.zeros((0, 3)), 0.0, received=track.n_samples)
            outcome.fit_error = errors.get(index, "no fit")
            outcome.reasons = [outcome.fit_error]
            outcomes.append(outcome)
            continue
        result = ff.result
        cal = result.calibration
        coverage = CoverageMap(cal)
        coverage.extend(ff.raw_without_motor[result.inliers])
        outcome = CompassOutcome(index, track.device_id, ff.raw_without_motor, coverage.fraction,
                                 received=track.n_samples)
        outcomes.append(outcome)
        with contextlib.suppress(KeyError, ValueError, FirmwareError):
            outcome.current = session.current_calibration(index)
        outcome.fit = result
        decision = evaluate(result, ff.raw_without_motor, firmware=session.firmware, params=session.params,
                            stream_index=index, coverage_fraction=coverage.fraction, coverage_need=need,
                            coverage_mask=sections_lit(coverage.directions(ff.raw_without_motor[result.inliers])),
                            expected_strength_ut=session.expected_strength_ut,
                            current=outcome.current, force=session.config.force)
        outcome.accepted = decision.accepted
        outcome.reasons = list(decision.reasons)
        outcome.warnings = list(decision.warnings)
        if result.motor_note:
            outcome.warnings.append(result.motor_note)
        outcome.warnings += [f"next flight: {a}" for a in ff.advice]
        motor = None if result.compensation is None else (result.motor_kind, result.motor_vector, cal.matrix)
        if device_ids is None:
            session.rotation_checks[index] = _rotation_check(session, index, ff)
        else:
            target_id = device_ids.get(index)
            if target_id is None or (track.device_id and target_id != track.device_id):
                outcome.accepted = False
                outcome.reasons.append(f"the vehicle's compass {index} is device {target_id}, but the samples "
                                       f"are from device {track.device_id}: this calibration belongs to another "
                                       "compass")
        cal, rotation = apply_rotation_check(session, index, outcome, cal)  # the session's own verdict
        if rotation and motor is not None:
            outcome.warnings.append("the motor compensation is left out of the plan: the mount rotation "
                                    "changes; fly again with the new rotation to fit it")
            motor = None
        try:
            single = make_plan(session.firmware, session.params, {index: cal}, rotations=rotation,
                               motors=None if motor is None else {index: motor})
        except FirmwareError as err:
            outcome.accepted = False
            outcome.reasons.append(str(err))
            continue
        outcome.params = dict(single.new_values)
        outcome.old_params = {k: v for k, v in single.old_values.items() if v is not None}
        if outcome.accepted:
            accepted[index] = cal
            rotations.update(rotation)
            if motor is not None:
                motors[index] = motor
    session.outcomes = outcomes
    session.plan = (make_plan(session.firmware, session.params, accepted, rotations=rotations, motors=motors)
                    if accepted else None)


def _rotation_check(session: Any, index: int, ff: FlightFit) -> Any:
    """The mount-rotation check (rotation_check, the same as after a tumble) on the flight's
    samples, corrected with the flight fit, motor term removed, against the attitude."""
    from gcs_magcal.checks.rotation import check_rotation_timed, mount_in_force
    from gcs_magcal.firmware.rotations import lookup

    mount = mount_in_force(session.firmware, session.params, index, getattr(session, "mounts", None))
    log = session.attitude_log
    cal = ff.result.calibration
    in_force = mount.rotation if mount.rotation is not None else lookup(session.firmware.name, 0)
    keep = slice(None, None, max(1, len(ff.time_s) // 3000))
    return check_rotation_timed(ff.time_s[keep] * 1e6, cal.correct(ff.raw_without_motor[keep]), log.times_us,
                                log.q, session.field_ned_ut,
                                firmware=session.firmware.name, in_force=in_force,
                                frame_rotation=mount.frame_rotation, field_strength_ut=cal.field_strength)


def flight_summary(ff: FlightFit) -> dict[str, Any]:
    """The report's ``flight`` entry of a compass: what was left out and how the field came out."""
    r = ff.result
    igrf = r.inclination_prior_deg
    return {"motor_lag_s": ff.lag_s, "excluded": dict(ff.excluded), "samples_used": int(r.n_used),
            "inclination_deg": r.inclination_deg, "inclination_igrf_deg": igrf,
            "inclination_minus_igrf_deg": r.inclination_deg - igrf if math.isfinite(igrf) else None,
            "raw_radius_ut": r.fitted_radius, "field_measured": r.field_measured, "advice": list(ff.advice)}


def calibrate_flight(session: Any, recording: Any) -> dict[str, Any]:
    """Replace a replayed session's judgement with the flight fits (``replay --flight``);
    returns the report's ``flight`` entry (the vehicle state read, per compass what was used)."""
    return calibrate_from_state(session, read_vehicle_state(recording))


def calibrate_from_state(session: Any, state: VehicleState) -> dict[str, Any]:
    """:func:`calibrate_flight` with the vehicle state given (``calibrate --flight`` follows it
    live: :class:`gcs_magcal.session.flight_live.FlightWatch`)."""
    from gcs_magcal.errors import InputError

    kind = motor_kind(session.firmware.name, session.params, state)
    fits: dict[int, FlightFit] = {}
    errors: dict[int, str] = {}
    attitude = None
    for index, track in sorted(session.tracks.items()):
        if track.silent or not track.n_samples:
            errors[index] = f"{track.label or f'compass {index}'} sent no readings"
            continue
        try:
            if attitude is None and len(session.attitude_log) >= 2:
                attitude = _FlightAttitude.of(session.attitude_log, state.body_rate)
            fits[index] = fit_flight(session, state, index, kind=kind, attitude=attitude)
        except InputError as err:  # FitError is one: a refusal with its reason
            errors[index] = f"{err}: {err.hint}" if err.hint else str(err)
    judge_flight(session, fits, errors)
    session.rejudge = lambda s, ids: judge_flight(s, fits, errors, device_ids=ids)  # replay --flight --upload
    return {"is_flight": state.is_flight, "climbed_m": round(state.climbed_m, 1), "motor_input": kind,
            "compasses": {str(i): flight_summary(f) for i, f in fits.items()}}

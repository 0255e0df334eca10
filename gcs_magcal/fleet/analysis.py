"""One log → its rows: a pure function of the file (no database, no cluster), run on a worker.

:func:`analyse_log` replays the log with the tool's own replay (:func:`gcs_magcal.replay.replay`:
the calibration in force at each sample un-applied, the session's acceptance), then per compass:

* **health of the calibration in force** against the data: the worst level heading error it
  gives now (``heading_error_now_deg``: the in-force calibration judged against the fresh fit,
  :func:`gcs_magcal.report.level_heading_error_deg`), the in-force residual (RMS of
  |c|/median − 1, times H), the fresh field strength against IGRF, the sensor noise
  (std(Δ|c|)/√2 over consecutive quiet samples: the motion hardly changes |c| between two
  readings, the noise does) and the share of saturated readings;
* **a fresh fit with its σ** where the motion allows: on a tumble (``gcs_magcal.fit`` on the
  samples taken at low battery current, so motor interference does not enter it); on a flight
  (the vehicle climbed while powered) the flight fit of ``replay --flight``
  (:func:`gcs_magcal.session.flight.calibrate_flight`: IGRF field, attitude, motor term);
* **motor interference** on a tumble log that also draws current: the corrected field minus the
  IGRF field in body axes (from the attitude), regressed on the current: k (µT/A) and its σ;
* the **rotation check** (the session's), and **what was left out and why**.

Identity: sysid + AUTOPILOT_VERSION uid (or uid2) where the log has one, else the compasses'
device ids. Time: GPS time (SYSTEM_TIME.time_unix_usec; DataFlash GPS week/ms) where present,
else the log's own clock (the tlog's record stamps; a DataFlash log without GPS has none).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import time
import traceback
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

#: battery current (A) above which the motors are taken to be running
MOTORS_ON_A = 3.0
#: the fresh fit takes at most this many samples (evenly spread)
FIT_MAX_SAMPLES = 4000
#: fewer quiet samples than this: no fresh tumble fit
MIN_FIT_SAMPLES = 100
#: fewer powered samples (or a current range below this, A) than this: no motor regression
MIN_MOTOR_SAMPLES = 30
MIN_MOTOR_RANGE_A = 5.0
#: the vehicle's own MAVLink system id, by firmware generation: ArduPilot 4.6 renamed
#: SYSID_THISMAV to MAV_SYSID (a 4.6 DataFlash log has only the new name)
SYSID_PARAMS = ("MAV_SYSID", "SYSID_THISMAV")
_GPS_EPOCH = dt.datetime(1980, 1, 6, tzinfo=dt.UTC)
_GPS_LEAP_S = 18


@dataclasses.dataclass
class LogResult:
    """What one log gave: ``log`` (one dict: the ``logs`` table's columns) and ``rows`` (one dict
    per compass: the ``compass_rows`` table's), ``error`` set when the log could not be read."""

    log: dict[str, Any]
    rows: list[dict[str, Any]]

    @property
    def error(self) -> str | None:
        return self.log.get("error")


def analyse_log(path: str | Path, content_hash: str) -> LogResult:
    """The rows of one log; never raises for a bad log: the error is the log's row."""
    path = Path(path)
    started, cpu = time.perf_counter(), time.process_time()
    log: dict[str, Any] = {"hash": content_hash, "path": str(path), "size_bytes": _size(path), "status": "ok",
                           "error": None}
    try:
        rows = _analyse(path, content_hash, log)
    except Exception as err:  # a bad log is a row with its error, never the end of the run
        from gcs_magcal.errors import GcsMagcalError

        log["status"] = "error"
        log["error"] = str(err) if isinstance(err, GcsMagcalError) else \
            f"{type(err).__name__}: {err} ({_where(err)})"
        rows = []
    log["seconds"] = time.perf_counter() - started
    log["cpu_seconds"] = time.process_time() - cpu
    return LogResult(log, rows)


def _where(err: BaseException) -> str:
    frames = traceback.extract_tb(err.__traceback__)
    return f"{Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else "?"


def _size(path: Path) -> int | None:
    try:
        return path.stat().st_size
    except OSError:
        return None


def _analyse(path: Path, content_hash: str, log: dict[str, Any]) -> list[dict[str, Any]]:
    from gcs_magcal.replay import replay, scan
    from gcs_magcal.report import build_report
    from gcs_magcal.session.flight import calibrate_from_state, read_vehicle_state

    # one read of the log: the vehicle state (a flight or not) comes from the first pass, so the
    # replay runs once, with the flight fit of ``replay --flight`` as its judgement on a flight
    # (the plain fit's result was never used for a flight's rows), on the state already read
    recording = scan(path)
    state = read_vehicle_state(recording)
    flight = state.is_flight
    judge = (lambda s, _r: calibrate_from_state(s, state)) if flight else None
    session, recording = replay(path, final_judge=judge, recording=recording)
    facts = _facts(recording)
    log.update({"kind": recording.kind, "firmware": _firmware(session), "sysid": facts["sysid"],
                "uid": facts["uid"], "motion": "flight" if flight else "tumble or bench",
                "damaged_stretches": int(recording.damaged), **_times(facts, recording)})
    failure = session.failure.reason if session.failure is not None else None
    report = build_report(recording.autopilot, session.outcomes, field_ned_ut=session.field_ned_ut,
                          firmware=session.firmware_info())
    dev_ids = sorted(int(c["device_id"]) for c in report["compasses"] if c.get("device_id"))
    identity, vehicle = _identity(facts, dev_ids)
    log.update({"identity": identity, "vehicle": vehicle,
                "params_complete": bool(recording.params_complete)})
    if failure is not None:
        log["note"] = failure
    field_ned = None if session.field_ned_ut is None else np.asarray(session.field_ned_ut, float)
    rows = []
    for outcome, entry in zip(session.outcomes, report["compasses"], strict=True):
        track = session.tracks.get(outcome.instance)
        rows.append(_compass_row(content_hash, outcome, entry, track, session, state, field_ned, flight))
    if not rows and failure is not None:
        from gcs_magcal.errors import InputError

        raise InputError(failure)
    return rows


def _firmware(session: Any) -> str:
    info = session.firmware_info()
    return " ".join(str(p) for p in (info.get("name"), info.get("version")) if p)


def _facts(recording: Any) -> dict[str, Any]:
    """sysid, uid and GPS time from the log's own messages (tlog) or rows (DataFlash)."""
    facts: dict[str, Any] = {"sysid": None, "uid": None, "gps_us": None, "log_clock_us": None}
    if recording.kind == "tlog":
        from gcs_magcal.logs.tlog import bulk_messages

        sysid = int(recording.target_system) or None
        facts["sysid"] = sysid
        found = bulk_messages(recording, ("AUTOPILOT_VERSION", "SYSTEM_TIME", "HEARTBEAT"))
        version = found.get("AUTOPILOT_VERSION") or {}
        if len(version.get("uid", ())):
            mine = version["sysid"] == sysid if sysid else np.ones(len(version["uid"]), bool)
            uids = version["uid"][mine]
            uid2 = version["uid2"][mine] if "uid2" in version else np.zeros((0, 18))
            if len(uids) and int(uids[0]):
                facts["uid"] = f"{int(uids[0]):016x}"
            elif len(uid2) and uid2[0].any():
                facts["uid"] = bytes(uid2[0].astype(np.uint8)).hex()
        clock = found.get("SYSTEM_TIME") or {}
        if len(clock.get("time_unix_usec", ())):
            unix = clock["time_unix_usec"].astype(np.int64)
            good = unix > 1_262_304_000_000_000  # after 2010: a GPS time, not a count from boot
            if good.any():
                facts["gps_us"] = (int(unix[good][0]), int(unix[good][-1]))
        beats = (found.get("HEARTBEAT") or {}).get("t_us")
        if beats is not None and len(beats):  # the ground station's clock (record stamps, µs)
            facts["log_clock_us"] = (int(beats[0]), int(beats[-1]))
    else:
        name = next((n for n in SYSID_PARAMS if n in recording.params), None)
        facts["sysid"] = int(recording.params[name]) if name is not None else None
        facts["gps_us"] = _dataflash_gps(recording.path)
    return facts


def _dataflash_gps(path: Path) -> tuple[int, int] | None:
    """GPS time of the first and last GPS rows with a 3D fix (GWk, GMS), as UNIX µs."""
    from gcs_magcal.logs.dataflash import DataFlashMessages, _number

    first = last = None
    for msg in DataFlashMessages(path, ("GPS",)):
        if msg.get_type() != "GPS":
            continue
        week, ms, status = _number(msg, "GWk"), _number(msg, "GMS"), _number(msg, "Status")
        if not week or ms is None or (status is not None and status < 3):
            continue
        at = _GPS_EPOCH + dt.timedelta(weeks=week, milliseconds=ms) - dt.timedelta(seconds=_GPS_LEAP_S)
        us = int(at.timestamp() * 1e6)
        first = us if first is None else first
        last = us
    return None if first is None else (first, last)


def _times(facts: Mapping[str, Any], recording: Any) -> dict[str, Any]:
    span, source = facts["gps_us"], "gps"
    if span is None and facts.get("log_clock_us") is not None and facts["log_clock_us"][0] > 1_262_304_000_000_000:
        span, source = facts["log_clock_us"], "log clock"
    if span is None:
        return {"start_time": None, "end_time": None, "time_source": "none"}
    iso = lambda us: dt.datetime.fromtimestamp(us / 1e6, dt.UTC)  # noqa: E731
    return {"start_time": iso(span[0]), "end_time": iso(span[1]), "time_source": source}


def _identity(facts: Mapping[str, Any], dev_ids: list[int]) -> tuple[str, str]:
    """(what identified the vehicle, its key): ``sysid|uid`` or ``sysid|dev_ids``."""
    sysid = facts.get("sysid")
    if facts.get("uid"):
        return "sysid|uid", f"sysid {sysid} uid {facts['uid']}"
    ids = ",".join(str(d) for d in dev_ids) or "none"
    return "sysid|dev_ids", f"sysid {sysid} compasses {ids}"


def _currents_at(state: Any, times_us: np.ndarray) -> np.ndarray | None:
    series = state.current_a
    if series is None or not len(series.values):
        return None
    t = np.asarray(times_us, float) * 1e-6
    return np.interp(t, series.time_s, np.asarray(series.values, float).reshape(-1))


def _compass_row(content_hash: str, outcome: Any, entry: Mapping[str, Any], track: Any, session: Any,
                 state: Any, field_ned: np.ndarray | None, flight: bool) -> dict[str, Any]:
    from gcs_magcal.checks.gate import relative_spread
    from gcs_magcal.report import level_heading_error_deg

    left_out: list[str] = []
    row: dict[str, Any] = {"hash": content_hash, "instance": int(outcome.instance),
                           "device_id": None if outcome.device_id is None else int(outcome.device_id),
                           "accepted": bool(outcome.accepted), "gate_reasons": list(entry.get("reasons") or [])}
    raw = np.asarray(track.raw, float) if track is not None else np.zeros((0, 3))
    times = np.asarray(track.times_us, np.int64) if track is not None else np.zeros(0, np.int64)
    readings = track.n_readings if track is not None else 0
    row["samples"] = len(raw)
    row["readings"] = int(readings)
    rejected = dict(track.rejected) if track is not None else {}
    row["saturated_fraction"] = rejected.get("saturated", 0) / readings if readings else None
    for reason, count in sorted(rejected.items()):
        left_out.append(f"{count} readings: {reason}")
    strength_igrf = None if field_ned is None else float(np.linalg.norm(field_ned))
    row["field_igrf_ut"] = strength_igrf
    current = outcome.current
    row["in_force_offset_ut"] = None if current is None else [float(v) for v in current.offset]
    fit_result, motor, motor_std, motor_type = None, None, None, None
    currents = _currents_at(state, times) if len(times) else None
    if currents is not None and np.ptp(currents) < MIN_MOTOR_RANGE_A:
        currents = None  # a steady current (a simulator's constant, a bench supply): no motors cycling
    quiet = np.ones(len(raw), bool) if currents is None else currents < MOTORS_ON_A
    if flight:
        fit_result = outcome.fit
        if fit_result is not None and getattr(fit_result, "motor_vector", None) is not None:
            motor, motor_std = fit_result.motor_vector, fit_result.motor_std
            motor_type = fit_result.motor_kind
        if fit_result is None:
            left_out.append(f"no flight fit: {outcome.fit_error or 'the flight fit failed'}")
    elif quiet.sum() >= MIN_FIT_SAMPLES:
        from gcs_magcal.fit import FitError, fit

        pick = np.flatnonzero(quiet)
        if len(pick) > FIT_MAX_SAMPLES:
            pick = pick[np.linspace(0, len(pick) - 1, FIT_MAX_SAMPLES).astype(int)]
        try:
            fit_result = fit(raw[pick])
        except FitError as err:
            left_out.append(f"no fresh fit: {err}")
        if (~quiet).sum():
            left_out.append(f"{int((~quiet).sum())} samples with the motors running (≥ {MOTORS_ON_A:g} A) "
                            "kept out of the fresh fit")
    else:
        left_out.append(f"no fresh fit: {int(quiet.sum())} samples with the motors off "
                        f"(at least {MIN_FIT_SAMPLES} needed)")
    if fit_result is not None:
        cal = fit_result.calibration
        row.update({"offset_ut": [float(v) for v in cal.offset],
                    "offset_std_ut": [float(v) for v in fit_result.offset_std],
                    "matrix": [[float(v) for v in r] for r in cal.matrix],
                    "field_strength_ut": float(cal.field_strength),
                    "residual_rms_ut": _finite(fit_result.residual_rms),
                    "fit_heading_error_deg": _finite(fit_result.heading_error_deg),
                    "fit_kind": "flight" if flight else "tumble"})
        corrected = cal.correct(raw[quiet]) if quiet.any() else np.zeros((0, 3))
        mags = np.linalg.norm(corrected, axis=1)
        row["noise_ut"] = float(np.std(np.diff(mags)) / math.sqrt(2.0)) if len(mags) > 10 else None
        if current is not None:
            row["heading_error_now_deg"] = _finite(level_heading_error_deg(cal, current, field_ned))
            row["residual_now_ut"] = _finite(relative_spread(current, raw[quiet]) * cal.field_strength)
        if not flight and currents is not None and field_ned is not None:
            motor, motor_std, why = _motor_regression(cal, raw, times, currents, session, field_ned)
            motor_type = "current" if motor is not None else None
            if why:
                left_out.append(why)
    row["motor_type"] = motor_type
    row["motor_ut_per_a"] = None if motor is None else [float(v) for v in motor]
    row["motor_std_ut_per_a"] = None if motor_std is None else [float(v) for v in motor_std]
    rotation = entry.get("rotation") or {}
    row["rotation_status"] = rotation.get("status")
    row["rotation_in_force"] = (rotation.get("in_force") or {}).get("value")
    row["rotation_found"] = (rotation.get("found") or {}).get("value")
    row["left_out"] = left_out
    return row


def _motor_regression(cal: Any, raw: np.ndarray, times: np.ndarray, currents: np.ndarray, session: Any,
                      field_ned: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, str | None]:
    """k in corrected − R(q)ᵀ F = k I + c over the powered samples (least squares, σ from the
    residual scatter); the constant c takes what the heading estimate and the fit leave."""
    from gcs_magcal.checks.rotation import pair_attitudes

    powered = currents >= MOTORS_ON_A
    if powered.sum() < MIN_MOTOR_SAMPLES or np.ptp(currents[powered]) < MIN_MOTOR_RANGE_A:
        return None, None, None
    log = session.attitude_log
    if len(log) < 2:
        return None, None, "no motor interference: no attitude with the powered samples"
    q, ok = pair_attitudes(times[powered], log.times_us, log.q)
    if ok.sum() < MIN_MOTOR_SAMPLES:
        return None, None, "no motor interference: no attitude with the powered samples"
    q = q[ok]
    w, x, y, z = q.T
    # body → NED rotation of each attitude (Hamilton, [w, x, y, z]); the field in body axes is Rᵀ F
    r = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                  np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                  np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)
    field = field_ned * (cal.field_strength / np.linalg.norm(field_ned))
    expected = np.einsum("nji,j->ni", r, field)
    error = cal.correct(raw[powered][ok]) - expected
    amps = currents[powered][ok]
    design = np.column_stack([amps, np.ones(len(amps))])
    coef, *_ = np.linalg.lstsq(design, error, rcond=None)
    resid = error - design @ coef
    dof = max(1, len(amps) - 2)
    sigma = np.sqrt((resid ** 2).sum(axis=0) / dof)
    spread = np.sqrt(((amps - amps.mean()) ** 2).sum())
    return coef[0], sigma / spread, None


def _finite(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None

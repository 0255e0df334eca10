"""Regenerate the tlog recordings of the simulated vehicle (and their JSON sidecars).

    python recordings/make_recordings.py            # all of them, ~1 minute
    python recordings/make_recordings.py px4_2compass_tumble

The ground-station side is plain pymavlink over TCP (not the tool's link code). Every frame the
vehicle sends is written as a tlog record (8-byte big-endian µs timestamp, then the MAVLink 2
frame). The vehicle runs faster than real time (``SPEED``); timestamps are written as
``START_EPOCH + vehicle sim time at reception`` so the recording reads as a real-time session.
A session: heartbeat, the full PARAM_VALUE list, SET_MESSAGE_INTERVAL for the magnetometer
messages (+ ATTITUDE, GLOBAL_POSITION_INT, GPS_RAW_INT, SYS_STATUS), then the motion; scripted
events (a PARAM_SET of a COMPASS_* parameter, a disturbance) happen at fixed sim times.
The noise and truth are seeded; frame timing depends on the host, so a rerun is statistically,
not bit-for-bit, the same.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
import numpy as np
from pymavlink import mavutil

from gcs_magcal.sim import SimVehicle
from gcs_magcal.sim.truth import AP_SUFFIX, complete_truth, generate_truth

HERE = Path(__file__).resolve().parent
DATE = dt.date(2026, 12, 1)  # IGRF epoch of the truths: fixed so the sidecars do not drift
START_EPOCH_US = int(dt.datetime(2026, 12, 1, 10, 0, tzinfo=dt.UTC).timestamp() * 1e6)
SPEED = 8.0
MAG_IDS = {"ardupilot": (27, 116, 129), "px4": (26, 116, 129)}
OTHER_RATES_HZ = {30: 10.0, 33: 2.0, 24: 1.0, 1: 1.0}  # ATTITUDE, GLOBAL_POSITION_INT, GPS_RAW_INT, SYS_STATUS


@dataclass
class Event:
    at_s: float
    describe: str
    run: Callable[[SimVehicle, Any], dict[str, Any]]
    #: also wait for this (after at_s), e.g. the onboard calibrator to finish
    ready: Callable[[SimVehicle], bool] | None = None


@dataclass
class Recording:
    name: str
    autopilot: str
    motion: str
    duration_s: float
    seed: int
    description: str
    mag_rate_hz: float = 20.0
    events: list[Event] = field(default_factory=list)
    truncate: bool = False
    #: compass index → (how it is really mounted, the COMPASS_ORIENTn / CAL_MAGn_ROT at boot)
    mounts: dict[int, tuple[int, int]] = field(default_factory=dict)
    #: more streams: message id → Hz (MAG_CAL_PROGRESS / MAG_CAL_REPORT for the onboard calibrator)
    extra_rates_hz: dict[int, float] = field(default_factory=dict)
    #: write the ground station's own frames into the tlog too, as Mission Planner and QGC do
    log_sent: bool = False
    #: sim seconds recorded after the last event (the recording ends at max(duration_s, that))
    tail_s: float = 0.0
    #: firmware generation of the simulated vehicle (gcs_magcal/sim/personality.py); None: the newest
    firmware_version: str | None = None
    #: "full" soft iron and non-orthogonality, "diagonal" (scale errors only: what PX4 1.10 can hold) or
    #: "none" (a spherical chip: what ArduPilot 3.2's offsets can hold)
    soft_iron: str = "full"
    #: the compasses see a field proportional to the battery current (truth ``motor_mg_per_a``)
    motor_interference: bool = False
    #: read only these parameters (PARAM_REQUEST_READ each, as the real-SITL recorder did) instead of
    #: the full list: the log then lacks COMPASS_EXTERNn, COMPASS_AUTO_ROT and the rest
    param_reads: tuple[str, ...] | None = None


def _param_set(name: str, delta: float) -> Callable[[SimVehicle, Any], dict[str, Any]]:
    def run(vehicle: SimVehicle, conn: Any) -> dict[str, Any]:
        old = vehicle.params[name]
        conn.mav.param_set_send(1, 1, name.encode(), old + delta, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        return {"kind": "param_set", "name": name, "old": old, "new": old + delta}
    return run


def _param_set_to(name: str, value: float) -> Callable[[SimVehicle, Any], dict[str, Any]]:
    def run(vehicle: SimVehicle, conn: Any) -> dict[str, Any]:
        old = vehicle.params[name]
        conn.mav.param_set_send(1, 1, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_INT8)
        return {"kind": "param_set", "name": name, "old": old, "new": value}
    return run


def _command(cmd: int, *params: float, what: Callable[[SimVehicle], dict[str, Any]] | None = None
             ) -> Callable[[SimVehicle, Any], dict[str, Any]]:
    """COMMAND_LONG; ``what`` adds the vehicle's state at that moment to the sidecar's event."""
    def run(vehicle: SimVehicle, conn: Any) -> dict[str, Any]:
        info: dict[str, Any] = {"kind": "command", "command": cmd, "params": list(params)}
        if what is not None:
            info.update(what(vehicle))
        conn.mav.command_long_send(1, 1, cmd, 0, *params, *[0.0] * (7 - len(params)))
        return info
    return run


def _onboard_finished(vehicle: SimVehicle) -> bool:
    cals = vehicle.onboard.calibrators if vehicle.onboard is not None else []
    return bool(cals) and all(c is not None and c.report is not None for c in cals)


def _onboard_reports(vehicle: SimVehicle) -> dict[str, Any]:
    """The onboard calibrator's result per compass (what its MAG_CAL_REPORTs carry)."""
    out = []
    for k, cal in enumerate(vehicle.onboard.calibrators if vehicle.onboard is not None else []):
        r = cal.report if cal is not None else None
        if r is not None:
            out.append({"compass_id": k, "cal_status": r.status, "fitness_mg": r.fitness_mg,
                        "ofs_mg": r.offset_mg.tolist(), "diag": r.diag.tolist(), "offdiag": r.offdiag.tolist(),
                        "scale_factor": r.scale_factor, "orientation_confidence": r.orientation_confidence,
                        "old_orientation": r.old_orientation, "new_orientation": r.new_orientation})
    return {"onboard_reports": out}


def _px4_saved(vehicle: SimVehicle) -> dict[str, Any]:
    """The CAL_MAG* values PX4's onboard calibration saved (what its PARAM_VALUEs carried)."""
    return {"cal_mag_after": {k: v for k, v in vehicle.params.items() if k.startswith("CAL_MAG")}}


def _disturbance(field_ut: tuple[float, float, float], duration_s: float) -> Callable[[SimVehicle, Any], dict]:
    def run(vehicle: SimVehicle, conn: Any) -> dict[str, Any]:
        vehicle.inject("disturbance", field_ut=field_ut, duration_s=duration_s)
        return {"kind": "disturbance", "field_body_ut": list(field_ut), "duration_s": duration_s}
    return run


RECORDINGS = [
    Recording("ardupilot_3compass_tumble", "ardupilot", "tumble", 75.0, 0,
              "ArduPilot copter, three compasses (I2C, SPI, DroneCAN) with a non-zero old calibration in force, "
              "tumbled over the whole sphere; COMPASS_OFS_X is raised by 60 mG at 40 s, so replay must use the "
              "calibration in force at each sample's time",
              events=[Event(40.0, "PARAM_SET COMPASS_OFS_X +60 mG", _param_set("COMPASS_OFS_X", 60.0))]),
    Recording("px4_2compass_tumble", "px4", "tumble", 75.0, 0,
              "PX4 quad, two magnetometers (internal in slot 1, external in slot 0: slots found by CAL_MAGn_ID); "
              "SCALED_IMU* are raw, so the CAL_MAG1_XOFF change at 40 s must not move the samples",
              events=[Event(40.0, "PARAM_SET CAL_MAG1_XOFF +0.05 G", _param_set("CAL_MAG1_XOFF", 0.05))]),
    Recording("ardupilot_yaw_heavy", "ardupilot", "yaw", 75.0, 1,
              "ArduPilot heavy vehicle that can only be yawed (roll/pitch within ±8°): too little coverage for "
              "a full ellipsoid; an offset-only or refused fit is the right answer"),
    Recording("ardupilot_disturbance", "ardupilot", "tumble", 75.0, 2,
              "ArduPilot, tumbled, with a magnetic disturbance of (25, −10, 15) µT in body axes from 30 s to 34 s "
              "(a tool near the compass); those samples are outliers",
              events=[Event(30.0, "disturbance (25, -10, 15) µT for 4 s", _disturbance((25.0, -10.0, 15.0), 4.0))]),
    Recording("ardupilot_rotation_wrong", "ardupilot", "tumble", 60.0, 4,
              "ArduPilot, tumbled, compass 0 (external) mounted at yaw 270° with COMPASS_ORIENT 0 in force, "
              "compass 2 (external) mounted at roll 180°, yaw 270° with COMPASS_ORIENT3 = 14 (right): the "
              "check must change the first to 6, with its offsets in the new body frame, and keep the second",
              mounts={0: (6, 0), 2: (14, 14)}),
    Recording("ardupilot_rotation_midlog", "ardupilot", "tumble", 60.0, 5,
              "ArduPilot, tumbled, compass 0 mounted at yaw 270° with COMPASS_ORIENT 0 until another GCS sets it "
              "to 6 at 30 s (as COMPASS_AUTO_ROT would): samples before and after are in different body "
              "frames, so replay must keep track to fit one ellipsoid",
              mounts={0: (6, 0)},
              events=[Event(30.0, "PARAM_SET COMPASS_ORIENT 6", _param_set_to("COMPASS_ORIENT", 6.0))]),
    Recording("ardupilot_onboard_accept", "ardupilot", "tumble", 60.0, 6,
              "ArduPilot, three compasses, tumbled; the autopilot's onboard calibrator is started at 10 s "
              "(DO_START_MAG_CAL, all compasses, no autosave), streams MAG_CAL_PROGRESS (5 Hz) and repeats "
              "MAG_CAL_REPORT (1 Hz) until the ground station accepts it (DO_ACCEPT_MAG_CAL) 3 s after the last "
              "compass finished; the vehicle then saves and sends every changed COMPASS_*, so samples after "
              "the accept are corrected with the onboard result. The ground station's own frames are in the "
              "tlog, as in Mission Planner's and QGC's",
              extra_rates_hz={191: 5.0, 192: 1.0}, log_sent=True, tail_s=8.0,
              events=[Event(10.0, "DO_START_MAG_CAL mask 0 (all), no retry/autosave/reboot",
                            _command(42424, 0, 0, 0, 0, 0)),
                      Event(13.0, "DO_ACCEPT_MAG_CAL mask 0, 3 s after every compass reported",
                            _command(42425, 0, what=_onboard_reports),
                            ready=lambda v: _onboard_finished(v) and v.sim_time_s >= _finished_at(v) + 3.0)]),
    Recording("ardupilot_autorot_accept", "ardupilot", "tumble", 60.0, 11,
              "ArduPilot, three compasses, tumbled; compass 0 (external) is mounted at yaw 180\u00b0 with "
              "COMPASS_ORIENT 0 in force. The onboard calibrator (COMPASS_AUTO_ROT 2) is started at 10 s, finds "
              "orientation 4 and re-fits in it (MAG_CAL_REPORT new_orientation 4); the ground station accepts "
              "3 s after the last compass finished, and the vehicle saves COMPASS_ORIENT 4 with the offsets "
              "(PARAM_VALUEs): from then on the mount in force is 4, and the plan must be for it. As in the "
              "real-SITL recordings, the ground station read only the calibration parameters (no COMPASS_EXTERNn, "
              "no COMPASS_AUTO_ROT): only the calibrator's fix says that compass 0 is external",
              extra_rates_hz={191: 5.0, 192: 1.0}, log_sent=True, tail_s=8.0, mounts={0: (4, 0)},
              param_reads=tuple(f"COMPASS_{p}{s}{a}" for s in ("", "2", "3")
                                for p, a in [("OFS", "_X"), ("OFS", "_Y"), ("OFS", "_Z"), ("DIA", "_X"),
                                             ("DIA", "_Y"), ("DIA", "_Z"), ("ODI", "_X"), ("ODI", "_Y"),
                                             ("ODI", "_Z"), ("SCALE", ""), ("ORIENT", ""), ("DEV_ID", "")]),
              events=[Event(10.0, "DO_START_MAG_CAL mask 0 (all), no retry/autosave/reboot",
                            _command(42424, 0, 0, 0, 0, 0)),
                      Event(13.0, "DO_ACCEPT_MAG_CAL mask 0, 3 s after every compass reported",
                            _command(42425, 0, what=_onboard_reports),
                            ready=lambda v: _onboard_finished(v) and v.sim_time_s >= _finished_at(v) + 3.0)]),
    Recording("px4_onboard_sides", "px4", "sides", 60.0, 7,
              "PX4 quad, two magnetometers, held on its six sides in turn (2 s to turn, 8 s turning about the "
              "vertical); PX4's onboard calibration is started at 5 s (PREFLIGHT_CALIBRATION param2 = 1), runs its "
              "[cal] STATUSTEXT protocol to 'calibration done: mag' and saves CAL_MAGn_* into the slot of each "
              "uORB instance (the internal mag moves from slot 1 to slot 0); the MAG_CAL_REPORTs are PX4's "
              "placeholders after the parameter update (SUCCESS, fitness 0). 3 s after it finished a second "
              "calibration is started and cancelled 6 s later (all-zero 241: ACCEPTED, then TEMPORARILY_REJECTED)",
              extra_rates_hz={192: 1.0}, log_sent=True, tail_s=5.0,
              events=[Event(5.0, "PREFLIGHT_CALIBRATION param2=1 (mag)", _command(241, 0, 1, 0, 0, 0, 0, 0)),
                      Event(8.0, "PREFLIGHT_CALIBRATION param2=1 again, 3 s after 'calibration done'",
                            _command(241, 0, 1, 0, 0, 0, 0, 0, what=_px4_saved),
                            ready=lambda v: not v.px4_calibration.running and v.sim_time_s >= _finished_at(v) + 3.0),
                      Event(14.0, "cancel: PREFLIGHT_CALIBRATION all zero, 6 s after the second start",
                            _command(241, 0, 0, 0, 0, 0, 0, 0),
                            ready=lambda v: v.sim_time_s >= _FINISHED_AT[id(v)] + 9.0)]),
    Recording("ardupilot_v32_tumble", "ardupilot", "tumble", 60.0, 8,
              "ArduCopter 3.2.1 (APM:Copter V3.2.1 banner on the parameter request), tumbled: MAVLink 1 frames, "
              "offsets-only parameters (no COMPASS_DIA/ODI/SCALE, one COMPASS_DEV_ID, COMPASS_PRIMARY), no "
              "SET_MESSAGE_INTERVAL or AUTOPILOT_VERSION (both refused UNSUPPORTED; streams asked with "
              "REQUEST_DATA_STREAM); spherical compasses (no soft iron), so the offsets are the whole calibration",
              firmware_version="3.2", log_sent=True, soft_iron="none"),
    Recording("px4_v110_tumble", "px4", "tumble", 60.0, 9,
              "PX4 v1.10.2 (AUTOPILOT_VERSION flight_sw_version 1.10.2 official), two magnetometers, tumbled: no "
              "CAL_MAGn_xODIAG, no CAL_MAGn_PRIO (CAL_MAG_PRIME instead), no power compensation; SCALED_IMU* raw; "
              "the magnetometers have scale errors only (what offsets and scales can hold)",
              firmware_version="1.10", log_sent=True, soft_iron="diagonal"),
    Recording("ardupilot_flight", "ardupilot", "flight", 186.0, 10,
              "ArduCopter flight (the simulator's 'flight' motion): armed on the ground, take-off to 20 m, a 100 m box "
              "at 12 m/s with the nose onto each leg, a figure eight of banked 30 m circles (right, then left), a "
              "climb to 67 m at 8 m/s, a descent at 5 m/s, landing and disarm. Battery current follows thrust "
              "(0.5 A disarmed, ~28 A hover, up to ~60 A in the climb; SYS_STATUS, BATTERY_STATUS), VFR_HUD "
              "throttle, GLOBAL_POSITION_INT moving. Every compass sees motor_mg_per_a × current; COMPASS_MOTCT is "
              "set to 2 at 1 s with COMPASS_MOT 0, so the interference is in the samples uncompensated (the ideal "
              "COMPASS_MOT is in ideal_params)",
              mag_rate_hz=10.0, motor_interference=True, log_sent=True,
              extra_rates_hz={30: 10.0, 33: 5.0, 24: 2.0, 1: 2.0, 147: 2.0, 74: 2.0},
              events=[Event(1.0, "PARAM_SET COMPASS_MOTCT 2 (current), COMPASS_MOT stays 0",
                            _param_set_to("COMPASS_MOTCT", 2.0))]),
    Recording("ardupilot_truncated", "ardupilot", "tumble", 20.0, 3,
              "ArduPilot, 20 s of tumbling, the file cut in the middle of its last frame (a crashed logger)",
              truncate=True),
]


_FINISHED_AT: dict[int, float] = {}


def _finished_at(vehicle: SimVehicle) -> float:
    """Sim time the onboard calibrator was first seen finished (for "3 s after")."""
    return _FINISHED_AT.setdefault(id(vehicle), vehicle.sim_time_s)


def _record(rec: Recording) -> dict[str, Any]:
    truth = generate_truth(rec.autopilot, rec.seed, date=DATE, motor_interference=rec.motor_interference)
    for spec in truth["compasses"]:
        if rec.soft_iron != "full":
            spec["nonorthogonality"] = np.eye(3).tolist()
            spec["soft_iron"] = np.diag(np.diag(spec["soft_iron"])).tolist()
        if rec.soft_iron == "none":
            spec["scale"], spec["soft_iron"] = [1.0, 1.0, 1.0], np.eye(3).tolist()
    truth = complete_truth(truth)
    for index, (mounted, in_force) in rec.mounts.items():
        truth["compasses"][index].update(orientation=mounted, orientation_param=in_force)
    vehicle = SimVehicle(rec.autopilot, seed=rec.seed, truth=truth, motion=rec.motion, speed=SPEED,
                         firmware_version=rec.firmware_version)
    port = vehicle.listen_tcp()
    vehicle.start()
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190,
                                      autoreconnect=False)
    frames: list[bytes] = []
    counts: Counter[str] = Counter()
    done_events: list[dict[str, Any]] = []
    try:
        tlog = open(HERE / f"{rec.name}.tlog", "wb")  # noqa: SIM115 — closed below
        last_boot_ms = 0
        if rec.log_sent:
            conn.mav.set_send_callback(lambda msg: tlog.write(
                struct.pack(">Q", START_EPOCH_US + int(vehicle.sim_time_s * 1e6)) + bytes(msg.get_msgbuf())))

        def pump(until: Callable[[], bool], wall_limit_s: float) -> None:
            nonlocal last_boot_ms
            deadline = time.monotonic() + wall_limit_s
            while not until() and time.monotonic() < deadline:
                msg = conn.recv_msg()
                if msg is None:
                    time.sleep(0.001)
                    continue
                if msg.get_type() == "BAD_DATA":
                    continue
                buf = msg.get_msgbuf()
                stamp = START_EPOCH_US + int(vehicle.sim_time_s * 1e6)
                tlog.write(struct.pack(">Q", stamp) + bytes(buf))
                frames.append(bytes(buf))
                counts[msg.get_type()] += 1
                last_boot_ms = getattr(msg, "time_boot_ms", getattr(msg, "time_usec", last_boot_ms * 1000) // 1000)

        pump(lambda: counts["HEARTBEAT"] > 0, 10.0)
        if rec.log_sent:  # as ground stations do on connect: ask what the autopilot is
            conn.mav.command_long_send(1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0)
        if rec.param_reads is None:
            conn.mav.param_request_list_send(1, 1)
            n_params = len(vehicle.store.listed)
        else:
            for name in rec.param_reads:
                conn.mav.param_request_read_send(1, 1, name.encode(), -1)
            n_params = len(rec.param_reads)
        pump(lambda: counts["PARAM_VALUE"] >= n_params, 20.0)
        if vehicle.personality.set_message_interval:
            for msg_id in MAG_IDS[rec.autopilot]:
                conn.mav.command_long_send(1, 1, 511, 0, msg_id, 1e6 / rec.mag_rate_hz, 0, 0, 0, 0, 0)
            for msg_id, rate in {**OTHER_RATES_HZ, **rec.extra_rates_hz}.items():
                conn.mav.command_long_send(1, 1, 511, 0, msg_id, 1e6 / rate, 0, 0, 0, 0, 0)
        else:  # an old ArduPilot: stream groups (RAW_SENSORS, EXTRA1, POSITION, EXTENDED_STATUS)
            for stream_id, rate in ((1, rec.mag_rate_hz), (10, 10.0), (6, 2.0), (2, 1.0)):
                conn.mav.request_data_stream_send(1, 1, stream_id, int(rate), 1)
        for event in rec.events:
            pump(lambda e=event: vehicle.sim_time_s >= e.at_s and (e.ready is None or e.ready(vehicle)), 120.0)
            info = event.run(vehicle, conn)
            info.update(at_time_boot_ms=last_boot_ms, at_sim_s=round(vehicle.sim_time_s, 3), describe=event.describe)
            done_events.append(info)
        end_s = max(rec.duration_s, vehicle.sim_time_s + rec.tail_s)
        pump(lambda: vehicle.sim_time_s >= end_s, 60.0)
        tlog.close()
    finally:
        conn.close()
        vehicle.stop()
    if rec.truncate:
        path = HERE / f"{rec.name}.tlog"
        data = path.read_bytes()
        path.write_bytes(data[: len(data) - len(frames[-1]) // 2])
    return {"truth": vehicle.truth, "counts": dict(counts), "events": done_events,
            "param_names": set(vehicle.store.values),
            "version": vehicle.personality.version, "mavlink1": vehicle.personality.mavlink1}


def _sidecar(rec: Recording, result: dict[str, Any]) -> dict[str, Any]:
    truth = result["truth"]
    compasses = []
    for c in truth["compasses"]:
        # the ideal parameters this generation has (3.2 has no DIA/ODI/SCALE, PX4 1.10 no ODIAG)
        ideal = {k: v for k, v in c["ideal_params"].items() if k in result["param_names"]}
        mount_param = ("COMPASS_ORIENT" + ("", "2", "3")[c["slot"]] if rec.autopilot == "ardupilot"
                       else f"CAL_MAG{c['slot']}_ROT")
        changes = [e for e in result["events"] if e.get("name") == mount_param]
        in_force = changes[-1]["new"] if changes else c.get("orientation_param", c["orientation"])
        # an accepted onboard result that re-oriented the compass (COMPASS_AUTO_ROT) saved its ORIENT
        for e in result["events"]:
            if e.get("command") == 42425 and rec.autopilot == "ardupilot":
                fixed = [r for r in e.get("onboard_reports", []) if r["compass_id"] == c["slot"]
                         and r["cal_status"] == 4 and r["new_orientation"] != r["old_orientation"]]
                in_force = fixed[-1]["new_orientation"] if fixed else in_force
        if in_force != c["orientation"]:  # the ideal parameters include the right mount rotation
            ideal[mount_param] = float(c["orientation"])
        compasses.append({
            "orientation_in_force": in_force,
            # as the firmware reports it: ArduPilot 3.2 keeps only the first compass's COMPASS_DEV_ID
            "device_id": c["device_id"] if rec.autopilot == "px4" or f"COMPASS_DEV_ID{AP_SUFFIX[c['slot']]}"
            in result["param_names"] else 0, "chip_device_id": c["device_id"],
            "instance": c["instance"], "slot": c["slot"], "name": c["name"],
            "external": c["external"], "orientation": c["orientation"], "fitting_frame": c["fitting_frame"],
            "true_distortion": {k: c[k] for k in ("scale", "nonorthogonality", "soft_iron", "hard_iron_ut",
                                                  "sensor_offset_ut", "noise_std_ut")} | {"combined": c["distortion"]},
            "calibration": c["calibration"], "residual_rotation_deg": c["residual_rotation_deg"],
            "current_params": c["current_params"], "ideal_params": ideal,
            "truth_motor_mg_per_a": c.get("motor_mg_per_a", [0.0, 0.0, 0.0]),
        })
    return {
        "format": "tlog", "file": f"{rec.name}.tlog", "autopilot": rec.autopilot, "description": rec.description,
        # a flight covers too few attitudes for a tumble fit: plain replay is coverage-limited; "flight" says
        # that ``replay --flight`` applies (truth motor_mg_per_a, ideal COMPASS_MOT with COMPASS_MOTCT 2)
        "expect": "truncated" if rec.truncate else ("coverage-limited" if rec.motion in ("yaw", "sides", "flight")
                                                    else "ok"),
        "flight": rec.motion == "flight",
        "truncated_mid_frame": rec.truncate,
        "position": truth["position"], "date": truth["date"], "field_ned_ut": truth["field_ned_ut"],
        "field_strength_ut": truth["field_strength_ut"], "compasses": compasses, "events": result["events"],
        "message_counts": result["counts"],
        "ground_frames_logged": rec.log_sent,
        "firmware": {"version": result["version"], "mavlink1": result["mavlink1"]},
        "made_by": {"script": "recordings/make_recordings.py", "vehicle": "gcs_magcal.sim.SimVehicle",
                    "gcs": "plain pymavlink over TCP", "seed": rec.seed, "motion": rec.motion,
                    "speed": SPEED, "duration_s": rec.duration_s, "mag_rate_hz": rec.mag_rate_hz,
                    "other_rates_hz": {str(k): v for k, v in {**OTHER_RATES_HZ, **rec.extra_rates_hz}.items()},
                    "start_epoch_us": START_EPOCH_US, "truth_date": DATE.isoformat()},
        "truth": truth,
    }


def main(names: list[str]) -> int:
    chosen = [r for r in RECORDINGS if not names or r.name in names]
    if not chosen:
        print(f"unknown recording; choose from {', '.join(r.name for r in RECORDINGS)}", file=sys.stderr)
        return 2
    for rec in chosen:
        result = _record(rec)
        sidecar = _sidecar(rec, result)
        (HERE / f"{rec.name}.json").write_text(json.dumps(sidecar, indent=1) + "\n", encoding="utf-8")
        size = (HERE / f"{rec.name}.tlog").stat().st_size
        print(f"{rec.name}.tlog: {size / 1024:.0f} KiB, {sum(result['counts'].values())} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

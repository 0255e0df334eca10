"""A simulated fleet archive: N vehicles × M logs over weeks, with known events, as real tlogs.

    python -m gcs_magcal.sim.fleet OUT_DIR --vehicles 200 --flights 20 [--seed 0]

Every log is what a ground station records around one flight of a simulated ArduCopter (one
external compass): heartbeat, AUTOPILOT_VERSION (its uid), the whole PARAM_VALUE list (the
calibration in force), SYSTEM_TIME (GPS time), GPS_RAW_INT and GLOBAL_POSITION_INT, ATTITUDE and
RAW_IMU at 10 Hz, SYS_STATUS at 2 Hz. Motion: a pre-flight compass check tumble of
:data:`TUMBLE_S` (disarmed, avionics current) then :data:`HOVER_S` of armed, level hover turning
on the spot while the battery current ramps 8 → 30 A (what the motor interference shows in).

The readings come from the simulator's own chip model (:class:`~gcs_magcal.sim.magnetometer.
Magnetometer`, eq. 3.6) through its ArduPilot compass pipeline (:mod:`~gcs_magcal.sim.
firmware_ardupilot`: OFS, SCALE, DIA/ODI, MOT, int16 mG), framed by pymavlink (MAVLink 2), so
the tool reads them like any tlog. Each vehicle has one of :data:`KINDS`; the events change the
chip (never the log's content otherwise) from one flight on. The truth goes to
``OUT_DIR/truth.json``, never into the logs.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import struct
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.geomag import earth_field
from gcs_magcal.sim import params_ardupilot
from gcs_magcal.sim.firmware_ardupilot import ArduPilotCompasses
from gcs_magcal.sim.frames import quat_from_euler, quat_to_dcm, quat_to_euler
from gcs_magcal.sim.magnetometer import Magnetometer
from gcs_magcal.sim.motion import Tumble
from gcs_magcal.sim.truth import complete_truth, generate_truth, ideal_params

KINDS = ("clean", "step", "drift", "interference", "failing", "recalibrated")
TUMBLE_S = 32.0
HOVER_S = 10.0
MAG_RATE_HZ = 10.0
#: the simulator's tumble (one sweep of the sphere in 80 s) run this much faster: a brisk compass check
TUMBLE_SPEED = 2.5
START = dt.datetime(2026, 3, 2, 8, 0, tzinfo=dt.UTC)
FLIGHT_SPACING_DAYS = 2.0
#: event sizes (µT, µT per flight, mG/A): well beyond a log's σ, as real ones are
STEP_UT = 4.0
DRIFT_UT_PER_FLIGHT = 0.5
INTERFERENCE_MG_PER_A = 12.0
CLEAN_MG_PER_A = 1.0
FAILING_NOISE_FACTOR = 8.0
HOVER_CURRENT_A = (8.0, 30.0)
IDLE_CURRENT_A = 0.5
_TS = struct.Struct(">Q")


@dataclass
class VehiclePlan:
    """One simulated vehicle: its kind and the first flight (0-based) the event applies to."""

    sysid: int
    uid: int
    kind: str
    event_flight: int | None
    seed: int


def plan_fleet(n_vehicles: int, n_flights: int, seed: int = 0) -> list[VehiclePlan]:
    """Vehicle kinds in turn (a third clean); events between the 5th flight and 3 before the end."""
    rng = np.random.default_rng(seed)
    order = ["clean", "step", "clean", "drift", "interference", "clean", "failing", "recalibrated"]
    plans = []
    for i in range(n_vehicles):
        kind = order[i % len(order)]
        first, last = min(4, n_flights - 1), max(min(4, n_flights - 1), n_flights - 4)
        event = None if kind == "clean" else int(rng.integers(first, last + 1))
        plans.append(VehiclePlan(sysid=1 + i % 250, uid=0x5349_4D00_0000_0000 + 1000 * seed + i, kind=kind,
                                 event_flight=event, seed=seed * 100_003 + i))
    return plans


def _chip(plan: VehiclePlan, field_ned_ut: Sequence[float]) -> dict[str, Any]:
    truth = generate_truth("ardupilot", plan.seed, date=START.date())
    spec = dict(truth["compasses"][0])
    spec["current_params"] = {}
    rng = np.random.default_rng(plan.seed + 7)
    direction = rng.normal(size=3)
    spec["motor_mg_per_a"] = (direction / np.linalg.norm(direction) * CLEAN_MG_PER_A).tolist()
    spec["noise_std_ut"] = 0.25
    return complete_truth({"autopilot": "ardupilot", "field_ned_ut": list(field_ned_ut),
                           "compasses": [spec]})["compasses"][0]


def chip_at_flight(plan: VehiclePlan, base: dict[str, Any], flight: int) -> dict[str, Any]:
    """The chip as it is on ``flight``: the base chip changed by the vehicle's event."""
    spec = json.loads(json.dumps(base))
    k = plan.event_flight
    if k is None or flight < k:
        return spec
    axis = np.zeros(3)
    axis[plan.seed % 3] = 1.0 if plan.seed % 2 == 0 else -1.0
    hard = np.asarray(spec["hard_iron_ut"], float)
    if plan.kind == "step":
        spec["hard_iron_ut"] = (hard + STEP_UT * axis).tolist()
    elif plan.kind == "drift":
        spec["hard_iron_ut"] = (hard + DRIFT_UT_PER_FLIGHT * (flight - k + 1) * axis).tolist()
    elif plan.kind == "interference":
        motor = np.asarray(spec["motor_mg_per_a"], float)
        spec["motor_mg_per_a"] = (motor / np.linalg.norm(motor) * INTERFERENCE_MG_PER_A).tolist()
    elif plan.kind == "failing":
        spec["noise_std_ut"] = float(spec["noise_std_ut"]) * FAILING_NOISE_FACTOR
    return spec


def params_in_force(plan: VehiclePlan, base: dict[str, Any], flight: int, field_strength_ut: float
                    ) -> dict[str, float]:
    """The calibration the vehicle flies with: the ideal one of its first day (COMPASS_MOT left
    zero, as most vehicles fly); a "recalibrated" vehicle starts with a stale one (offsets off by
    ~8 µT) and is calibrated right on its event flight."""
    spec = json.loads(json.dumps(base))
    spec["motor_mg_per_a"] = [0.0, 0.0, 0.0]
    params = ideal_params("ardupilot", spec, field_strength_ut)
    if plan.kind == "recalibrated" and (plan.event_flight is None or flight < plan.event_flight):
        for i, ax in enumerate("XYZ"):
            params[f"COMPASS_OFS_{ax}"] += (60.0, -50.0, 40.0)[i]
    return {k: float(np.float32(v)) for k, v in params.items()}


class _Writer:
    def __init__(self, path: Path, sysid: int) -> None:
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self._mav.robust_parsing = True

    def write(self, t_us: int, msg: Any) -> None:
        self._file.write(_TS.pack(t_us) + msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256

    def close(self) -> None:
        self._file.close()


_MAG_MESSAGES = (mavlink.MAVLink_raw_imu_message, mavlink.MAVLink_scaled_imu2_message,
                 mavlink.MAVLink_scaled_imu3_message)
_EXTERNAL = ("COMPASS_EXTERNAL", "COMPASS_EXTERN2", "COMPASS_EXTERN3")


def write_log(path: Path, plan: VehiclePlan, specs: Sequence[dict[str, Any]], params: dict[str, float],
              start: dt.datetime, field_ned_ut: np.ndarray, position: tuple[float, float, float],
              seed: int, *, tumble_s: float = TUMBLE_S, hover_s: float = HOVER_S,
              rate_hz: float = MAG_RATE_HZ) -> None:
    """One flight's tlog (see the module docstring): up to three compasses (RAW_IMU, SCALED_IMU2,
    SCALED_IMU3) at ``rate_hz``, ATTITUDE at 10 Hz at most, ``tumble_s`` of tumble then
    ``hover_s`` of hover."""
    rng = np.random.default_rng(seed)
    store = params_ardupilot.new_store(None)
    boot: dict[str, float] = {"COMPASS_MOTCT": 2}
    for k, spec in enumerate(specs):
        sfx = ("", "2", "3")[k]
        boot.update({f"COMPASS_DEV_ID{sfx}": spec["device_id"], f"COMPASS_PRIO{k + 1}_ID": spec["device_id"],
                     _EXTERNAL[k]: 1, f"COMPASS_ORIENT{sfx}": spec["orientation"]})
    store.set_initial({**boot, **{k: v for k, v in params.items() if k in store}})
    mags = [Magnetometer(spec, rng) for spec in specs]
    compasses = ArduPilotCompasses(store, mags)
    compasses.boot()
    epoch_us = int(start.timestamp() * 1e6)
    boot_us = 60_000_000 + int(rng.integers(0, 10_000_000))  # the vehicle was on for a minute
    lat, lon, alt = position
    out = _Writer(path, plan.sysid)
    t_us = epoch_us

    def heartbeat(armed: bool) -> Any:
        flag = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 81 | flag, 0, mavlink.MAV_STATE_ACTIVE if armed else
                                                 mavlink.MAV_STATE_STANDBY, 3)

    out.write(t_us, heartbeat(False))
    out.write(t_us, mavlink.MAVLink_autopilot_version_message(
        0xFFFF, (4 << 24) | (5 << 16) | (7 << 8) | 255, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5741,
        plan.uid, list(plan.uid.to_bytes(8, "little")) + [0] * 10))
    for index, name in enumerate(store.listed):
        t_us += 200
        out.write(t_us, params_ardupilot.param_value(store, name, index))
    tumble = Tumble()
    n = int((tumble_s + hover_s) * rate_hz)
    per_second = max(1, round(rate_hz))
    attitude_every = max(1, round(rate_hz / 10.0))
    for i in range(n):
        t_s = i / rate_hz
        now_us = t_us + int(t_s * 1e6)
        vehicle_us = boot_us + int(t_s * 1e6)
        hover = t_s >= tumble_s
        if hover:
            into = (t_s - tumble_s) / hover_s
            q = quat_from_euler(0.02 * math.sin(3 * t_s), 0.02 * math.cos(2 * t_s), math.radians(36.0 * t_s))
            current = HOVER_CURRENT_A[0] + (HOVER_CURRENT_A[1] - HOVER_CURRENT_A[0]) * into
        else:
            q = tumble.attitude(TUMBLE_SPEED * t_s)
            current = IDLE_CURRENT_A
        if i % per_second == 0:
            out.write(now_us, heartbeat(hover))
            out.write(now_us, mavlink.MAVLink_system_time_message(now_us, vehicle_us // 1000))
            out.write(now_us, mavlink.MAVLink_gps_raw_int_message(
                vehicle_us, 3, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 80, 120, 0, 0, 14))
            rel = 0.5 if hover else 0.0  # hovering low, on the spot: not a flight
            out.write(now_us, mavlink.MAVLink_global_position_int_message(
                vehicle_us // 1000, int(lat * 1e7), int(lon * 1e7), int((alt + rel) * 1000), int(rel * 1000),
                0, 0, 0, 0))
        if i % max(1, per_second // 2) == 0:
            sensors = 0x2F | mavlink.MAV_SYS_STATUS_SENSOR_GPS
            out.write(now_us, mavlink.MAVLink_sys_status_message(sensors, sensors, sensors, 150,
                                                                 int(12600 - 20 * current), int(current * 100), 80,
                                                                 0, 0, 0, 0, 0, 0))
        if i % attitude_every == 0:
            roll, pitch, yaw = quat_to_euler(q)
            out.write(now_us, mavlink.MAVLink_attitude_message(vehicle_us // 1000, roll, pitch, yaw, 0.0, 0.0, 0.0))
        field_body = quat_to_dcm(q).T @ field_ned_ut
        for k, mag in enumerate(mags):
            mg = compasses.streamed(k, mag.read(field_body, current), current)
            if k == 0:
                msg = _MAG_MESSAGES[0](vehicle_us, 0, 0, -1000, 0, 0, 0, *mg, 0, 3500)
            else:
                msg = _MAG_MESSAGES[k](vehicle_us // 1000, 0, 0, -1000, 0, 0, 0, *mg, 3500)
            out.write(now_us + 500, msg)
    out.close()


def write_archive(root: Path, n_vehicles: int, n_flights: int, seed: int = 0,
                  position: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
                  part: tuple[int, int] = (0, 1)) -> dict[str, Any]:
    """Write the archive under ``root/<vehicle>/flight_NN.tlog`` and ``root/truth.json``; returns
    the truth: per vehicle its kind, the event's flight and date, and every log's true offset
    (body frame, µT, what a fresh fit should find). ``part`` (k, n): only every n-th vehicle
    from the k-th (n writers in parallel, each into its own ``root``)."""
    root.mkdir(parents=True, exist_ok=True)
    field = earth_field(position[0], position[1], position[2], START.date())
    strength = float(np.linalg.norm(field.ned_ut))
    truth: dict[str, Any] = {"field_ned_ut": field.ned_ut.tolist(), "tumble_s": TUMBLE_S, "hover_s": HOVER_S,
                             "vehicles": []}
    for plan in plan_fleet(n_vehicles, n_flights, seed)[part[0]::part[1]]:
        name = f"vehicle_{plan.uid & 0xFFFFFF:06d}"
        base = _chip(plan, field.ned_ut)
        logs = []
        for flight in range(n_flights):
            when = START + dt.timedelta(days=FLIGHT_SPACING_DAYS * flight, hours=float(plan.seed % 7))
            spec = chip_at_flight(plan, base, flight)
            params = params_in_force(plan, base, flight, strength)
            path = root / name / f"flight_{flight:02d}.tlog"
            path.parent.mkdir(parents=True, exist_ok=True)
            write_log(path, plan, [spec], params, when, field.ned_ut, position, seed=plan.seed * 1000 + flight)
            offset = Magnetometer(spec, np.random.default_rng(0)).calibration("body", strength).offset
            logs.append({"log": str(path.relative_to(root)), "time": when.isoformat(),
                         "offset_ut": offset.tolist(), "motor_mg_per_a": spec["motor_mg_per_a"],
                         "noise_std_ut": spec["noise_std_ut"]})
        event_time = logs[plan.event_flight]["time"] if plan.event_flight is not None else None
        truth["vehicles"].append({"name": name, "sysid": plan.sysid, "uid": plan.uid, "kind": plan.kind,
                                  "event_flight": plan.event_flight, "event_time": event_time, "logs": logs})
    (root / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    return truth


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gcs_magcal.sim.fleet", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the archive's folder (created)")
    parser.add_argument("--vehicles", type=int, default=16)
    parser.add_argument("--flights", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    truth = write_archive(args.out, args.vehicles, args.flights, args.seed)
    logs = sum(len(v["logs"]) for v in truth["vehicles"])
    print(f"wrote {logs} logs of {len(truth['vehicles'])} vehicles to {args.out}; truth in "
          f"{args.out / 'truth.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

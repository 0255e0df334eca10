"""Trimmed copies of the ArduPilot SITL flight tlogs for the flight tests.

    python recordings/make_flight_trim.py /work/shared/datasets/ardupilot-sitl/flight_box_A.tlog

Keeps, record for record (8-byte timestamp + the frame as sent), only what a flight fit reads:
HEARTBEAT, PARAM_VALUE (without the simulator's SIM_* truth), RAW_IMU, ATTITUDE, SYS_STATUS,
BATTERY_STATUS, VFR_HUD, GLOBAL_POSITION_INT, GPS_RAW_INT, SYSTEM_TIME, AUTOPILOT_VERSION,
STATUSTEXT. SIMSTATE (the true attitude), SCALED_IMU2/3 and the rest are left out. Writes
``flight_box_X_trim.tlog`` next to this script and a JSON with the ideal parameters.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

KEEP = {"HEARTBEAT", "PARAM_VALUE", "RAW_IMU", "ATTITUDE", "SYS_STATUS", "BATTERY_STATUS", "VFR_HUD",
        "GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYSTEM_TIME", "AUTOPILOT_VERSION", "STATUSTEXT"}


def trim(src: Path, dst: Path) -> int:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(src), dialect="ardupilotmega")
    kept = 0
    with open(dst, "wb") as out:
        while True:
            msg = conn.recv_match()
            if msg is None:
                break
            if msg.get_type() not in KEEP or msg.get_srcSystem() != 1:
                continue
            if msg.get_type() == "PARAM_VALUE" and msg.param_id.startswith("SIM_"):
                continue
            out.write(struct.pack(">Q", round(msg._timestamp * 1e6)) + msg.get_msgbuf())
            kept += 1
    return kept


def main() -> None:
    src = Path(sys.argv[1])
    here = Path(__file__).resolve().parent
    dst = here / f"{src.stem}_trim.tlog"
    n = trim(src, dst)
    truth = json.loads(src.with_suffix(".json").read_text())
    tr = truth["truth"]
    ideal = {"COMPASS_OFS": [tr["SIM_MAG1_SCALING"] * tr[f"SIM_MAG1_OFS_{a}"] for a in "XYZ"],
             "COMPASS_DIA": [tr[f"SIM_MAG1_DIA_{a}"] / tr["SIM_MAG1_SCALING"] for a in "XYZ"],
             "COMPASS_ODI": [tr[f"SIM_MAG1_ODI_{a}"] / tr["SIM_MAG1_SCALING"] for a in "XYZ"],
             "COMPASS_MOT": [-tr[f"SIM_MAG_MOT_{a}"] for a in "XYZ"]}
    (here / f"{src.stem}_trim.json").write_text(json.dumps({
        "source": f"shared/datasets/ardupilot-sitl/{src.name} (gcs_magcal team's SITL flight, free to use)",
        "records": n, "ideal_compass1": ideal,
        "calibration_in_force": {k: v for k, v in truth["calibration_in_force_at_start"].items()
                                 if k.startswith("COMPASS_") and k[-1] in "XYZ" and "OFS" in k},
        "notes": "ideal COMPASS_OFS = SIM_MAG1_SCALING * SIM_MAG1_OFS, COMPASS_SCALE * M = E / SCALING, "
                 "COMPASS_MOT = -SIM_MAG_MOT (README flight section)"}, indent=1) + "\n")
    print(f"{dst}: {n} records, {dst.stat().st_size} bytes")


if __name__ == "__main__":
    main()

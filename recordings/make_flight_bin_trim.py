"""A trimmed copy of an ArduPilot SITL flight's DataFlash log for the flight tests.

    python recordings/make_flight_bin_trim.py /work/shared/datasets/ardupilot-sitl/flight_box_A.bin

Keeps, record for record (the bytes as logged), only what a flight fit reads: the format rows
(FMT, FMTU, UNIT, MULT), PARM (without the simulator's SIM_* truth), MAG, ATT, BAT, CTUN, POS,
GPS, IMU, MSG, VER. SIM (the true attitude) and the rest are left out. Writes
``flight_box_X_dataflash_trim.bin`` next to this script (its JSON sidecar, with the ideal
parameters, is written by hand from the tlog trim's: ``make_flight_trim.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

KEEP = {"FMT", "FMTU", "UNIT", "MULT", "PARM", "MAG", "ATT", "BAT", "CTUN", "POS", "GPS", "IMU", "MSG", "VER"}


def trim(src: Path, dst: Path) -> int:
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(src))
    kept = 0
    with open(dst, "wb") as out:
        while (msg := log.recv_msg()) is not None:
            kind = msg.get_type()
            if kind not in KEEP or (kind == "PARM" and msg.Name.startswith("SIM_")):
                continue
            out.write(msg.get_msgbuf())
            kept += 1
    return kept


if __name__ == "__main__":
    src = Path(sys.argv[1])
    dst = Path(__file__).resolve().parent / f"{src.stem}_dataflash_trim.bin"
    print(f"{trim(src, dst)} records → {dst} ({dst.stat().st_size} bytes)")

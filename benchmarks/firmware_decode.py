"""MagDecoder throughput: parsed MAVLink magnetometer messages → un-applied samples per second.

Run: python benchmarks/firmware_decode.py  (writes benchmarks/results/firmware_decode.md)
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.firmware import MagDecoder, get_firmware

N = 60_000


def _messages(autopilot: str) -> list:
    rng = np.random.default_rng(0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    frames = bytearray()
    for k in range(N):
        x, y, z = (int(v) for v in rng.normal(size=3) * 400)
        which = k % 3
        if autopilot == "ardupilot" and which == 0:
            msg = mavlink.MAVLink_raw_imu_message(k * 20_000, 0, 0, 1000, 0, 0, 0, x, y, z, 0, 0)
        else:
            cls = (mavlink.MAVLink_scaled_imu_message, mavlink.MAVLink_scaled_imu2_message,
                   mavlink.MAVLink_scaled_imu3_message)[which]
            msg = cls(k * 20, 0, 0, 1000, 0, 0, 0, x, y, z, 0)
        frames += msg.pack(mav)
    return parser.parse_buffer(bytes(frames))


def _params() -> dict[str, float]:
    p: dict[str, float] = {"COMPASS_MOTCT": 0}
    for sfx in ("", "2", "3"):
        p.update({f"COMPASS_OFS{sfx}_{a}": v for a, v in zip("XYZ", (120.0, -40.0, 300.0), strict=True)})
        p.update({f"COMPASS_DIA{sfx}_{a}": v for a, v in zip("XYZ", (1.02, 0.97, 1.01), strict=True)})
        p.update({f"COMPASS_ODI{sfx}_{a}": v for a, v in zip("XYZ", (0.01, -0.02, 0.005), strict=True)})
        p[f"COMPASS_SCALE{sfx}"] = 1.05
    return p


def main() -> None:
    rows = []
    for autopilot in ("ardupilot", "px4"):
        msgs = _messages(autopilot)
        decoder = MagDecoder(get_firmware(autopilot), _params() if autopilot == "ardupilot" else {})
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            n = sum(1 for m in msgs if decoder.decode(m) is not None)
            best = min(best, time.perf_counter() - t0)
        assert n == len(msgs)
        rows.append((autopilot, len(msgs), len(msgs) / best, best / len(msgs) * 1e6))
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    out = [
        "# MagDecoder throughput", "",
        "Command: `python benchmarks/firmware_decode.py`", "",
        f"Machine: `{' '.join(platform.uname()[i] for i in (0, 2, 4))}`, {os.cpu_count()} CPUs, {cpu}, "
        f"Python {platform.python_version()}, {dt.date.today().isoformat()}", "",
        "Parsed pymavlink messages (RAW_IMU/SCALED_IMU2/SCALED_IMU3 for ArduPilot with a full "
        "OFS/DIA/ODI/SCALE calibration in force; SCALED_IMU/2/3 for PX4) through `MagDecoder.decode` "
        "(best of 3).", "",
        "| firmware | messages | samples/s | µs/sample |", "|---|---|---|---|",
        *(f"| {a} | {n} | {rate:,.0f} | {us:.1f} |" for a, n, rate, us in rows),
    ]
    path = Path(__file__).resolve().parent / "results" / "firmware_decode.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(out) + "\n")
    print("\n".join(out))


if __name__ == "__main__":
    main()

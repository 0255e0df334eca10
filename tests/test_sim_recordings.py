"""The committed tlog recordings of the simulated vehicle agree with their JSON sidecars."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

RECORDINGS = Path(__file__).resolve().parent.parent / "recordings"
NAMES = ["ardupilot_3compass_tumble", "px4_2compass_tumble", "ardupilot_yaw_heavy", "ardupilot_disturbance",
         "ardupilot_truncated"]


def _read(name: str) -> tuple[list[tuple[int, object]], int]:
    """(timestamp µs, message) per complete record, and the count of bytes left over at the end."""
    data = (RECORDINGS / f"{name}.tlog").read_bytes()
    parser = mav.MAVLink(None)
    out, pos = [], 0
    while pos + 8 + 12 <= len(data):
        stamp = struct.unpack(">Q", data[pos:pos + 8])[0]
        assert data[pos + 8] == 0xFD  # MAVLink 2
        length = 12 + data[pos + 9] + (13 if data[pos + 10] & 1 else 0)
        if pos + 8 + length > len(data):
            break
        out.append((stamp, parser.decode(bytearray(data[pos + 8:pos + 8 + length]))))
        pos += 8 + length
    return out, len(data) - pos


@pytest.mark.parametrize("name", NAMES)
def test_recording_is_small_and_described(name):
    assert (RECORDINGS / f"{name}.tlog").stat().st_size < 1_000_000
    side = json.loads((RECORDINGS / f"{name}.json").read_text())
    assert side["file"] == f"{name}.tlog" and side["autopilot"] in ("ardupilot", "px4")
    for c in side["compasses"]:
        assert {"true_distortion", "calibration", "current_params", "ideal_params", "device_id"} <= set(c)
    records, leftover = _read(name)
    assert (leftover > 0) == side["truncated_mid_frame"]
    stamps = [s for s, _ in records]
    assert stamps == sorted(stamps)
    kinds = {m.get_type() for _, m in records}
    assert {"HEARTBEAT", "PARAM_VALUE", "ATTITUDE"} <= kinds
    mags = {"ardupilot": {"RAW_IMU", "SCALED_IMU2", "SCALED_IMU3"}, "px4": {"SCALED_IMU", "SCALED_IMU2"}}
    assert mags[side["autopilot"]] <= kinds


def test_ardupilot_recording_starts_with_the_list_and_changes_a_compass_param_mid_session():
    records, _ = _read("ardupilot_3compass_tumble")
    side = json.loads((RECORDINGS / "ardupilot_3compass_tumble.json").read_text())
    first_mag = next(i for i, (_, m) in enumerate(records) if m.get_type() == "RAW_IMU")
    listed = {m.param_id for _, m in records[:first_mag] if m.get_type() == "PARAM_VALUE"}
    assert len(listed) > 300 and "COMPASS_OFS_X" in listed
    event = side["events"][0]
    echoes = [(i, m) for i, (_, m) in enumerate(records)
              if m.get_type() == "PARAM_VALUE" and m.param_id == "COMPASS_OFS_X" and m.param_index == 65535]
    assert len(echoes) == 1 and np.isclose(echoes[0][1].param_value, event["new"])
    i = echoes[0][0]  # mid-session: plenty of samples under each calibration
    assert sum(m.get_type() == "RAW_IMU" for _, m in records[:i]) > 500
    assert sum(m.get_type() == "RAW_IMU" for _, m in records[i:]) > 500

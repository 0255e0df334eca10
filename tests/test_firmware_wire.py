"""Test helpers: real pymavlink framing for firmware tests (no mocks)."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink


def over_the_wire(msg: Any, src_system: int = 1, src_component: int = 1) -> Any:
    """Pack ``msg`` into a MAVLink 2 frame and parse it back, as a link would deliver it."""
    mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
    frame = msg.pack(mav)
    parser = mavlink.MAVLink(None)
    parsed = parser.parse_buffer(frame)
    assert parsed and len(parsed) == 1
    return parsed[0]


def raw_imu(time_usec: int, mag_mg: Any) -> Any:
    x, y, z = (int(v) for v in mag_mg)
    return over_the_wire(mavlink.MAVLink_raw_imu_message(time_usec, 0, 0, 1000, 0, 0, 0, x, y, z, 0, 0))


def scaled_imu(which: int, time_boot_ms: int, mag_mg: Any) -> Any:
    x, y, z = (int(v) for v in mag_mg)
    cls = {1: mavlink.MAVLink_scaled_imu_message, 2: mavlink.MAVLink_scaled_imu2_message,
           3: mavlink.MAVLink_scaled_imu3_message}[which]
    return over_the_wire(cls(time_boot_ms, 0, 0, 1000, 0, 0, 0, x, y, z, 0))


def param_value(name: str, value: float, param_type: int = 9) -> Any:
    return over_the_wire(mavlink.MAVLink_param_value_message(name.encode(), value, param_type, 900, 65535))


def param_set(name: str, value: float, param_type: int = 9) -> Any:
    return over_the_wire(mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, param_type), 255, 190)


def test_helpers_produce_parsed_frames():
    msg = raw_imu(1_000_000, (-3000, 250, 32767))
    assert msg.get_type() == "RAW_IMU" and (msg.xmag, msg.ymag, msg.zmag) == (-3000, 250, 32767)
    assert param_value("COMPASS_OFS_X", 12.5).param_id == "COMPASS_OFS_X"

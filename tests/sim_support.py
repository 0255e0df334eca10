"""Shared helpers for the simulated-vehicle tests: a plain pymavlink ground station."""

from __future__ import annotations

import math
import os
import struct
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from gcs_magcal.sim import SimVehicle

#: field in NED that a vehicle held by motion "still" (level, yaw 30°) sees as (20, 0, 45) µT in body axes
STILL_BODY_FIELD_NED_UT = [20.0 * math.cos(math.radians(30.0)), 20.0 * math.sin(math.radians(30.0)), 45.0]


def gcs(url: str) -> Any:
    return mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="ardupilotmega",
                                      autoreconnect=False)


@contextmanager
def connected(autopilot: str = "ardupilot", **kw: Any) -> Iterator[tuple[SimVehicle, Any]]:
    """A started vehicle on a fresh TCP port and a pymavlink connection that heard its heartbeat."""
    vehicle = SimVehicle(autopilot, **kw)
    port = vehicle.listen_tcp()
    vehicle.start()
    conn = gcs(f"tcp:127.0.0.1:{port}")
    try:
        assert conn.wait_heartbeat(timeout=5) is not None
        yield vehicle, conn
    finally:
        conn.close()
        vehicle.stop()


def recv(conn: Any, kind: str | list[str], timeout_s: float = 3.0,
         cond: Callable[[Any], bool] | None = None) -> Any:
    """First message of that type (and condition) within timeout_s of wall time, else None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=kind, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
        if msg is not None and (cond is None or cond(msg)):
            return msg
    return None


def collect(conn: Any, kind: str | list[str], wall_s: float) -> list[Any]:
    out = []
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=kind, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
        if msg is not None:
            out.append(msg)
    return out


def set_interval(conn: Any, msg_id: int, rate_hz: float) -> int | None:
    """MAV_CMD_SET_MESSAGE_INTERVAL; returns the COMMAND_ACK result."""
    conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                               1e6 / rate_hz if rate_hz > 0 else -1, 0, 0, 0, 0, 0)
    ack = recv(conn, "COMMAND_ACK", cond=lambda m: m.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
    return None if ack is None else ack.result


def command(conn: Any, cmd: int, *params: float, timeout_s: float = 3.0) -> int | None:
    """COMMAND_LONG (params 1..7, missing ones 0); returns the first COMMAND_ACK's result."""
    p = [*params, *[0.0] * (7 - len(params))]
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    ack = recv(conn, "COMMAND_ACK", timeout_s, cond=lambda m: m.command == cmd)
    return None if ack is None else ack.result


def param_set(conn: Any, name: str, value: float, ptype: int = mavutil.mavlink.MAV_PARAM_TYPE_REAL32) -> None:
    conn.mav.param_set_send(1, 1, name.encode(), value, ptype)


def int32_bytewise(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


def bytewise_int32(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def wait_param(conn: Any, name: str, timeout_s: float = 3.0) -> Any:
    return recv(conn, "PARAM_VALUE", timeout_s, cond=lambda m: m.param_id == name)

"""The live side of flight mode (``calibrate --flight``): the vehicle state during the flight,
when collecting ends, and the wait for disarm before anything is written.

:class:`FlightWatch` follows the messages the flight fit needs besides the compasses and the
attitude (which the session keeps itself): battery current (BATTERY_STATUS of battery 0, else
SYS_STATUS), throttle (VFR_HUD), height above the take-off point (GLOBAL_POSITION_INT
``relative_alt``), the GPS fix (GPS_RAW_INT), the body rates (ATTITUDE / ATTITUDE_QUATERNION
``rollspeed`` … : the gyros' heading change) and the armed flag (the autopilot's HEARTBEAT
``base_mode`` bit 128). A message that carries no boot time gets the vehicle time of the latest
one that did (the magnetometer stream's, at most a sample interval old; the fit finds the motor
input's remaining delay itself, :func:`gcs_magcal.fit.pairing.fit_with_lag`). :meth:`state`
returns them as the :class:`~gcs_magcal.session.flight.VehicleState` that ``replay --flight``
reads from a log, so the live fit is the same code. The coach (:mod:`gcs_magcal.coach.flight`)
sees the airborne attitudes and motor input as they arrive.

Collecting ends when the coach says the flight has what the fit needs, or when the vehicle has
flown and is disarmed again (landed). Writing waits for disarm (:func:`wait_for_disarm`):
ArduPilot and PX4 accept parameter writes while armed, but a compass calibration changing in
flight can yank the heading of a vehicle in the air.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from gcs_magcal.attitude import q_from_euler
from gcs_magcal.coach.flight import MIN_HEIGHT_M, FlightCoach
from gcs_magcal.firmware import is_autopilot_heartbeat
from gcs_magcal.fit.pairing import Series
from gcs_magcal.session.flight import VehicleState, _series

#: streams the flight fit needs besides the magnetometers, with the rate asked for (Hz)
FLIGHT_STREAM_RATES_HZ = {"SYS_STATUS": (1, 10.0), "BATTERY_STATUS": (147, 10.0), "VFR_HUD": (74, 10.0),
                          "GLOBAL_POSITION_INT": (33, 5.0), "ATTITUDE": (30, 10.0)}
#: message types the session subscribes to in flight mode besides its own
FLIGHT_TYPES = frozenset(FLIGHT_STREAM_RATES_HZ) | {"GPS_RAW_INT", "HEARTBEAT"}
_MAV_MODE_FLAG_SAFETY_ARMED = 128


def motor_kind_in_force(firmware_name: str, params: dict[str, float]) -> str:
    """What the coach watches: the throttle when the firmware's compensation type is throttle
    (COMPASS_MOTCT / CAL_MAG_COMP_TYP 1), else the battery current."""
    typ = params.get("COMPASS_MOTCT" if firmware_name == "ardupilot" else "CAL_MAG_COMP_TYP")
    return "throttle" if int(typ or 0) == 1 else "current"


class FlightWatch:
    """The flight's vehicle state, live (see the module docstring)."""

    def __init__(self, firmware_name: str, params: dict[str, float]) -> None:
        self.coach = FlightCoach(motor_kind_in_force(firmware_name, params))
        self.armed: bool | None = None
        self.flew = False  # was airborne at least once
        self._rows: dict[str, list[tuple[float, float]]] = {k: [] for k in
                                                           ("battery", "sys_status", "throttle", "height", "gps",
                                                            "armed")}
        self._rates: list[tuple[float, float, float, float]] = []  # time, p, q, r (rad/s)
        self._ground_m: float | None = None  # lowest relative_alt seen: the take-off point
        self._height_m: float | None = None
        self._quaternions = False  # ATTITUDE_QUATERNION arrives: ATTITUDE's Euler angles are not needed

    @property
    def airborne(self) -> bool:
        return bool(self.armed) and self._height_m is not None and self._height_m >= MIN_HEIGHT_M

    def observe(self, msg: Any, time_us: int | None) -> None:
        """One message from the vehicle; ``time_us`` its latest vehicle time (µs since boot)."""
        kind = msg.get_type()
        t = None if time_us is None else time_us * 1e-6
        if kind == "HEARTBEAT":
            if is_autopilot_heartbeat(msg):
                self.armed = bool(msg.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)
                self.flew = self.flew or self.airborne
                if t is not None:
                    self._rows["armed"].append((t, float(self.armed)))
            return
        if kind in ("GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION"):
            t = msg.time_boot_ms * 1e-3
        if t is None:
            return
        if kind == "GLOBAL_POSITION_INT":
            rel = msg.relative_alt * 1e-3
            self._ground_m = rel if self._ground_m is None else min(self._ground_m, rel)
            self._height_m = rel - self._ground_m
            self._rows["height"].append((t, rel))
            self.flew = self.flew or self.airborne
        elif kind == "ATTITUDE_QUATERNION":
            if not self._quaternions:  # from now on the rates come from here
                self._quaternions, self._rates = True, []
            self.coach.observe_attitude(t, (msg.q1, msg.q2, msg.q3, msg.q4), self.airborne)
            self._rates.append((t, msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        elif kind == "ATTITUDE" and not self._quaternions:
            self.coach.observe_attitude(t, q_from_euler(msg.roll, msg.pitch, msg.yaw), self.airborne)
            self._rates.append((t, msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        elif kind == "BATTERY_STATUS" and msg.id == 0 and msg.current_battery >= 0:
            self._motor("battery", t, msg.current_battery * 0.01)
        elif kind == "SYS_STATUS" and msg.current_battery >= 0:
            self._motor("sys_status", t, msg.current_battery * 0.01)
        elif kind == "VFR_HUD":
            self._motor("throttle", t, msg.throttle / 100.0)
        elif kind == "GPS_RAW_INT":
            self._rows["gps"].append((t, float(msg.fix_type >= 3)))

    def _motor(self, key: str, t: float, value: float) -> None:
        self._rows[key].append((t, value))
        watched = "throttle" if self.coach.motor_kind == "throttle" else (
            "battery" if self._rows["battery"] else "sys_status")
        if key == watched:
            self.coach.observe_motor(t, value, self.airborne)

    def stop_reason(self, field_ned_ut: Any = None) -> str | None:
        """Why collecting should end now (None: keep collecting); ``field_ned_ut``: the session's
        field, which the coach's coverage rule counts in, as the gate does."""
        if self.flew and self.armed is False:
            return "the vehicle landed and disarmed"
        if self.airborne and not self.coach.missing(field_ned_ut):
            return "the flight has every heading, both banks and the motor change the fit needs"
        return None

    def state(self) -> VehicleState:
        """Everything followed so far, as ``replay --flight`` reads it from a log."""
        rows = self._rows
        current = rows["battery"] or rows["sys_status"]
        rates = None
        if self._rates:
            a = np.asarray(self._rates, dtype=float)
            rates = Series.of(a[:, 0], a[:, 1:])
        return VehicleState(_series(current), _series(rows["throttle"]), _series(rows["height"]),
                            _series(rows["gps"]), _series(rows["armed"]), rates)


def wait_for_disarm(link: Any, say: Callable[[str], None], poll_s: float = 3.0) -> None:
    """Return once the vehicle's HEARTBEAT says disarmed; until then say so and keep waiting
    (Ctrl-C interrupts: nothing has been written)."""
    from gcs_magcal.upload.armed import vehicle_armed

    armed = vehicle_armed(link, timeout_s=poll_s)
    if armed is False:
        return
    said_silent = False
    say("waiting for disarm to write … (land and disarm; Ctrl-C leaves the vehicle untouched)")
    while True:
        armed = vehicle_armed(link, timeout_s=poll_s)
        if armed is False:
            say("the vehicle is disarmed")
            return
        if armed is None and not said_silent:
            say("no heartbeat from the vehicle; still waiting for disarm to write …")
        said_silent = armed is None


"""Telemetry messages built from one instant of the simulated vehicle's state.

Units as the MAVLink common definitions and the firmwares send them: ATTITUDE rad and rad/s,
ATTITUDE_QUATERNION [w, x, y, z], GLOBAL_POSITION_INT / GPS_RAW_INT degE7 and mm (velocities
cm/s), RAW_IMU / SCALED_IMU* accelerations mG, rates mrad/s, mag mG (int16), HIGHRES_IMU SI and
gauss, SYS_STATUS / BATTERY_STATUS current cA (10 mA) and voltage mV, VFR_HUD m, m/s, throttle %.
Accelerometers read the specific force a − g in body axes: at rest, level, z ≈ −1000 mG.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.sim.frames import quat_to_dcm, quat_to_euler

GRAVITY_M_S2 = 9.80665
BATTERY_VOLTAGE_MV = 12600
BATTERY_SAG_MV_PER_A = 20.0  # internal resistance of a 3S pack
BATTERY_CAPACITY_MAH = 5200.0


@dataclass
class State:
    """The vehicle at one sim instant."""

    time_boot_us: int
    q: NDArray[np.float64]
    rate_rad_s: NDArray[np.float64]
    lat_deg: float
    lon_deg: float
    alt_m: float
    velocity_ned_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    accel_ned_m_s2: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    relative_alt_m: float = 0.0
    throttle: float = 0.0  # 0..1
    current_a: float = 0.5  # battery current; a disarmed vehicle draws the avionics' 0.5 A
    consumed_mah: float = 0.0

    @property
    def voltage_mv(self) -> int:
        return int(BATTERY_VOLTAGE_MV - BATTERY_SAG_MV_PER_A * self.current_a)

    @property
    def remaining_pct(self) -> int:
        return max(0, int(100 - 100 * self.consumed_mah / BATTERY_CAPACITY_MAH))

    @property
    def time_boot_ms(self) -> int:
        return self.time_boot_us // 1000

    def accel_mg(self) -> NDArray[np.float64]:
        specific_force = np.asarray(self.accel_ned_m_s2) - np.array([0.0, 0.0, GRAVITY_M_S2])
        return quat_to_dcm(self.q).T @ specific_force * (1000.0 / GRAVITY_M_S2)


def _int16(values: NDArray[np.float64]) -> list[int]:
    return [int(np.clip(np.trunc(v), -32767, 32767)) for v in values]


def attitude(s: State) -> mavlink.MAVLink_message:
    roll, pitch, yaw = quat_to_euler(s.q)
    return mavlink.MAVLink_attitude_message(s.time_boot_ms, roll, pitch, yaw, *map(float, s.rate_rad_s))


def attitude_quaternion(s: State) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_attitude_quaternion_message(s.time_boot_ms, *map(float, s.q), *map(float, s.rate_rad_s))


def _heading_deg(s: State) -> float:
    return math.degrees(quat_to_euler(s.q)[2]) % 360.0


def _ground(s: State) -> tuple[float, float]:
    """Ground speed (m/s) and course over ground (degrees)."""
    vn, ve, _ = s.velocity_ned_m_s
    return math.hypot(vn, ve), math.degrees(math.atan2(ve, vn)) % 360.0


def global_position_int(s: State) -> mavlink.MAVLink_message:
    vn, ve, vd = (int(v * 100) for v in s.velocity_ned_m_s)
    return mavlink.MAVLink_global_position_int_message(s.time_boot_ms, int(s.lat_deg * 1e7), int(s.lon_deg * 1e7),
                                                       int(s.alt_m * 1000), int(s.relative_alt_m * 1000), vn, ve, vd,
                                                       int(_heading_deg(s) * 100))


def gps_raw_int(s: State) -> mavlink.MAVLink_message:
    speed, course = _ground(s)
    return mavlink.MAVLink_gps_raw_int_message(s.time_boot_us, mavlink.GPS_FIX_TYPE_3D_FIX, int(s.lat_deg * 1e7),
                                               int(s.lon_deg * 1e7), int(s.alt_m * 1000), 80, 120, int(speed * 100),
                                               int(course * 100) if speed > 0.5 else 0, 14)


def vfr_hud(s: State) -> mavlink.MAVLink_message:
    speed, _ = _ground(s)
    return mavlink.MAVLink_vfr_hud_message(speed, speed, int(_heading_deg(s)), round(s.throttle * 100), s.alt_m,
                                           -float(s.velocity_ned_m_s[2]))


def battery_status(s: State) -> mavlink.MAVLink_message:
    cells = [s.voltage_mv] + [65535] * 9  # the pack voltage; cells not measured
    return mavlink.MAVLink_battery_status_message(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO,
                                                  32767, cells, int(s.current_a * 100), int(s.consumed_mah), -1,
                                                  s.remaining_pct)


def sys_status(mag_healthy: bool, s: State) -> mavlink.MAVLink_message:
    sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | mavlink.MAV_SYS_STATUS_SENSOR_GPS)
    health = sensors if mag_healthy else sensors & ~mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    return mavlink.MAVLink_sys_status_message(sensors, sensors, health, 150, s.voltage_mv, int(s.current_a * 100),
                                              s.remaining_pct, 0, 0, 0, 0, 0, 0)


def raw_imu(s: State, mag_mg: tuple[int, int, int]) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_raw_imu_message(s.time_boot_us, *_int16(s.accel_mg()), *_int16(s.rate_rad_s * 1000.0),
                                           *mag_mg, 0, 3500)


def scaled_imu(kind: str, s: State, mag_mg: tuple[int, int, int]) -> mavlink.MAVLink_message:
    cls = {"SCALED_IMU": mavlink.MAVLink_scaled_imu_message, "SCALED_IMU2": mavlink.MAVLink_scaled_imu2_message,
           "SCALED_IMU3": mavlink.MAVLink_scaled_imu3_message}[kind]
    return cls(s.time_boot_ms, *_int16(s.accel_mg()), *_int16(s.rate_rad_s * 1000.0), *mag_mg, 3500)


def highres_imu(s: State, mag_g: NDArray[np.float64]) -> mavlink.MAVLink_message:
    accel = s.accel_mg() * GRAVITY_M_S2 / 1000.0
    return mavlink.MAVLink_highres_imu_message(s.time_boot_us, *map(float, accel), *map(float, s.rate_rad_s),
                                               *map(float, mag_g), 955.0, 0.0, s.alt_m, 35.0, 0x1FFF, 0)


def statustext(severity: int, text: str) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_statustext_message(severity, text.encode()[:50])

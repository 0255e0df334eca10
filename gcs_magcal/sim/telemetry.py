"""Telemetry messages built from one instant of the simulated vehicle's state.

Units as the MAVLink common definitions and the firmwares send them: ATTITUDE rad and rad/s,
ATTITUDE_QUATERNION [w, x, y, z], GLOBAL_POSITION_INT / GPS_RAW_INT degE7 and mm,
RAW_IMU / SCALED_IMU* accelerations mG, rates mrad/s, mag mG (int16), HIGHRES_IMU SI and
gauss. Accelerometers read the specific force −g: level, z ≈ −1000 mG.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.sim.frames import quat_to_dcm, quat_to_euler

GRAVITY_M_S2 = 9.80665
BATTERY_VOLTAGE_MV = 12600
BATTERY_CURRENT_A = 0.5  # avionics draw while disarmed (what COMPASS_MOTCT = 2 multiplies)


@dataclass
class State:
    """The vehicle at one sim instant."""

    time_boot_us: int
    q: NDArray[np.float64]
    rate_rad_s: NDArray[np.float64]
    lat_deg: float
    lon_deg: float
    alt_m: float

    @property
    def time_boot_ms(self) -> int:
        return self.time_boot_us // 1000

    def accel_mg(self) -> NDArray[np.float64]:
        return quat_to_dcm(self.q).T @ np.array([0.0, 0.0, -1000.0])


def _int16(values: NDArray[np.float64]) -> list[int]:
    return [int(np.clip(np.trunc(v), -32767, 32767)) for v in values]


def attitude(s: State) -> mavlink.MAVLink_message:
    roll, pitch, yaw = quat_to_euler(s.q)
    return mavlink.MAVLink_attitude_message(s.time_boot_ms, roll, pitch, yaw, *map(float, s.rate_rad_s))


def attitude_quaternion(s: State) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_attitude_quaternion_message(s.time_boot_ms, *map(float, s.q), *map(float, s.rate_rad_s))


def global_position_int(s: State) -> mavlink.MAVLink_message:
    yaw_cdeg = int(math.degrees(quat_to_euler(s.q)[2]) % 360.0 * 100)
    return mavlink.MAVLink_global_position_int_message(s.time_boot_ms, int(s.lat_deg * 1e7), int(s.lon_deg * 1e7),
                                                       int(s.alt_m * 1000), 0, 0, 0, 0, yaw_cdeg)


def gps_raw_int(s: State) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_gps_raw_int_message(s.time_boot_us, mavlink.GPS_FIX_TYPE_3D_FIX, int(s.lat_deg * 1e7),
                                               int(s.lon_deg * 1e7), int(s.alt_m * 1000), 80, 120, 0, 0, 14)


def sys_status(mag_healthy: bool) -> mavlink.MAVLink_message:
    sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | mavlink.MAV_SYS_STATUS_SENSOR_GPS)
    health = sensors if mag_healthy else sensors & ~mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    return mavlink.MAVLink_sys_status_message(sensors, sensors, health, 150, BATTERY_VOLTAGE_MV,
                                              int(BATTERY_CURRENT_A * 100), 95, 0, 0, 0, 0, 0, 0)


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

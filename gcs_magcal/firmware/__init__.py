"""Firmware profiles: which message is which compass, units, un-applying and encoding calibrations.

``get_firmware("ardupilot" | "px4")`` returns the mapping for one autopilot family; the data it
runs on lives in ``mavlink_defs/*.toml``. See :mod:`gcs_magcal.firmware.base` for the protocol.
"""

from __future__ import annotations

from functools import cache
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.events import Sample
from gcs_magcal.firmware.ardupilot import ArduPilotFirmware
from gcs_magcal.firmware.base import (
    CalibrationUnknownError,
    CompassSlot,
    DeviceId,
    Firmware,
    FirmwareError,
    MotorState,
    SlotError,
    decode_device_id,
)
from gcs_magcal.firmware.decoder import MagDecoder, mag_columns
from gcs_magcal.firmware.px4 import PX4Firmware

_FIRMWARES = {"ardupilot": ArduPilotFirmware, "px4": PX4Firmware}
_MAV_AUTOPILOT_NAMES = {0: "generic", 3: "ArduPilot", 8: "none (a GCS or companion)", 12: "PX4"}


@cache
def get_firmware(name: str) -> Firmware:
    """The firmware mapping for ``"ardupilot"`` or ``"px4"`` (one shared, stateless instance)."""
    try:
        return _FIRMWARES[str(name).lower()]()
    except KeyError:
        raise FirmwareError(f"unknown autopilot {name!r}", hint="use 'ardupilot' or 'px4'") from None


# MAVLink types of the vehicle's own flight controller; a heartbeat from anything else
# (a GCS, a companion computer, a gimbal, an onboard controller) is not the autopilot.
_NOT_AUTOPILOT_TYPES = frozenset({
    mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_TYPE_GIMBAL,
    mavlink2.MAV_TYPE_ADSB, mavlink2.MAV_TYPE_CAMERA, mavlink2.MAV_TYPE_CHARGING_STATION,
    mavlink2.MAV_TYPE_FLARM, mavlink2.MAV_TYPE_SERVO, mavlink2.MAV_TYPE_ODID,
    mavlink2.MAV_TYPE_BATTERY, mavlink2.MAV_TYPE_PARACHUTE, mavlink2.MAV_TYPE_LOG,
    mavlink2.MAV_TYPE_OSD, mavlink2.MAV_TYPE_IMU, mavlink2.MAV_TYPE_GPS, mavlink2.MAV_TYPE_WINCH,
})


def is_autopilot_heartbeat(msg: Any) -> bool:
    """True for a HEARTBEAT sent by a flight controller (not a GCS, companion or peripheral)."""
    return (msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
            and msg.type not in _NOT_AUTOPILOT_TYPES)


def firmware_from_heartbeat(msg: Any) -> Firmware:
    """The firmware for a HEARTBEAT's ``autopilot`` field (MAV_AUTOPILOT_ARDUPILOTMEGA or _PX4)."""
    autopilot = int(msg.autopilot)
    for name in _FIRMWARES:
        fw = get_firmware(name)
        if autopilot in fw.profile.data["mav_autopilot"]:
            return fw
    heard = _MAV_AUTOPILOT_NAMES.get(autopilot, f"MAV_AUTOPILOT {autopilot}")
    raise FirmwareError(
        f"the heartbeat is from autopilot type {heard}; gcs-magcal supports ArduPilot and PX4",
        hint="connect to the flight controller's MAVLink port",
    )


__all__ = [
    "ArduPilotFirmware",
    "CalibrationUnknownError",
    "CompassSlot",
    "DeviceId",
    "Firmware",
    "FirmwareError",
    "MagDecoder",
    "MotorState",
    "PX4Firmware",
    "Sample",
    "SlotError",
    "decode_device_id",
    "firmware_from_heartbeat",
    "get_firmware",
    "mag_columns",
]

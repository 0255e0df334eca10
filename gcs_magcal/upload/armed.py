"""Never write compass parameters to an armed vehicle.

ArduPilot and PX4 both accept PARAM_SET while armed, and both apply a compass calibration
change at once (ardupilot.md §6, px4-gcs-peers.md §8). In the air that steps the field the EKF
fuses, so the heading jumps and the EKF may reject the compass or reset its yaw mid-flight.
Every upload therefore reads the armed flag first: bit MAV_MODE_FLAG_SAFETY_ARMED (128) of the
autopilot's HEARTBEAT ``base_mode`` (MAVLink common.xml, MAV_MODE_FLAG), taken from the next
heartbeat the vehicle sends (1 Hz on both firmwares), so it is at most about a second old.
"""

from __future__ import annotations

from typing import Any

from gcs_magcal.errors import UploadError
from gcs_magcal.firmware import is_autopilot_heartbeat

MAV_MODE_FLAG_SAFETY_ARMED = 128
#: five 1 Hz heartbeats: a link losing 30 % of its frames loses all five 0.2 % of the time
ARMED_CHECK_TIMEOUT_S = 5.0


class VehicleArmedError(UploadError):
    """The vehicle is armed (or its arming state cannot be heard), so nothing is written.
    ``armed``: True when the heartbeat said armed, None when no heartbeat came."""

    def __init__(self, message: str, *, hint: str | None = None, armed: bool | None = True) -> None:
        super().__init__(message, hint=hint)
        self.armed = armed


def vehicle_armed(link: Any, timeout_s: float = ARMED_CHECK_TIMEOUT_S) -> bool | None:
    """The armed flag of the target autopilot's next HEARTBEAT; None when none came in ``timeout_s``.

    Heartbeats of other components of the same system (a camera, a companion computer) are
    skipped: only the flight controller's flag says whether the motors may spin.
    """
    with link.subscribe({"HEARTBEAT"}) as sub:
        while (msg := sub.get(timeout_s)) is not None:
            if is_autopilot_heartbeat(msg) and msg.get_srcComponent() == link.target_component:
                return bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
    return None


def refuse_if_armed(link: Any, *, timeout_s: float = ARMED_CHECK_TIMEOUT_S) -> None:
    """Raise :class:`VehicleArmedError` unless the vehicle's heartbeat says it is disarmed.

    Call it before the backup and the first PARAM_SET (``write_plan`` does). An unknown state
    (no heartbeat) is refused too: it cannot be told from armed.
    """
    armed = vehicle_armed(link, timeout_s)
    if armed:
        raise VehicleArmedError(
            "the vehicle is ARMED: no compass parameter was written (changing the compass calibration "
            "of an armed vehicle makes its heading jump)",
            hint="land and disarm the vehicle, then run the command again")
    if armed is None:
        raise VehicleArmedError(
            f"no heartbeat from the autopilot within {timeout_s:g} s, so it cannot be told whether it is "
            "armed: no compass parameter was written", hint="check the link, then run the command again")

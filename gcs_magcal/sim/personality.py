"""Firmware generations the simulated vehicle can be (``SimVehicle(..., firmware_version="3.6")``).

A personality is what changes between generations as a ground station sees it: the compass
parameters that exist, how the version is announced, and which MAVLink services answer.
Written from the reference (ardupilot.md §2.3, §1.5-1.8; px4-gcs-peers.md §2.2) and the
generation list of issue 10, independently of ``gcs_magcal.firmware``.

ArduPilot (version STATUSTEXT at boot and on every PARAM_REQUEST_LIST, ``send_banner``):

* 3.2 (``APM:Copter V3.2.1``): offsets only — no COMPASS_DIA/ODI, no COMPASS_SCALE, a single
  COMPASS_DEV_ID, COMPASS_PRIMARY instead of COMPASS_PRIOn_ID, no COMPASS_CAL_FIT /
  OFFS_MAX / AUTO_ROT. No onboard calibrator, no SET_MESSAGE_INTERVAL (streams by
  REQUEST_DATA_STREAM only), no AUTOPILOT_VERSION, MAVLink 1 frames.
* 3.6 (``ArduCopter V3.6.12``): DIA/ODI and per-compass COMPASS_DEV_IDn, onboard calibrator
  without orientation check or scale factor (MAG_CAL_REPORT extension fields 0), no
  COMPASS_SCALE, no COMPASS_PRIOn_ID (COMPASS_PRIMARY), no MAV_CMD_REQUEST_MESSAGE.
* 4.x (``ArduCopter V4.7.0-dev``): today's parameters and services.

PX4 (AUTOPILOT_VERSION only; PX4 sends no version STATUSTEXT):

* 1.10 (v1.10.2): no CAL_MAGn_{X,Y,Z}ODIAG, no CAL_MAGn_PRIO (CAL_MAG_PRIME picks the
  primary), no power compensation (CAL_MAGn_xCOMP, CAL_MAG_COMP_TYP), no custom Euler rotation.
* 1.14 (v1.14.3) and 1.16 (v1.16.0): today's parameters.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

FIRMWARE_TYPE_DEV, FIRMWARE_TYPE_OFFICIAL = 0, 255


@dataclass(frozen=True)
class Personality:
    autopilot: str
    version: str  # "4.7.0-dev", "3.6.12", "1.14.3"
    banner: tuple[str, ...]
    #: parameter names (exact or by regular expression) this generation does not have
    missing: tuple[str, ...] = ()
    #: parameters it has that today's table lacks: (name, MAV_PARAM_TYPE, default)
    extra: tuple[tuple[str, int, float], ...] = ()
    onboard_calibrator: bool = True
    orientation_check: bool = True  # ArduPilot calibrator: COMPASS_AUTO_ROT, scale factor, extensions
    set_message_interval: bool = True
    request_message: bool = True
    autopilot_version: bool = True
    mavlink1: bool = False
    firmware_type: int = FIRMWARE_TYPE_OFFICIAL
    _missing_re: re.Pattern[str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pattern = "|".join(f"(?:{m})" for m in self.missing) or r"(?!)"
        object.__setattr__(self, "_missing_re", re.compile(f"^(?:{pattern})$"))

    def has(self, name: str) -> bool:
        return self._missing_re.match(name) is None

    @property
    def flight_sw_version(self) -> int:
        """AUTOPILOT_VERSION.flight_sw_version: major·2²⁴ + minor·2¹⁶ + patch·2⁸ + type."""
        major, minor, patch = (int(x) for x in re.findall(r"\d+", self.version)[:3])
        return (major << 24) | (minor << 16) | (patch << 8) | self.firmware_type


_AP_NEWER_THAN_3_6 = ("COMPASS_SCALE[23]?", r"COMPASS_PRIO\d_ID", "COMPASS_AUTO_ROT", "COMPASS_FLTR_RNG",
                      "COMPASS_OPTIONS", r"COMPASS_DEV_ID[4-8]", "COMPASS_CUS_(ROLL|PIT|YAW)", "COMPASS_PMOT_EN",
                      "COMPASS_DISBLMSK")
_COMPASS_PRIMARY = (("COMPASS_PRIMARY", 2, 0.0),)  # INT8

ARDUPILOT = {
    "3.2": Personality("ardupilot", "3.2.1", ("APM:Copter V3.2.1 (5153494d)", "Frame: QUAD"),
                       missing=(*_AP_NEWER_THAN_3_6, r"COMPASS_(DIA|ODI)[23]?_[XYZ]", "COMPASS_DEV_ID[23]",
                                "COMPASS_CAL_FIT", "COMPASS_OFFS_MAX", "COMPASS_TYPEMASK"),
                       extra=_COMPASS_PRIMARY, onboard_calibrator=False, orientation_check=False,
                       set_message_interval=False, request_message=False, autopilot_version=False, mavlink1=True),
    "3.6": Personality("ardupilot", "3.6.12", ("ArduCopter V3.6.12 (5153494d)", "Frame: QUAD"),
                       missing=_AP_NEWER_THAN_3_6, extra=_COMPASS_PRIMARY, orientation_check=False,
                       request_message=False),
    "4": Personality("ardupilot", "4.7.0-dev", ("ArduCopter V4.7.0-dev (5153494d)", "Frame: QUAD/X"),
                     firmware_type=FIRMWARE_TYPE_DEV),
}
_PX4_BANNER = ("[commander] Ready for takeoff!",)
PX4 = {
    "1.10": Personality("px4", "1.10.2", _PX4_BANNER,
                        missing=(r"CAL_MAG\d_[XYZ]ODIAG", r"CAL_MAG\d_PRIO", r"CAL_MAG\d_[XYZ]COMP", "CAL_MAG_COMP_TYP",
                                 r"CAL_MAG\d_(ROLL|PITCH|YAW)"),
                        extra=(("CAL_MAG_PRIME", 6, 0.0),)),  # INT32: device id of the primary
    "1.14": Personality("px4", "1.14.3", _PX4_BANNER),
    "1.16": Personality("px4", "1.16.0", _PX4_BANNER),
}
GENERATIONS = {"ardupilot": ARDUPILOT, "px4": PX4}
LATEST = {"ardupilot": "4", "px4": "1.16"}


def personality(autopilot: str, firmware_version: str | None = None) -> Personality:
    """The generation for ``firmware_version`` ("3.2", "3.6", "4", "4.x", "4.7"; "1.10", "1.14",
    "1.16"; None: the newest)."""
    table = GENERATIONS[autopilot]
    key = LATEST[autopilot] if firmware_version is None else str(firmware_version).strip().lower()
    if autopilot == "ardupilot" and key.startswith("4"):
        key = "4"
    if key not in table:
        raise ValueError(f"{autopilot} firmware version must be one of "
                         f"{', '.join(sorted(table))}{' (or 4.x)' if autopilot == 'ardupilot' else ''}, "
                         f"not {firmware_version!r}")
    return table[key]


def capabilities(p: Personality) -> int:
    """AUTOPILOT_VERSION.capabilities of this generation."""
    m = mavlink
    if p.autopilot == "ardupilot":
        caps = (m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | m.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
        if not p.mavlink1:
            caps |= m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        if p.onboard_calibrator:
            caps |= m.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
        return caps
    return (m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | m.MAV_PROTOCOL_CAPABILITY_MISSION_INT | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | m.MAV_PROTOCOL_CAPABILITY_FTP | m.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)

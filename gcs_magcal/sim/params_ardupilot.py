"""ArduPilot's parameter table and parameter protocol (reference ardupilot.md §6, §9).

* PARAM_REQUEST_LIST streams every parameter with its index; PARAM_REQUEST_READ by name
  (index −1) or by index answers one PARAM_VALUE. Its param_index is the request's
  (GCS_Param.cpp ``param_io_timer``: ``reply.param_index = req.param_index``), so a read by name
  is answered with −1, 65535 on the wire, never the parameter's place in the list.
* PARAM_SET (GCS_Param.cpp handle_param_set): found by name; unknown → PARAM_ERROR
  DOES_NOT_EXIST; NaN/Inf ignored; a write-protected name → "Param write denied" and an echo
  of the old value. The value is stored with C-cast semantics into the stored type (the
  PARAM_SET's param_type is not used), saved, and PARAM_VALUE is broadcast to all links with
  param_index −1 (65535 on the wire) and the stored type. COMPASS_DEV_IDn are read-only
  (only the firmware saves them, §2.4). Setting one element of a vector
  parameter (…_X/_Y/_Z) echoes all three elements, as observed on SITL.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.sim.outbox import Outbox
from gcs_magcal.sim.params import INT8, INT16, INT32, REAL32, UINT8, ParamStore, c_cast, param_name
from gcs_magcal.sim.personality import Personality

INDEX_NONE = 65535  # param_index −1 as the uint16 on the wire
READ_ONLY = frozenset(["COMPASS_DEV_ID", "COMPASS_DEV_ID2", "COMPASS_DEV_ID3",
                       *(f"COMPASS_DEV_ID{n}" for n in range(4, 9))])
MAV_PARAM_ERROR_DOES_NOT_EXIST = 1
MAV_PARAM_ERROR_PERMISSION_DENIED = 5


def _compass_table() -> list[tuple[str, int, float]]:
    t: list[tuple[str, int, float]] = []
    vec = lambda name, default=0.0: [(f"{name}_{ax}", REAL32, default) for ax in "XYZ"]  # noqa: E731
    t += vec("COMPASS_OFS")
    t += [("COMPASS_DEC", REAL32, 0.0), ("COMPASS_LEARN", INT8, 0), ("COMPASS_USE", INT8, 1),
          ("COMPASS_AUTODEC", INT8, 1), ("COMPASS_MOTCT", INT8, 0)]
    t += vec("COMPASS_MOT")
    t += [("COMPASS_ORIENT", INT8, 0), ("COMPASS_EXTERNAL", INT8, 0)]
    t += vec("COMPASS_OFS2") + vec("COMPASS_MOT2") + vec("COMPASS_OFS3") + vec("COMPASS_MOT3")
    t += [("COMPASS_DEV_ID", INT32, 0), ("COMPASS_DEV_ID2", INT32, 0), ("COMPASS_DEV_ID3", INT32, 0),
          ("COMPASS_USE2", INT8, 1), ("COMPASS_ORIENT2", INT8, 0), ("COMPASS_EXTERN2", INT8, 0),
          ("COMPASS_USE3", INT8, 1), ("COMPASS_ORIENT3", INT8, 0), ("COMPASS_EXTERN3", INT8, 0)]
    t += vec("COMPASS_DIA", 1.0) + vec("COMPASS_ODI") + vec("COMPASS_DIA2", 1.0) + vec("COMPASS_ODI2")
    t += vec("COMPASS_DIA3", 1.0) + vec("COMPASS_ODI3")
    t += [("COMPASS_CAL_FIT", REAL32, 16.0), ("COMPASS_OFFS_MAX", INT16, 1800), ("COMPASS_TYPEMASK", INT32, 0),
          ("COMPASS_FLTR_RNG", UINT8, 0), ("COMPASS_AUTO_ROT", INT8, 2), ("COMPASS_PRIO1_ID", INT32, 0),
          ("COMPASS_PRIO2_ID", INT32, 0), ("COMPASS_PRIO3_ID", INT32, 0), ("COMPASS_ENABLE", INT8, 1),
          ("COMPASS_SCALE", REAL32, 0.0), ("COMPASS_SCALE2", REAL32, 0.0), ("COMPASS_SCALE3", REAL32, 0.0),
          ("COMPASS_OPTIONS", INT16, 0)]
    t += [(f"COMPASS_DEV_ID{n}", INT32, 0) for n in range(4, 9)]
    t += [("COMPASS_CUS_ROLL", REAL32, 0.0), ("COMPASS_CUS_PIT", REAL32, 0.0), ("COMPASS_CUS_YAW", REAL32, 0.0),
          ("COMPASS_PMOT_EN", INT8, 0), ("COMPASS_DISBLMSK", INT32, 0)]
    return t


def _other_table() -> list[tuple[str, int, float]]:
    """Enough of the rest of ArduCopter's parameters to look real (values are Copter defaults)."""
    t: list[tuple[str, int, float]] = [("FORMAT_VERSION", INT16, 120), ("SYSID_THISMAV", INT16, 1),
                                       ("SYSID_MYGCS", INT16, 255), ("PILOT_THR_FILT", REAL32, 0.0),
                                       ("PILOT_TKOFF_ALT", REAL32, 0.0), ("PILOT_THR_BHV", INT16, 0),
                                       ("TELEM_DELAY", INT8, 0), ("GCS_PID_MASK", INT16, 0),
                                       ("RTL_ALT", INT32, 1500), ("RTL_SPEED", INT16, 0),
                                       ("RTL_ALT_FINAL", INT32, 0), ("RTL_LOIT_TIME", INT32, 5000),
                                       ("FS_GCS_ENABLE", INT8, 0), ("FS_THR_ENABLE", INT8, 1),
                                       ("FS_THR_VALUE", INT16, 975), ("FS_EKF_ACTION", INT8, 1),
                                       ("FS_EKF_THRESH", REAL32, 0.8), ("FS_CRASH_CHECK", INT8, 1),
                                       ("FRAME_CLASS", INT8, 1), ("FRAME_TYPE", INT8, 1),
                                       ("DISARM_DELAY", INT8, 10), ("ANGLE_MAX", INT16, 3000),
                                       ("FLTMODE_CH", INT8, 5)]
    t += [(f"FLTMODE{n}", INT8, m) for n, m in zip(range(1, 7), (0, 2, 5, 6, 9, 16), strict=True)]
    t += [(f"SERIAL{n}_BAUD", INT32, b) for n, b in enumerate((115, 57, 57, 38, 38, 57, 57))]
    t += [(f"SERIAL{n}_PROTOCOL", INT8, p) for n, p in enumerate((2, 2, 2, 5, -1, -1, -1))]
    for n in range(3):
        t += [(f"SR{n}_{g}", INT16, 0) for g in ("RAW_SENS", "EXT_STAT", "RC_CHAN", "RAW_CTRL", "POSITION",
                                                   "EXTRA1", "EXTRA2", "EXTRA3", "PARAMS", "ADSB")]
    t += [("AHRS_GPS_GAIN", REAL32, 1.0), ("AHRS_GPS_USE", INT8, 1), ("AHRS_YAW_P", REAL32, 0.2),
          ("AHRS_RP_P", REAL32, 0.2), ("AHRS_WIND_MAX", UINT8, 0), ("AHRS_TRIM_X", REAL32, 0.0),
          ("AHRS_TRIM_Y", REAL32, 0.0), ("AHRS_TRIM_Z", REAL32, 0.0), ("AHRS_ORIENTATION", INT8, 0),
          ("AHRS_COMP_BETA", REAL32, 0.1), ("AHRS_GPS_MINSATS", INT8, 6), ("AHRS_EKF_TYPE", INT8, 3)]
    for sfx in ("", "2", "3"):
        t += [(f"INS_GYR{sfx}OFFS_{ax}" if sfx else f"INS_GYROFFS_{ax}", REAL32, 0.0) for ax in "XYZ"]
        t += [(f"INS_ACC{sfx}OFFS_{ax}" if sfx else f"INS_ACCOFFS_{ax}", REAL32, 0.0) for ax in "XYZ"]
        t += [(f"INS_ACC{sfx}SCAL_{ax}" if sfx else f"INS_ACCSCAL_{ax}", REAL32, 1.0) for ax in "XYZ"]
    t += [("INS_GYRO_FILTER", INT16, 20), ("INS_ACCEL_FILTER", INT16, 20), ("INS_USE", INT8, 1),
          ("INS_USE2", INT8, 1), ("INS_USE3", INT8, 1), ("INS_STILL_THRESH", REAL32, 2.5),
          ("INS_GYR_CAL", INT8, 1), ("INS_TRIM_OPTION", INT8, 1), ("INS_ACC_BODYFIX", INT8, 2),
          ("INS_ACC_ID", INT32, 2753028), ("INS_ACC2_ID", INT32, 2753036), ("INS_GYR_ID", INT32, 2752772),
          ("INS_GYR2_ID", INT32, 2752780), ("INS_FAST_SAMPLE", INT8, 1)]
    t += [("ARMING_CHECK", INT32, 1), ("ARMING_REQUIRE", INT8, 1), ("ARMING_ACCTHRESH", REAL32, 0.75),
          ("ARMING_RUDDER", INT8, 2), ("ARMING_MIS_ITEMS", INT32, 0), ("ARMING_OPTIONS", INT32, 0)]
    t += [("BATT_MONITOR", INT8, 4), ("BATT_CAPACITY", INT32, 5200), ("BATT_VOLT_PIN", INT8, 14),
          ("BATT_CURR_PIN", INT8, 15), ("BATT_VOLT_MULT", REAL32, 10.1), ("BATT_AMP_PERVLT", REAL32, 17.0),
          ("BATT_AMP_OFFSET", REAL32, 0.0), ("BATT_LOW_VOLT", REAL32, 10.5), ("BATT_CRT_VOLT", REAL32, 0.0),
          ("BATT_FS_LOW_ACT", INT8, 0), ("BATT_FS_CRT_ACT", INT8, 0), ("BATT_ARM_VOLT", REAL32, 0.0)]
    for n in range(1, 9):
        t += [(f"RC{n}_MIN", INT16, 1100), (f"RC{n}_TRIM", INT16, 1500), (f"RC{n}_MAX", INT16, 1900),
              (f"RC{n}_REVERSED", INT8, 0), (f"RC{n}_DZ", INT16, 20 if n <= 4 else 0), (f"RC{n}_OPTION", INT16, 0)]
    for n in range(1, 9):
        t += [(f"SERVO{n}_MIN", INT16, 1100), (f"SERVO{n}_MAX", INT16, 1900), (f"SERVO{n}_TRIM", INT16, 1500),
              (f"SERVO{n}_REVERSED", INT8, 0), (f"SERVO{n}_FUNCTION", INT16, 32 + n if n <= 4 else 0)]
    for axis, p, i, d in (("RLL", 0.135, 0.135, 0.0036), ("PIT", 0.135, 0.135, 0.0036), ("YAW", 0.18, 0.018, 0.0)):
        t += [(f"ATC_RAT_{axis}_P", REAL32, p), (f"ATC_RAT_{axis}_I", REAL32, i), (f"ATC_RAT_{axis}_D", REAL32, d),
              (f"ATC_RAT_{axis}_FF", REAL32, 0.0), (f"ATC_RAT_{axis}_IMAX", REAL32, 0.5),
              (f"ATC_RAT_{axis}_FLTT", REAL32, 20.0), (f"ATC_RAT_{axis}_FLTD", REAL32, 20.0 if axis != "YAW" else 0.0),
              (f"ATC_ANG_{axis}_P", REAL32, 4.5)]
    t += [("ATC_ACCEL_R_MAX", REAL32, 110000.0), ("ATC_ACCEL_P_MAX", REAL32, 110000.0),
          ("ATC_ACCEL_Y_MAX", REAL32, 27000.0), ("ATC_RATE_FF_ENAB", INT8, 1), ("ATC_INPUT_TC", REAL32, 0.15)]
    t += [("PSC_POSXY_P", REAL32, 1.0), ("PSC_VELXY_P", REAL32, 2.0), ("PSC_VELXY_I", REAL32, 1.0),
          ("PSC_VELXY_D", REAL32, 0.5), ("PSC_POSZ_P", REAL32, 1.0), ("PSC_VELZ_P", REAL32, 5.0),
          ("PSC_ACCZ_P", REAL32, 0.5), ("PSC_ACCZ_I", REAL32, 1.0), ("PSC_ACCZ_D", REAL32, 0.0)]
    t += [("WPNAV_SPEED", REAL32, 1000.0), ("WPNAV_RADIUS", REAL32, 200.0), ("WPNAV_SPEED_UP", REAL32, 250.0),
          ("WPNAV_SPEED_DN", REAL32, 150.0), ("WPNAV_ACCEL", REAL32, 250.0), ("WPNAV_ACCEL_Z", REAL32, 100.0)]
    t += [("EK3_ENABLE", INT8, 1), ("EK3_MAG_CAL", INT8, 3), ("EK3_SRC1_YAW", INT8, 1), ("EK3_MAG_M_NSE", REAL32, 0.05),
          ("EK3_IMU_MASK", UINT8, 3), ("EK3_GPS_CHECK", UINT8, 31), ("EK3_MAG_I_GATE", INT16, 300),
          ("EK2_ENABLE", INT8, 0)]
    t += [("LOG_BITMASK", INT32, 176126), ("LOG_BACKEND_TYPE", UINT8, 1), ("LOG_DISARMED", INT8, 0),
          ("GPS_TYPE", INT8, 1), ("GPS_TYPE2", INT8, 0), ("GPS_AUTO_SWITCH", INT8, 1), ("GPS_MIN_DGPS", INT8, 100),
          ("GPS_GNSS_MODE", INT8, 0), ("GPS_RATE_MS", INT16, 200)]
    t += [("MOT_SPIN_ARM", REAL32, 0.1), ("MOT_SPIN_MIN", REAL32, 0.15), ("MOT_SPIN_MAX", REAL32, 0.95),
          ("MOT_THST_EXPO", REAL32, 0.65), ("MOT_THST_HOVER", REAL32, 0.35), ("MOT_BAT_VOLT_MAX", REAL32, 0.0),
          ("MOT_BAT_VOLT_MIN", REAL32, 0.0), ("MOT_PWM_TYPE", INT8, 0), ("MOT_PWM_MIN", INT16, 1000),
          ("MOT_PWM_MAX", INT16, 2000)]
    return t


_OTHER = _other_table()
ARDUPILOT_TABLE: tuple[tuple[str, int, float], ...] = tuple(_OTHER[:23] + _compass_table() + _OTHER[23:])

# Vector parameters whose element sets echo all three elements (AP_Vector3f).
_VECTOR_PREFIXES = ("COMPASS_OFS", "COMPASS_MOT", "COMPASS_DIA", "COMPASS_ODI", "INS_", "AHRS_TRIM")


def new_store(path: str | Path | None, personality: Personality | None = None) -> ParamStore:
    """The parameter table of today's ArduCopter, or of an older generation (its missing names
    left out, its own added after the compass block)."""
    if personality is None:
        return ParamStore("ardupilot", ARDUPILOT_TABLE, path)
    table = [row for row in ARDUPILOT_TABLE if personality.has(row[0])]
    at = next(i for i, row in enumerate(table) if row[0] == "COMPASS_DEV_ID") + 1
    return ParamStore("ardupilot", table[:at] + list(personality.extra) + table[at:], path)


def _vector_siblings(name: str, store: ParamStore) -> list[str]:
    if name[-2:] in ("_X", "_Y", "_Z") and name.startswith(_VECTOR_PREFIXES):
        siblings = [name[:-1] + ax for ax in "XYZ"]
        if all(s in store for s in siblings):
            return siblings
    return [name]


def param_value(store: ParamStore, name: str, index: int) -> Any:
    return mavlink.MAVLink_param_value_message(name.encode(), store.values[name], store.types[name],
                                               store.count, index)


class ArduPilotParamProtocol:
    """Answers PARAM_* messages the way ArduPilot's GCS_Param.cpp does."""

    def __init__(self, store: ParamStore, *, lose_echo: float = 0.0, refuse: Iterable[str] = (),
                 rng: random.Random | None = None, on_change: Callable[[str], None] | None = None) -> None:
        self.store = store
        self.lose_echo = lose_echo
        self.refuse = frozenset(refuse) | READ_ONLY
        self.rng = rng or random.Random(0)
        self.on_change = on_change

    def handle(self, msg: Any, out: Outbox) -> bool:
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            out.reply_stream(param_value(self.store, name, i) for i, name in enumerate(self.store.listed))
        elif kind == "PARAM_REQUEST_READ":
            self._read(msg, out)
        elif kind == "PARAM_SET":
            self._set(msg, out)
        else:
            return False
        return True

    def _read(self, msg: Any, out: Outbox) -> None:
        if msg.param_index >= 0:
            if msg.param_index < self.store.count:
                name = self.store.listed[msg.param_index]
                out.reply(param_value(self.store, name, msg.param_index))
            return
        name = param_name(msg.param_id)
        if name in self.store:  # the reply carries the request's index −1 (param_io_timer), not the table's
            out.reply(param_value(self.store, name, INDEX_NONE))

    def _set(self, msg: Any, out: Outbox) -> None:
        name = param_name(msg.param_id)
        if name not in self.store:
            out.reply(mavlink.MAVLink_param_error_message(msg.target_system, msg.target_component, name.encode(),
                                                          -1, MAV_PARAM_ERROR_DOES_NOT_EXIST))
            return
        if not math.isfinite(msg.param_value):
            return
        if name in self.refuse:
            out.statustext(mavlink.MAV_SEVERITY_WARNING, f"Param write denied ({name})")
            out.broadcast(param_value(self.store, name, INDEX_NONE))
            return
        self.store.store(name, c_cast(msg.param_value, self.store.types[name]))
        if self.on_change is not None:
            self.on_change(name)
        if self.lose_echo and self.rng.random() < self.lose_echo:
            return
        for sibling in _vector_siblings(name, self.store):
            out.broadcast(param_value(self.store, sibling, INDEX_NONE))


"""PX4's parameter table and parameter protocol (reference px4-gcs-peers.md §2.2, §2.3, §8).

As observed on a real PX4 build:

* INT32 parameters travel **bytewise**: the four bytes of the int32 sit in the float field of
  PARAM_VALUE / PARAM_SET (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); REAL32 as floats.
* PARAM_SET with an unknown name or a param_type that is not the stored type gets no reply at
  all and changes nothing. A good one is echoed (with its index) and, 10–20 ms later, echoed
  again (the duplicate seen on the wire).
* Parameters of unused calibration slots (CAL_MAG2/3 other than ID and ROT when fewer mags
  exist) are missing from the list but readable and settable by name (index 65535 in reply).
* The list is in name order; clients must key on names, not indices.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.sim.outbox import Outbox
from gcs_magcal.sim.params import INT32, REAL32, ParamStore, param_name
from gcs_magcal.sim.personality import Personality

INDEX_NONE = 65535
DUPLICATE_ECHO_DELAY_S = 0.015


def int32_to_wire(value: int) -> float:
    """The float whose four bytes are the int32 (bytewise encoding)."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def wire_to_int32(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def _cal_mag_slot(n: int) -> list[tuple[str, int, float]]:
    p = f"CAL_MAG{n}_"
    t = [(p + "ID", INT32, 0), (p + "PRIO", INT32, -1), (p + "ROT", INT32, -1)]
    t += [(p + f"{ax}OFF", REAL32, 0.0) for ax in "XYZ"]
    t += [(p + f"{ax}SCALE", REAL32, 1.0) for ax in "XYZ"]
    t += [(p + f"{ax}ODIAG", REAL32, 0.0) for ax in "XYZ"]
    t += [(p + f"{ax}COMP", REAL32, 0.0) for ax in "XYZ"]
    t += [(p + "ROLL", REAL32, 0.0), (p + "PITCH", REAL32, 0.0), (p + "YAW", REAL32, 0.0)]
    return t


def _table() -> list[tuple[str, int, float]]:
    t: list[tuple[str, int, float]] = []
    for n in range(4):
        t += _cal_mag_slot(n)
    t += [("CAL_MAG_COMP_TYP", INT32, 0), ("CAL_MAG_SIDES", INT32, 63)]
    for sensor in ("ACC", "GYRO"):
        for n in range(3):
            p = f"CAL_{sensor}{n}_"
            t += [(p + "ID", INT32, 1310988 + 8 * n if sensor == "ACC" else 2359308 + 8 * n),
                  (p + "PRIO", INT32, 50), (p + "ROT", INT32, -1)]
            t += [(p + f"{ax}OFF", REAL32, 0.0) for ax in "XYZ"]
            if sensor == "ACC":
                t += [(p + f"{ax}SCALE", REAL32, 1.0) for ax in "XYZ"]
    for n in range(2):
        t += [(f"CAL_BARO{n}_ID", INT32, 6620172 + 256 * n), (f"CAL_BARO{n}_OFF", REAL32, 0.0),
              (f"CAL_BARO{n}_PRIO", INT32, 50)]
    t += [("SENS_MAG_AUTOCAL", INT32, 1), ("SENS_MAG_MODE", INT32, 1), ("SENS_MAG_RATE", REAL32, 15.0),
          ("SENS_MAG_AUTOROT", INT32, 1), ("SENS_MAG_SIDES", INT32, 63), ("SENS_BOARD_ROT", INT32, 0),
          ("SENS_BOARD_X_OFF", REAL32, 0.0), ("SENS_BOARD_Y_OFF", REAL32, 0.0), ("SENS_BOARD_Z_OFF", REAL32, 0.0),
          ("SENS_IMU_MODE", INT32, 1), ("SENS_EXT_I2C_PRB", INT32, 1), ("SENS_INT_BARO_EN", INT32, 1)]
    t += [("EKF2_MAG_CHECK", INT32, 1), ("EKF2_MAG_CHK_STR", REAL32, 0.2), ("EKF2_MAG_CHK_INC", REAL32, 20.0),
          ("EKF2_MAG_TYPE", INT32, 0), ("EKF2_MAG_DECL", REAL32, 0.0), ("EKF2_MAG_NOISE", REAL32, 0.05),
          ("EKF2_MAG_GATE", REAL32, 3.0), ("EKF2_MAG_B_NOISE", REAL32, 1e-4), ("EKF2_MAG_E_NOISE", REAL32, 1e-3),
          ("EKF2_MAG_ACCLIM", REAL32, 0.5), ("EKF2_DECL_TYPE", INT32, 7), ("EKF2_EN", INT32, 1),
          ("EKF2_GPS_CHECK", INT32, 245), ("EKF2_HGT_REF", INT32, 1), ("EKF2_IMU_POS_X", REAL32, 0.0),
          ("EKF2_IMU_POS_Y", REAL32, 0.0), ("EKF2_IMU_POS_Z", REAL32, 0.0), ("EKF2_GPS_DELAY", REAL32, 110.0)]
    for axis, p, i, d in (("ROLL", 0.15, 0.2, 0.003), ("PITCH", 0.15, 0.2, 0.003), ("YAW", 0.2, 0.1, 0.0)):
        t += [(f"MC_{axis}RATE_P", REAL32, p), (f"MC_{axis}RATE_I", REAL32, i), (f"MC_{axis}RATE_D", REAL32, d),
              (f"MC_{axis}RATE_FF", REAL32, 0.0), (f"MC_{axis}RATE_K", REAL32, 1.0), (f"MC_{axis}_P", REAL32, 6.5)]
    t += [("MPC_XY_VEL_MAX", REAL32, 12.0), ("MPC_Z_VEL_MAX_UP", REAL32, 3.0), ("MPC_Z_VEL_MAX_DN", REAL32, 1.5),
          ("MPC_THR_HOVER", REAL32, 0.5), ("MPC_THR_MIN", REAL32, 0.12), ("MPC_THR_MAX", REAL32, 1.0),
          ("MPC_TILTMAX_AIR", REAL32, 45.0), ("MPC_MAN_TILT_MAX", REAL32, 35.0), ("MPC_XY_P", REAL32, 0.95),
          ("MPC_Z_P", REAL32, 1.0), ("MPC_ACC_HOR", REAL32, 3.0), ("MPC_LAND_SPEED", REAL32, 0.7)]
    t += [("COM_ARM_MAG_ANG", INT32, 60), ("COM_ARM_MAG_STR", INT32, 2), ("COM_RC_IN_MODE", INT32, 3),
          ("COM_DISARM_LAND", REAL32, 2.0), ("COM_LOW_BAT_ACT", INT32, 0), ("COM_DL_LOSS_T", INT32, 10),
          ("COM_RC_LOSS_T", REAL32, 0.5), ("COM_OF_LOSS_T", REAL32, 1.0), ("COM_POS_FS_DELAY", INT32, 1),
          ("COM_FLTMODE1", INT32, -1), ("COM_FLTMODE2", INT32, -1), ("COM_FLTMODE3", INT32, -1),
          ("COM_PREARM_MODE", INT32, 0), ("COM_ARM_WO_GPS", INT32, 1)]
    t += [("BAT1_N_CELLS", INT32, 4), ("BAT1_CAPACITY", REAL32, 5000.0), ("BAT1_V_CHARGED", REAL32, 4.05),
          ("BAT1_V_EMPTY", REAL32, 3.6), ("BAT1_SOURCE", INT32, 0), ("BAT1_V_DIV", REAL32, 10.1),
          ("BAT1_A_PER_V", REAL32, 36.37), ("BAT_LOW_THR", REAL32, 0.15), ("BAT_CRIT_THR", REAL32, 0.07)]
    t += [("SYS_AUTOSTART", INT32, 4001), ("SYS_AUTOCONFIG", INT32, 0), ("SYS_HAS_MAG", INT32, 1),
          ("SYS_HAS_BARO", INT32, 1), ("SYS_HAS_GPS", INT32, 1), ("SYS_MC_EST_GROUP", INT32, 2),
          ("MAV_SYS_ID", INT32, 1), ("MAV_COMP_ID", INT32, 1), ("MAV_TYPE", INT32, 2), ("MAV_PROTO_VER", INT32, 0),
          ("MAV_0_CONFIG", INT32, 101), ("MAV_0_MODE", INT32, 0), ("MAV_0_RATE", INT32, 1200),
          ("MAV_1_CONFIG", INT32, 0), ("MAV_1_MODE", INT32, 2), ("MAV_USEHILGPS", INT32, 0)]
    for n in range(1, 9):
        t += [(f"RC{n}_MIN", REAL32, 1000.0), (f"RC{n}_TRIM", REAL32, 1500.0 if n != 3 else 1000.0),
              (f"RC{n}_MAX", REAL32, 2000.0), (f"RC{n}_REV", REAL32, 1.0), (f"RC{n}_DZ", REAL32, 10.0)]
    for n in range(1, 9):
        t += [(f"PWM_MAIN_MIN{n}", INT32, 1000), (f"PWM_MAIN_MAX{n}", INT32, 2000),
              (f"PWM_MAIN_FUNC{n}", INT32, 100 + n if n <= 4 else 0), (f"PWM_MAIN_DIS{n}", INT32, 900)]
    t += [("GPS_1_CONFIG", INT32, 201), ("GPS_1_GNSS", INT32, 0), ("GPS_1_PROTOCOL", INT32, 1),
          ("GPS_UBX_DYNMODEL", INT32, 7), ("SDLOG_MODE", INT32, 0), ("SDLOG_PROFILE", INT32, 1),
          ("SER_TEL1_BAUD", INT32, 57600), ("SER_GPS1_BAUD", INT32, 0), ("IMU_GYRO_CUTOFF", REAL32, 40.0),
          ("IMU_ACCEL_CUTOFF", REAL32, 30.0), ("IMU_GYRO_RATEMAX", INT32, 400), ("IMU_INTEG_RATE", INT32, 200)]
    return sorted(t)


PX4_TABLE: tuple[tuple[str, int, float], ...] = tuple(_table())


def new_store(path: str | Path | None, n_mags: int, personality: Personality | None = None) -> ParamStore:
    """PX4's table (of an older generation: its missing names left out, its own added, in name order)."""
    table = PX4_TABLE if personality is None else tuple(sorted(
        [row for row in PX4_TABLE if personality.has(row[0])] + list(personality.extra)))
    hidden = [name for name, _, _ in table
              if name.startswith(("CAL_MAG2_", "CAL_MAG3_")) and int(name[7]) >= n_mags
              and not name.endswith(("_ID", "_ROT"))]
    return ParamStore("px4", table, path, hidden=hidden)


def param_value(store: ParamStore, name: str) -> Any:
    value = store.values[name]
    ptype = store.types[name]
    wire = int32_to_wire(int(value)) if ptype == INT32 else value
    index = store.index(name)
    return mavlink.MAVLink_param_value_message(name.encode(), wire, ptype, store.count,
                                               INDEX_NONE if index is None else index)


class PX4ParamProtocol:
    """Answers PARAM_* messages the way PX4's MavlinkParametersManager was observed to."""

    def __init__(self, store: ParamStore, *, lose_echo: float = 0.0, refuse: Iterable[str] = (),
                 rng: random.Random | None = None, on_change: Callable[[str], None] | None = None) -> None:
        self.store = store
        self.lose_echo = lose_echo
        self.refuse = frozenset(refuse)
        self.rng = rng or random.Random(0)
        self.on_change = on_change

    def handle(self, msg: Any, out: Outbox) -> bool:
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            out.reply_stream(param_value(self.store, name) for name in self.store.listed)
        elif kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                if msg.param_index < self.store.count:
                    out.reply(param_value(self.store, self.store.listed[msg.param_index]))
            else:
                name = param_name(msg.param_id)
                if name in self.store:
                    out.reply(param_value(self.store, name))
        elif kind == "PARAM_SET":
            self._set(msg, out)
        else:
            return False
        return True

    def _set(self, msg: Any, out: Outbox) -> None:
        name = param_name(msg.param_id)
        if name not in self.store or msg.param_type != self.store.types[name] or name in self.refuse:
            return  # PX4 answers nothing at all
        if self.store.types[name] == INT32:
            value = float(wire_to_int32(msg.param_value))
        else:
            if not math.isfinite(msg.param_value):
                return
            value = float(msg.param_value)
        self.store.store(name, value)
        if self.on_change is not None:
            self.on_change(name)
        if self.lose_echo and self.rng.random() < self.lose_echo:
            return
        echo = param_value(self.store, name)
        out.reply(echo)
        out.reply_later(echo, DUPLICATE_ECHO_DELAY_S)


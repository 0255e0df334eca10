"""Write a small ArduPilot DataFlash ``.bin`` log with a known compass truth, and its JSON sidecar.

DataFlash binary format (ArduPilot AP_Logger, read by pymavlink's DFReader): every message is
``0xA3 0x95 <type>`` followed by the packed little-endian payload. Message 128 (FMT) defines the
others: Type (B), Length (B, whole message including the 3-byte header), Name (4s), Format (16s,
one struct letter per column: Q uint64, B uint8, h int16, I uint32, f float, N char[16],
L int32 ×1e-7, e int32 ×0.01, ...) and Columns (64s, comma separated).

The log holds what an offline fitter needs and nothing else: PARM (the parameters in force,
re-logged when they change), GPS (position and date, for the expected field), ATT, and MAG
with an instance column ``I`` (ArduPilot 4.x) or, with ``legacy=True``, MAG/MAG2/MAG3 without it.

``generation`` writes the row layouts and parameter set of older firmware (AP_Logger
LogStructure.h of each release; :data:`GENERATIONS`): "3.6" has ``TimeUS`` rows, MAG/MAG2/MAG3
without ``I``, the motor term as ``MOfsX..Z``, PARM without ``Default`` and no COMPASS_SCALE;
"3.2" has ``TimeMS`` rows, PARM rows of just ``Name,Value``, the old GPS layout and no soft-iron
parameters at all (offsets only: the matrix in force is the identity).
MAG.MagX..Z is the *corrected* field in milligauss, int16, exactly as the firmware logs it
(AP_Compass_Logging.cpp): ``corrected = M · (s · (raw + OFS)) + MO`` (ardupilot.md §2.1; before 4.0
``M · (raw + OFS + MO)``, and the logs here have MO = 0 — tests/test_replay_dataflash_generations.py
writes its own rows with a motor term to check that order). That
forward model is written out here on purpose rather than taken from ``gcs_magcal.firmware``, so
the replay test checks the tool's un-apply against an independent statement of the firmware.

Run ``python recordings/make_dataflash.py`` to regenerate ``ardupilot_dataflash.bin`` + ``.json``.
"""

from __future__ import annotations

import datetime as dt
import json
import struct
import sys
from pathlib import Path

import numpy as np

HEAD = b"\xa3\x95"
FMT_TYPE = 128
#: struct letters for the DataFlash format characters this writer uses
_STRUCT = {"Q": "Q", "B": "B", "h": "h", "I": "I", "f": "f", "N": "16s", "n": "4s", "Z": "64s",
           "L": "i", "e": "i", "E": "I", "c": "h", "C": "H", "H": "H", "i": "i"}
#: what each firmware generation logs (time column, PARM layout, MAG layout, parameters it has)
GENERATIONS = {
    "4.x": {"time": "TimeUS", "parm": ("QNff", "TimeUS,Name,Value,Default"), "motor": "MOX,MOY,MOZ",
            "soft_iron": True, "scale": True},
    "3.6": {"time": "TimeUS", "parm": ("QNf", "TimeUS,Name,Value"), "motor": "MOfsX,MOfsY,MOfsZ",
            "soft_iron": True, "scale": False},
    "3.2": {"time": "TimeMS", "parm": ("Nf", "Name,Value"), "motor": "MOfsX,MOfsY,MOfsZ",
            "soft_iron": False, "scale": False},
}
_GPS_EPOCH = dt.datetime(1980, 1, 6)


class DataFlashWriter:
    """Append FMT-described messages to a DataFlash binary log."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._formats: dict[str, tuple[int, struct.Struct]] = {}
        self._next_type = 129
        self._write_fmt(FMT_TYPE, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns")

    def _write_fmt(self, type_id: int, name: str, fmt: str, columns: str) -> None:
        packer = struct.Struct("<" + "".join(_STRUCT[c] for c in fmt))
        length = 3 + packer.size
        self._formats[name] = (type_id, packer)
        payload = struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), columns.encode())
        self._file.write(HEAD + bytes([FMT_TYPE]) + payload)

    def define(self, name: str, fmt: str, columns: str) -> None:
        self._write_fmt(self._next_type, name, fmt, columns)
        self._next_type += 1

    def write(self, name: str, *values: object) -> None:
        type_id, packer = self._formats[name]
        packed = [v.encode() if isinstance(v, str) else v for v in values]
        self._file.write(HEAD + bytes([type_id]) + packer.pack(*packed))

    def close(self) -> None:
        self._file.close()


def _rot_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body → NED rotation for ZYX Euler angles (MAVLink ATTITUDE convention)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, sr * cp, cr * cp],
    ])


def _symmetric(diag: list[float], offdiag: list[float]) -> np.ndarray:
    """ArduPilot's layout: [[X, ox, oy], [ox, Y, oz], [oy, oz, Z]] (ardupilot.md §0)."""
    (dx, dy, dz), (ox, oy, oz) = diag, offdiag
    return np.array([[dx, ox, oy], [ox, dy, oz], [oy, oz, dz]])


def _compass_params(index: int, ofs_mg: list[float], dia: list[float], odi: list[float], scale: float,
                    gen: dict | None = None) -> dict:
    gen = gen or GENERATIONS["4.x"]
    suffix = "" if index == 0 else str(index + 1)
    params = {}
    for axis, o, d, od in zip("XYZ", ofs_mg, dia, odi, strict=True):
        params[f"COMPASS_OFS{suffix}_{axis}"] = o
        if gen["soft_iron"]:
            params[f"COMPASS_DIA{suffix}_{axis}"] = d
            params[f"COMPASS_ODI{suffix}_{axis}"] = od
        params[f"COMPASS_MOT{suffix}_{axis}"] = 0.0
    if gen["scale"]:
        params[f"COMPASS_SCALE{suffix}"] = scale
    return params


#: per compass: device id, the true error (offset b µT and matrix A of corrected = A (raw − b)),
#: and the calibration in force before and after a mid-log parameter change (OFS mG, DIA, ODI, SCALE)
COMPASSES = [
    {"device_id": 97539, "offset_ut": [31.0, -18.5, 44.0],
     "diag": [1.04, 0.97, 1.08], "offdiag": [0.03, -0.02, 0.015],
     "before": ([-250.0, 120.0, -300.0], [1.02, 0.99, 1.05], [0.01, 0.0, 0.01], 1.0),
     "after": ([-300.0, 180.0, -420.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], 0.0)},
    {"device_id": 131874, "offset_ut": [-12.0, 26.0, -8.5],
     "diag": [0.95, 1.06, 1.01], "offdiag": [-0.025, 0.01, 0.02],
     "before": ([100.0, -200.0, 60.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], 0.0),
     "after": ([130.0, -250.0, 90.0], [0.97, 1.03, 0.99], [-0.01, 0.02, 0.0], 1.05)},
    {"device_id": 263178, "offset_ut": [5.5, 9.0, -22.0],
     "diag": [1.01, 1.02, 0.96], "offdiag": [0.01, 0.02, -0.03],
     "before": ([-40.0, -90.0, 200.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], 0.0),
     "after": ([-40.0, -90.0, 200.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], 0.0)},
]
LAT_DEG, LON_DEG, ALT_M = -35.363261, 149.165230, 584.0
START = dt.datetime(2026, 6, 1, 10, 0, 0)


def write_log(path: Path, *, legacy: bool = False, generation: str = "4.x", duration_s: float = 90.0,
              rate_hz: float = 10.0, noise_ut: float = 0.25, seed: int = 7) -> dict:
    """Write the log to ``path``; return the sidecar dict (truth in µT, fitting frame = body)."""
    gen = GENERATIONS[generation]
    legacy = legacy or generation != "4.x"  # MAG/MAG2/MAG3 without an instance column before 4.0
    ms = gen["time"] == "TimeMS"
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from gcs_magcal.geomag import earth_field

    rng = np.random.default_rng(seed)
    field_ned_ut = earth_field(LAT_DEG, LON_DEG, ALT_M, START.date()).ned_ut
    strength_ut = float(np.linalg.norm(field_ned_ut))
    log = DataFlashWriter(path)
    log.define("PARM", *gen["parm"])
    if ms:  # ArduPilot 3.2: GPS status first, times in ms
        log.define("GPS", "BIHBcLLeeEefI", "Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T")
        log.define("ATT", "IccccCCCC", "TimeMS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw")
    else:
        log.define("GPS", "QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U")
        log.define("ATT", "QccccCCCC", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw")
    mag_names = ["MAG", "MAG2", "MAG3"] if legacy else ["MAG"]
    for name in mag_names:
        if ms:
            log.define(name, "Ihhhhhhhhh", f"TimeMS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,{gen['motor']}")
        elif legacy:
            log.define(name, "QhhhhhhhhhB", f"TimeUS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,{gen['motor']},Health")
        else:
            log.define(name, "QBhhhhhhhhhBI", "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S")

    def stamp(time_us: int) -> int:
        return time_us // 1000 if ms else time_us

    def params_for(stage: str) -> dict:
        params = {"COMPASS_MOTCT": 0.0, "AHRS_ORIENTATION": 0.0}
        for i, c in enumerate(COMPASSES):
            params.update(_compass_params(i, *c[stage], gen=gen))
            suffix = "" if i == 0 else str(i + 1)
            params[f"COMPASS_DEV_ID{suffix}"] = float(c["device_id"])
            params[f"COMPASS_ORIENT{suffix}"] = 0.0
            params[f"COMPASS_USE{suffix}"] = 1.0
        return params

    def log_params(time_us: int, params: dict, only_changed_from: dict | None = None) -> None:
        for name, value in sorted(params.items()):
            if only_changed_from is None or only_changed_from.get(name) != value:
                row = {"Name": name, "Value": value, "TimeUS": time_us, "Default": 0.0}
                log.write("PARM", *(row[c] for c in gen["parm"][1].split(",")))

    t0_us = 2_000_000
    in_force = params_for("before")
    log_params(t0_us - 500_000, in_force)
    gps_s = (START - _GPS_EPOCH).total_seconds() + 18.0  # GPS time runs 18 s ahead of UTC
    true_matrices = [_symmetric(c["diag"], c["offdiag"]) for c in COMPASSES]
    n = int(duration_s * rate_hz)
    change_at = n // 2
    for k in range(n):
        t = k / rate_hz
        time_us = t0_us + int(t * 1e6)
        if k == change_at:  # a calibration written mid-log: replay must follow it
            new = params_for("after")
            log_params(time_us, new, only_changed_from=in_force)
            in_force = new
        if k % int(rate_hz) == 0:
            tow_ms = int(((gps_s + t) % 604800) * 1000)
            week = int((gps_s + t) // 604800)
            if ms:
                log.write("GPS", 3, tow_ms, week, 12, 80, int(LAT_DEG * 1e7), int(LON_DEG * 1e7), 0,
                          int(ALT_M * 100), 0, 0, 0.0, stamp(time_us))
            else:
                log.write("GPS", time_us, 0, 3, tow_ms, week, 12, 80, int(LAT_DEG * 1e7), int(LON_DEG * 1e7),
                          int(ALT_M * 100), 0.0, 0.0, 0.0, 0.0, 1)
        roll, pitch, yaw = 0.9 * t, 1.45 * np.sin(0.37 * t), 0.31 * t
        log.write("ATT", stamp(time_us), 0, int(np.degrees(np.arctan2(np.sin(roll), np.cos(roll))) * 100), 0,
                  int(np.degrees(pitch) * 100), 0, int(np.degrees(yaw % (2 * np.pi)) * 100), 0, 0)
        body_ut = _rot_zyx(roll, pitch, yaw).T @ field_ned_ut
        for i, c in enumerate(COMPASSES):
            raw_ut = np.linalg.solve(true_matrices[i], body_ut + rng.normal(0.0, noise_ut, 3)) + c["offset_ut"]
            suffix = "" if i == 0 else str(i + 1)
            ofs_mg = np.array([in_force[f"COMPASS_OFS{suffix}_{a}"] for a in "XYZ"])
            # a generation without a parameter applies its identity (no matrix, scale 1)
            M = _symmetric([in_force.get(f"COMPASS_DIA{suffix}_{a}", 1.0) for a in "XYZ"],
                           [in_force.get(f"COMPASS_ODI{suffix}_{a}", 0.0) for a in "XYZ"])
            scale = in_force.get(f"COMPASS_SCALE{suffix}", 1.0)
            s = scale if 1 / 1.5 <= scale <= 1.5 else 1.0
            corrected_mg = M @ (s * (raw_ut * 10.0 + ofs_mg))
            mag = np.trunc(corrected_mg).astype(int).tolist()  # int16 cast truncates, as the firmware does
            ofs = np.rint(ofs_mg).astype(int).tolist()
            if ms:
                log.write(mag_names[i], stamp(time_us) + i, *mag, *ofs, 0, 0, 0)
            elif legacy:
                log.write(mag_names[i], time_us + i * 100, *mag, *ofs, 0, 0, 0, 1)
            else:
                log.write("MAG", time_us + i * 100, i, *mag, *ofs, 0, 0, 0, 1, time_us)
    log.close()
    return {
        "format": "dataflash",
        "autopilot": "ardupilot",
        "description": f"ArduPilot {generation} DataFlash log ({gen['time']} rows, "
                       f"{'MAG with I' if not legacy else 'MAG/MAG2/MAG3'}, PARM {gen['parm'][1]}"
                       f"{'' if gen['soft_iron'] else ', offsets only'}), three compasses, a smooth tumble; the "
                       "calibration in force changes half-way through (PARM), so replay must un-apply the one in "
                       "force at each sample",
        "generation": generation,
        "generator": "recordings/make_dataflash.py",
        "duration_s": duration_s,
        "mag_rate_hz": rate_hz,
        "noise_ut": noise_ut,
        "field_ned_ut": field_ned_ut.tolist(),
        "field_strength_ut": strength_ut,
        "position": {"lat_deg": LAT_DEG, "lon_deg": LON_DEG, "alt_m": ALT_M},
        "expect": "ok",
        "compasses": [
            {"instance": i, "device_id": c["device_id"],
             "calibration": {"offset_ut": c["offset_ut"], "matrix": true_matrices[i].tolist(),
                             "field_strength_ut": strength_ut}}
            for i, c in enumerate(COMPASSES)
        ],
    }


def damage(path: Path, out: Path, *, seed: int = 11) -> int:
    """A copy of ``path`` with three bursts of junk inserted and a record cut at the end (a log
    copied from a failing SD card); returns the number of damaged stretches written."""
    rng = np.random.default_rng(seed)
    data = bytearray(path.read_bytes())
    for at in sorted(rng.integers(len(data) // 4, 3 * len(data) // 4, 3).tolist(), reverse=True):
        data[at:at] = rng.integers(0, 256, 600, dtype=np.uint8).tobytes()
    out.write_bytes(bytes(data[:-7]))
    return 3


def main() -> None:
    here = Path(__file__).resolve().parent
    for name, generation in (("ardupilot_dataflash", "4.x"), ("ardupilot_dataflash_3_6", "3.6"),
                             ("ardupilot_dataflash_3_2", "3.2")):
        out = here / f"{name}.bin"
        sidecar = write_log(out, generation=generation)
        out.with_suffix(".json").write_text(json.dumps(sidecar, indent=2) + "\n")
        print(f"wrote {out} ({out.stat().st_size} bytes) and its sidecar")
    damaged = here / "ardupilot_dataflash_damaged.bin"
    sidecar["description"] = ("ardupilot_dataflash.bin with three bursts of junk inserted and the last record cut "
                              "(a log copied from a failing card): it still calibrates, the damage is counted")
    sidecar["damaged_stretches"] = damage(here / "ardupilot_dataflash.bin", damaged)
    damaged.with_suffix(".json").write_text(json.dumps(sidecar, indent=2) + "\n")
    print(f"wrote {damaged} ({damaged.stat().st_size} bytes) and its sidecar")


if __name__ == "__main__":
    main()

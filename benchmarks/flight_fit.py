"""Calibrating from a flight: the gravity-referenced fit against a MAGFit-style baseline.

    python benchmarks/flight_fit.py [--trials 100] [--seed 1] [--skip-speed] [--size-mb 100]

(a) Monte-Carlo flights with known truth (``synthetic.flight_history``: box legs, banked
    circles both ways, climb and descent, current following thrust; and H4's scripted
    ``sim.motion.Flight`` when the simulator has it), σ = 0.3 µT per axis,
    roll/pitch noise 0.2°, a soft iron up to 5 %, offsets up to 30 µT and a motor term up to
    2 µT/A. The yaw the baseline gets is the EKF's: it is the true yaw plus the heading error
    of the calibration in force, which is 30° wrong at hover current (plus 0.5° noise).
(b) The two ArduPilot SITL flights (`flight_box_A/B`, .tlog and .bin), read with pymavlink;
    errors against the ideal parameters of their JSON. SIMSTATE / SIM (true attitude) is read
    only to evaluate the heading after calibration.
(c) Heavy mode with attitude: yaw + tilt ≤ 20°, 600 samples, σ 0.5 µT, H given
    (benchmarks/fit_accuracy.py's scenario; the attitude-free fit reaches 1.49° there).
(d) Speed: 360 000 samples (2 h at 50 Hz) through fit_aided, with and without the gyros' heading.
(e) The whole ``gcs-magcal replay LOG --flight`` of a ~100 MB flight tlog (``long_flight_log``).

"ours" is the fit the tool makes when the log has the gyros' rates (the heading equation too,
its heading free per segment); "ours, yaw-free" the norm and vertical equations alone.

The baseline re-implements the equation-error linear least squares of MAGFit / pymavlink
``magfit_WMM.py``: expected body field Rᵀ(roll, pitch, EKF yaw) · B_IGRF = A raw + d + m t,
solved for symmetric A, d and m (12 unknowns, 3 equations per sample); OFS = A⁻¹ d.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

from gcs_magcal import Calibration
from gcs_magcal.attitude import q_from_euler, q_to_matrices
from gcs_magcal.fit import fit
from gcs_magcal.fit import synthetic as syn
from gcs_magcal.fit.aided import down_in_body, fit_aided, flight_mask
from gcs_magcal.fit.pairing import Series, angle_at, fit_with_lag, gyro_heading
from gcs_magcal.geomag import earth_field

DATA = Path("/work/shared/datasets/ardupilot-sitl")
MG = 0.1  # µT per mG
TARGETS = {"offset_ut": 0.5, "motor_rel": 0.05, "heading_p95_deg": 1.0, "baseline_ratio": 0.5}


# ---------------------------------------------------------------------------------------------
# Baseline: MAGFit-style equation error with the EKF's yaw


def _sym_design(raw: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows of (A raw) per component for the 6 symmetric entries (xx, yy, zz, xy, xz, yz)."""
    n = len(raw)
    x, y, z = raw.T
    zero = np.zeros(n)
    return np.stack([np.column_stack([x, zero, zero, y, z, zero]),
                     np.column_stack([zero, y, zero, x, zero, z]),
                     np.column_stack([zero, zero, z, zero, x, y])], axis=1)  # (N, 3, 6)


def baseline_fit(raw: NDArray, roll: NDArray, pitch: NDArray, yaw: NDArray, ned_ut: NDArray,
                 current: NDArray | None) -> tuple[Calibration, NDArray[np.float64]]:
    """(calibration b, A; ArduPilot-style compensation m, µT per unit, added after A(raw − b))."""
    rot = q_to_matrices(q_from_euler(roll, pitch, yaw))
    expected = np.einsum("nji,j->ni", rot, ned_ut)
    n = len(raw)
    cols = [_sym_design(raw), np.broadcast_to(np.eye(3), (n, 3, 3))]
    if current is not None:
        cols.append(np.eye(3)[None] * current[:, None, None])
    m = np.concatenate(cols, axis=2).reshape(3 * n, -1)
    sol = np.linalg.lstsq(m, expected.reshape(-1), rcond=None)[0]
    w = sol[:6]
    a = np.array([[w[0], w[3], w[4]], [w[3], w[1], w[5]], [w[4], w[5], w[2]]])
    d = sol[6:9]
    mot = sol[9:12] if current is not None else np.zeros(3)
    return Calibration(-np.linalg.solve(a, d), a, float(np.linalg.norm(ned_ut))), mot


# ---------------------------------------------------------------------------------------------
# (a) Monte-Carlo


def level_heading_errors(true_cal: Calibration, true_comp: NDArray, cal: Calibration, comp: NDArray,
                         current: float, ned: NDArray, step_deg: float = 2.0) -> NDArray[np.float64]:
    """Heading error (deg) of a level vehicle over a turn, calibrated by (cal, comp) at ``current``
    when (true_cal, true_comp) is the truth (compensations added after the correction)."""
    psi = np.radians(np.arange(0.0, 360.0, step_deg))
    c, s = np.cos(psi), np.sin(psi)
    body = np.stack([c * ned[0] + s * ned[1], -s * ned[0] + c * ned[1], np.full_like(psi, ned[2])], axis=1)
    raw = true_cal.uncorrect(body - true_comp * current)
    seen = cal.correct(raw) + comp * current
    err = np.arctan2(-seen[:, 1], seen[:, 0]) - np.arctan2(-body[:, 1], body[:, 0])
    return np.degrees((err + np.pi) % (2 * np.pi) - np.pi)


@dataclass
class Trial:
    offset_err: dict[str, float]
    matrix_err: dict[str, float]
    motor_rel: dict[str, float]
    heading: dict[str, NDArray[np.float64]]
    before_deg: float
    offset_std_ut: dict[str, float] = field(default_factory=dict)  # each aided fit's own √trace(Cov b)


def _wrong_yaw_offset(true_cal: Calibration, comp: NDArray, ned: NDArray, current: float) -> Calibration:
    """A calibration in force whose worst level heading error is 30°: the true one (motor
    compensation included) with an extra horizontal offset (found by bisection on its size)."""
    lo, hi = 0.0, 2.0 * float(np.linalg.norm(ned))
    direction = np.array([1.0, 0.6, 0.0]) / np.linalg.norm([1.0, 0.6, 0.0])
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        cal = Calibration(true_cal.offset + direction * mid, true_cal.matrix, true_cal.field_strength)
        worst = np.max(np.abs(level_heading_errors(true_cal, comp, cal, comp, current, ned)))
        lo, hi = (mid, hi) if worst < 30.0 else (lo, mid)
    return Calibration(true_cal.offset + direction * lo, true_cal.matrix, true_cal.field_strength)


def sim_flight_history(rng: np.random.Generator, rate_hz: float = 10.0) -> dict[str, NDArray[np.float64]]:
    """H4's simulated quadcopter flight (``gcs_magcal.sim.motion.Flight``), airborne above 3 m,
    at ``rate_hz``, with 1.5° of gusts on roll and pitch (the script itself is smooth)."""
    from gcs_magcal.sim.motion import FLIGHT_RATE_HZ, Flight

    fl = Flight()
    step = max(1, int(FLIGHT_RATE_HZ // rate_hz))
    keep = np.flatnonzero(-fl.position_ned_m[:, 2] > 3.0)[::step]
    rot = q_to_matrices(fl.q[keep])
    roll = np.arctan2(rot[:, 2, 1], rot[:, 2, 2]) + np.radians(1.5) * rng.standard_normal(len(keep))
    pitch = -np.arcsin(np.clip(rot[:, 2, 0], -1, 1)) + np.radians(1.5) * rng.standard_normal(len(keep))
    yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    return {"time_s": fl.t_s[keep], "roll": roll, "pitch": pitch, "yaw": yaw, "current_a": fl.current_a[keep]}


#: the gyros' heading in the simulated flights: a constant rate bias up to this (°/s; the SITL
#: IMU's is 0.19 °/s) and a random walk of this many °/√s
GYRO_BIAS_DEG_S = 0.2
GYRO_WALK_DEG_RT_S = 0.05


def gyro_heading_of(rng: np.random.Generator, time_s: NDArray, true_yaw: NDArray) -> NDArray[np.float64]:
    """What integrated gyros give: the true heading from an unknown start, with a constant bias
    and a random walk. Never the compass, unlike the EKF yaw below."""
    dt = np.diff(time_s, prepend=time_s[0])
    walk = np.cumsum(np.radians(GYRO_WALK_DEG_RT_S) * np.sqrt(dt) * rng.standard_normal(len(time_s)))
    bias = np.radians(rng.uniform(-GYRO_BIAS_DEG_S, GYRO_BIAS_DEG_S))
    return rng.uniform(-np.pi, np.pi) + np.unwrap(true_yaw) + bias * (time_s - time_s[0]) + walk


def simulated_trial(rng: np.random.Generator, ned: NDArray, noise_ut: float = 0.3, duration_s: float = 180.0,
                    motion: str = "synthetic", rate_hz: float = 10.0) -> Trial:
    f = sim_flight_history(rng, rate_hz) if motion == "sim" else syn.flight_history(rng, duration_s, rate_hz)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    e_true = (q * (1 + rng.uniform(-0.05, 0.05, 3))) @ q.T  # raw = E⁻¹ h + ...  (A = E)
    a_true = e_true
    b_true = rng.uniform(-30, 30, 3)
    interference = rng.normal(size=3)
    interference *= rng.uniform(0.5, 2.0) / np.linalg.norm(interference)  # µT/A in the corrected frame
    k_true = np.linalg.solve(a_true, interference)  # raw-frame motor vector
    comp_true = -interference
    true_cal = Calibration(b_true, a_true, float(np.linalg.norm(ned)))
    rot = q_to_matrices(q_from_euler(f["roll"], f["pitch"], f["yaw"]))
    h = np.einsum("nji,j->ni", rot, ned)
    t = f["current_a"]
    raw = true_cal.uncorrect(h) + np.outer(t, k_true) + rng.normal(scale=noise_ut, size=h.shape)
    roll_m = f["roll"] + np.radians(0.2) * rng.standard_normal(len(t))
    pitch_m = f["pitch"] + np.radians(0.2) * rng.standard_normal(len(t))
    # the EKF's yaw follows the calibration in force (30° off at its worst heading)
    hover = 28.0
    in_force = _wrong_yaw_offset(true_cal, comp_true, ned, hover)
    seen = in_force.correct(raw) + np.outer(t, comp_true)
    down = down_in_body(roll_m, pitch_m)
    yaw_err = _tilt_compensated_yaw(seen, roll_m, pitch_m) - _tilt_compensated_yaw(h, f["roll"], f["pitch"])
    yaw_ekf = f["yaw"] + yaw_err + np.radians(0.5) * rng.standard_normal(len(t))
    gyro = gyro_heading_of(rng, f["time_s"], f["yaw"])
    aided = {"ours": fit_aided(raw, down, ned, t, heading_rad=gyro, time_s=f["time_s"]),
             "ours, yaw-free": fit_aided(raw, down, ned, t)}
    base_cal, base_comp = baseline_fit(raw, roll_m, pitch_m, yaw_ekf, ned, t)
    fits = {name: (res.calibration, res.compensation if res.compensation is not None else np.zeros(3))
            for name, res in aided.items()}
    fits["baseline"] = (base_cal, base_comp)
    out = Trial({}, {}, {}, {}, float(np.max(np.abs(level_heading_errors(true_cal, comp_true, in_force,
                                                                          comp_true, hover, ned)))))
    out.offset_std_ut = {name: float(np.linalg.norm(res.offset_std)) for name, res in aided.items()}
    currents = np.linspace(13.0, 46.0, 12)
    for name, (cal, comp) in fits.items():
        out.offset_err[name] = float(np.linalg.norm(cal.offset - b_true))
        out.matrix_err[name] = float(np.max(np.abs(cal.matrix - a_true)))
        out.motor_rel[name] = float(np.linalg.norm(comp - comp_true) / np.linalg.norm(comp_true))
        out.heading[name] = np.concatenate([np.abs(level_heading_errors(true_cal, comp_true, cal, comp, c, ned))
                                            for c in currents])
    return out


def _tilt_compensated_yaw(body: NDArray, roll: NDArray, pitch: NDArray) -> NDArray[np.float64]:
    """Magnetic heading from a body field and roll/pitch (ArduPilot calculate_heading)."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    hx = body[:, 0] * cp + body[:, 1] * sr * sp + body[:, 2] * cr * sp
    hy = body[:, 1] * cr - body[:, 2] * sr
    return np.arctan2(-hy, hx)


FITS = ("ours", "ours, yaw-free", "baseline")


def monte_carlo(trials: int, seed: int, ned: NDArray) -> list[str]:
    md = [f"## (a) Simulated flights: {trials} Monte-Carlo trials per row\n",
          "Roll/pitch noise 0.2° (white, per sample), soft iron ±5 %, offsets ±30 µT, motor term 0.5–2 µT/A, "
          "current 13–46 A (`synthetic.flight_history`: four box legs, two circles banked both ways, climb, "
          "descent). Calibration in force: 30° of heading wrong at its worst heading; the baseline's yaw is "
          "the EKF yaw that calibration produces (tilt-compensated heading + 0.5° noise). *ours*: the fit "
          "the tool makes when the log has the gyros (ATTITUDE rates / IMU): norm, vertical and heading "
          "equations, the heading free per 10 s segment, its change from the gyros (a bias up to "
          f"±{GYRO_BIAS_DEG_S:g} °/s and a {GYRO_WALK_DEG_RT_S:g} °/√s random walk, both unknown to the fit); "
          "*ours, yaw-free*: norm and vertical only (a log without rates). Heading errors: level vehicle, "
          "360°, at 12 currents 13–46 A. The first row carries the targets; the predicted σ is the fit's "
          "own √trace(Cov b), median over the trials.\n",
          "ArduPilot's compass runs at 10 Hz (Copter reads it in its 10 Hz battery/compass task; the SITL "
          "logs: MAG 10 Hz, RAW_IMU 20 Hz repeating values); PX4 publishes its magnetometers at about "
          "50 Hz (SCALED_IMU / HIGHRES_IMU measured at 49.4 / 49.6 Hz on SITL, "
          "`reference/px4-gcs-peers.md`). The 50 Hz rows keep the noise white per sample, which flatters "
          "them: a real EKF's tilt error is correlated over seconds.\n",
          "| flight, rate, σ | fit | offset err p95 (µT) | predicted σ(b) (µT) | matrix err p95 | motor err p95 (%) "
          "| heading p95 (°) | heading max (°) |",
          "|---|---|---:|---:|---:|---:|---:|---:|"]
    verdict = []
    rows = [("180 s, 10 Hz, σ 0.3 µT", 0.3, 180.0, "synthetic", 10.0),
            ("180 s, 10 Hz, σ 0.15 µT", 0.15, 180.0, "synthetic", 10.0),
            ("360 s, 10 Hz, σ 0.3 µT", 0.3, 360.0, "synthetic", 10.0),
            ("180 s, 50 Hz, σ 0.3 µT", 0.3, 180.0, "synthetic", 50.0)]
    with contextlib.suppress(ImportError):  # H4's simulated flight, when the sim has it
        from gcs_magcal.sim.motion import Flight  # noqa: F401

        rows += [("sim.motion.Flight, 10 Hz, σ 0.3 µT", 0.3, 0.0, "sim", 10.0),
                 ("sim.motion.Flight, 50 Hz, σ 0.3 µT", 0.3, 0.0, "sim", 50.0)]
    for label, noise, duration, motion, rate in rows:
        rng = np.random.default_rng(seed)
        res = [simulated_trial(rng, ned, noise, duration, motion, rate) for _ in range(trials)]
        summary = {}
        for name in FITS:
            off = np.percentile([r.offset_err[name] for r in res], 95)
            mat = np.percentile([r.matrix_err[name] for r in res], 95)
            mot = 100 * np.percentile([r.motor_rel[name] for r in res], 95)
            hd = np.concatenate([r.heading[name] for r in res])
            summary[name] = (off, mot, float(np.percentile(hd, 95)))
            pred = f"{np.median([r.offset_std_ut[name] for r in res]):.3f}" if name != "baseline" else "—"
            md.append(f"| {label} | {name} | {off:.3f} | {pred} | {mat:.4f} | {mot:.2f} | "
                      f"{np.percentile(hd, 95):.3f} | {hd.max():.2f} |")
        print(f"  {label}: done", flush=True)
        if not verdict:
            o, b = summary["ours"], summary["baseline"]
            verdict = [f"- offset p95 {o[0]:.3f} µT ≤ 0.5 µT: **{_met(o[0] <= TARGETS['offset_ut'])}** "
                       f"(yaw-free: {summary['ours, yaw-free'][0]:.3f} µT)",
                       f"- motor term p95 {o[1]:.2f} % ≤ 5 %: **{_met(o[1] <= 100 * TARGETS['motor_rel'])}**",
                       f"- heading p95 {o[2]:.3f}° ≤ 1°: **{_met(o[2] <= TARGETS['heading_p95_deg'])}**",
                       f"- heading p95 ours / baseline = {o[2] / b[2]:.3f} ≤ 0.5: "
                       f"**{_met(o[2] <= TARGETS['baseline_ratio'] * b[2])}**",
                       f"- (median worst level heading error of the calibration in force: "
                       f"{np.median([r.before_deg for r in res]):.1f}°)"]
    return [*md, "", *verdict, ""]


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


# ---------------------------------------------------------------------------------------------
# (b) SITL flights


@dataclass
class FlightLog:
    """Arrays from one log, boot time in seconds. mag in mG as streamed (calibration in force)."""

    mag_t: NDArray
    mag_mg: NDArray
    att_t: NDArray
    att: NDArray  # roll, pitch, yaw (rad)
    rate_t: NDArray
    rate_dps: NDArray  # |ω|
    cur_t: NDArray
    current_a: NDArray
    pos_t: NDArray
    rel_alt_m: NDArray
    gps_t: NDArray
    gps_ok: NDArray
    lat: float
    lon: float
    alt_m: float
    date: dt.date
    params: dict[str, float]
    true_t: NDArray
    true_att: NDArray  # evaluation only
    gyro_t: NDArray
    gyro: NDArray  # body rates p, q, r (rad/s)


def read_tlog(path: Path) -> FlightLog:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    mag, att, cur, pos, gps, sim, rate, gyro = [], [], [], [], [], [], [], []
    params: dict[str, float] = {}
    unix0 = None
    while True:
        msg = conn.recv_match(type=["RAW_IMU", "ATTITUDE", "BATTERY_STATUS", "GLOBAL_POSITION_INT",
                                    "GPS_RAW_INT", "SIMSTATE", "PARAM_VALUE", "SYSTEM_TIME"])
        if msg is None:
            break
        if msg.get_srcSystem() != 1:
            continue
        kind = msg.get_type()
        if kind == "RAW_IMU":
            mag.append((msg.time_usec * 1e-6, msg.xmag, msg.ymag, msg.zmag))
        elif kind == "ATTITUDE":
            t = msg.time_boot_ms * 1e-3
            att.append((t, msg.roll, msg.pitch, msg.yaw))
            rate.append((t, math.degrees(math.sqrt(msg.rollspeed**2 + msg.pitchspeed**2 + msg.yawspeed**2))))
            gyro.append((t, msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        elif kind == "BATTERY_STATUS":
            cur.append((conn.timestamp, msg.current_battery * 0.01))
        elif kind == "GLOBAL_POSITION_INT":
            pos.append((msg.time_boot_ms * 1e-3, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                        msg.relative_alt * 1e-3))
        elif kind == "GPS_RAW_INT":
            gps.append((conn.timestamp, msg.fix_type >= 3))
        elif kind == "SIMSTATE":
            sim.append((conn.timestamp, msg.roll, msg.pitch, msg.yaw))
        elif kind == "PARAM_VALUE" and msg.param_id.startswith(("COMPASS_", "BATT_")):
            params[msg.param_id] = float(msg.param_value)
        elif kind == "SYSTEM_TIME" and unix0 is None and msg.time_unix_usec:
            unix0 = msg.time_unix_usec * 1e-6
    # BATTERY_STATUS, GPS_RAW_INT and SIMSTATE carry no boot time: map the tlog clock to boot time
    ref = json.loads(path.with_suffix(".json").read_text())["tlog_clock_reference"]
    to_boot = ref["boot_us"] * 1e-6 - ref["tlog_unix_us"] * 1e-6
    cur_a = np.array(cur)
    gps_a = np.array(gps, dtype=float)
    sim_a = np.array(sim)
    m = np.array(mag)
    keep = np.r_[True, np.any(np.diff(m[:, 1:], axis=0) != 0, axis=1)] & np.any(m[:, 1:] != 0, axis=1)
    m = m[keep]
    p = np.array(pos)
    first = p[p[:, 1] != 0][0]
    date = dt.datetime.fromtimestamp(unix0 or ref["tlog_unix_us"] * 1e-6, dt.UTC).date()
    a = np.array(att)
    r = np.array(rate)
    w = np.array(gyro)
    return FlightLog(m[:, 0] - 0.05, m[:, 1:], a[:, 0], a[:, 1:], r[:, 0], r[:, 1], cur_a[:, 0] + to_boot,
                     cur_a[:, 1], p[:, 0], p[:, 4], gps_a[:, 0] + to_boot, gps_a[:, 1], float(first[1]),
                     float(first[2]), float(first[3]), date, params, sim_a[:, 0] + to_boot, sim_a[:, 1:],
                     w[:, 0], w[:, 1:])


def read_bin(path: Path) -> FlightLog:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    mag, att, cur, pos, gps, sim, rate, gyro = [], [], [], [], [], [], [], []
    params: dict[str, float] = {}
    date = None
    while True:
        msg = conn.recv_match(type=["MAG", "ATT", "BAT", "POS", "GPS", "SIM", "IMU", "PARM"])
        if msg is None:
            break
        kind = msg.get_type()
        t = msg.TimeUS * 1e-6 if hasattr(msg, "TimeUS") else None
        if kind == "MAG" and msg.I == 0:
            mag.append((t - 0.05, msg.MagX - msg.MOX, msg.MagY - msg.MOY, msg.MagZ - msg.MOZ))
        elif kind == "ATT":
            att.append((t, *(math.radians(v) for v in (msg.Roll, msg.Pitch, msg.Yaw))))
        elif kind == "IMU" and msg.I == 0:
            rate.append((t, math.degrees(math.sqrt(msg.GyrX**2 + msg.GyrY**2 + msg.GyrZ**2))))
            gyro.append((t, msg.GyrX, msg.GyrY, msg.GyrZ))
        elif kind == "BAT":
            cur.append((t, msg.Curr))
        elif kind == "POS":
            pos.append((t, msg.Lat, msg.Lng, msg.Alt, msg.RelHomeAlt))
        elif kind == "GPS" and msg.I == 0:
            gps.append((t, msg.Status >= 3))
            if date is None and msg.GWk:
                date = (dt.datetime(1980, 1, 6) + dt.timedelta(weeks=msg.GWk, milliseconds=msg.GMS)).date()
        elif kind == "SIM":
            sim.append((t, *(math.radians(v) for v in (msg.Roll, msg.Pitch, msg.Yaw))))
        elif kind == "PARM" and msg.Name.startswith(("COMPASS_", "BATT_")):
            params[msg.Name] = float(msg.Value)
    m, a, r, c, p, g, s, w = (np.array(v, dtype=float) for v in (mag, att, rate, cur, pos, gps, sim, gyro))
    m = m[np.any(m[:, 1:] != 0, axis=1)]
    return FlightLog(m[:, 0], m[:, 1:], a[:, 0], a[:, 1:], r[:, 0], r[:, 1], c[:, 0], c[:, 1], p[:, 0], p[:, 4],
                     g[:, 0], g[:, 1], float(p[0, 1]), float(p[0, 2]), float(p[0, 3]), date or dt.date.today(),
                     params, s[:, 0], s[:, 1:], w[:, 0], w[:, 1:])


def prepare(log: FlightLog) -> dict:
    """Raw µT (the calibration in force un-applied), gravity, current series and the pre-filter."""
    from gcs_magcal.firmware import get_firmware
    from gcs_magcal.firmware.base import MotorState

    fw = get_firmware("ardupilot")
    t = log.mag_t
    current = Series.of(log.cur_t, log.current_a)
    cur = current.at(t)
    raw = np.array([fw.unapply(m * MG, log.params, 0, motor=MotorState(current_a=float(c)))
                    for m, c in zip(log.mag_mg, cur, strict=True)])
    att = Series.of(log.att_t, log.att)
    roll_pitch = att.at(t)
    yaw = angle_at(Series.of(log.att_t, log.att[:, 2]), t)
    rate = Series.of(log.rate_t, log.rate_dps).at(t)
    height = Series.of(log.pos_t, log.rel_alt_m).at(t)
    gps = Series.of(log.gps_t, log.gps_ok).at(t) > 0.5
    mask, counts = flight_mask(len(t), rate_dps=rate, height_m=height, gps_ok=gps & current.covers(t),
                               attitude_age_s=att.age(t))
    field = earth_field(log.lat, log.lon, log.alt_m, log.date)
    true_yaw = angle_at(Series.of(log.true_t, log.true_att[:, 2]), t)
    gyro_rp = Series.of(log.att_t, log.att[:, :2]).at(log.gyro_t)
    heading = gyro_heading(log.gyro_t, log.gyro, gyro_rp[:, 0], gyro_rp[:, 1]).at(t)
    return {"heading": heading, "raw": raw, "roll": roll_pitch[:, 0], "pitch": roll_pitch[:, 1], "yaw": yaw,
            "current": cur,
            "current_series": current, "mask": mask, "counts": counts, "field": field, "true_yaw": true_yaw,
            "t": t}


def fit_ours(d: dict, heading: bool = True):
    """fit_aided on the pre-filtered samples, the current's delay chosen by fit_with_lag; with
    ``heading`` the gyros' heading adds the heading equation (segment headings free)."""
    m = d["mask"]
    raw, down, ned = d["raw"][m], down_in_body(d["roll"][m], d["pitch"][m]), d["field"].ned_ut
    psi, times = d["heading"][m], d["t"][m]

    def fit_at(idx, current):
        extra = {"heading_rad": psi[idx], "time_s": times[idx]} if heading else {}
        res = fit_aided(raw[idx], down[idx], ned, current, excluded=d["counts"], **extra)
        return res.noise_std, res

    lag, res = fit_with_lag(d["t"][m], d["current_series"], fit_at)
    d["current"] = d["current"].copy()
    d["current"][m] = d["current_series"].at(d["t"][m] - lag)
    return lag, res


def ideal(js: dict) -> dict:
    tr = js["truth"]
    k = tr["SIM_MAG1_SCALING"]
    e = np.array([[tr["SIM_MAG1_DIA_X"], tr["SIM_MAG1_ODI_X"], tr["SIM_MAG1_ODI_Y"]],
                  [tr["SIM_MAG1_ODI_X"], tr["SIM_MAG1_DIA_Y"], tr["SIM_MAG1_ODI_Z"]],
                  [tr["SIM_MAG1_ODI_Y"], tr["SIM_MAG1_ODI_Z"], tr["SIM_MAG1_DIA_Z"]]])
    return {"ofs_mg": k * np.array([tr[f"SIM_MAG1_OFS_{a}"] for a in "XYZ"]), "matrix": e / k,
            "mot_mg": -np.array([tr[f"SIM_MAG_MOT_{a}"] for a in "XYZ"])}


def sitl_rows(name: str) -> tuple[list[str], dict]:
    js = json.loads((DATA / f"{name}.json").read_text())
    want = ideal(js)
    rows, figures = [], {}
    for ext, reader in ((".tlog", read_tlog), (".bin", read_bin)):
        t0 = time.perf_counter()
        d = prepare(reader(DATA / f"{name}{ext}"))
        read_s = time.perf_counter() - t0
        m = d["mask"]
        ned = d["field"].ned_ut
        t1 = time.perf_counter()
        lag, ours = fit_ours(d)
        fit_s = time.perf_counter() - t1
        _, yaw_free = fit_ours(dict(d), heading=False)
        base_cal, base_comp = baseline_fit(d["raw"][m], d["roll"][m], d["pitch"][m], d["yaw"][m], ned,
                                           d["current"][m])
        for label, cal, comp in (("ours", ours.calibration, ours.compensation),
                                 ("ours, yaw-free", yaw_free.calibration, yaw_free.compensation),
                                 ("baseline", base_cal, base_comp)):
            comp = np.zeros(3) if comp is None else comp
            ofs_err = float(np.linalg.norm(-cal.offset / MG - want["ofs_mg"]))
            mot_rel = float(np.linalg.norm(comp / MG - want["mot_mg"]) / np.linalg.norm(want["mot_mg"]))
            mat_err = float(np.max(np.abs(cal.matrix - want["matrix"])))
            head = _heading_p95(d, cal, comp)
            figures[(ext, label)] = (ofs_err, mot_rel, mat_err)
            rows.append(f"| {name}{ext} | {label} | {ofs_err:.1f} | {100 * mot_rel:.1f} | {mat_err:.4f} | "
                        f"{head:.2f} | " + (f"{ours.model}, {ours.n_used}/{len(m)} used, left out "
                        f"{_counts(d['counts'])}; I {ours.inclination_deg:.2f}±{ours.inclination_std_deg:.2f}° "
                        f"(IGRF {ours.inclination_prior_deg:.2f}°), raw radius {ours.fitted_radius / MG:.1f} mG "
                        f"(IGRF {d['field'].strength_ut / MG:.1f}); current lag {1e3 * lag:.0f} ms; "
                        f"read {read_s:.2f} s, fit {1e3 * fit_s:.0f} ms"
                        if label == "ours" else {"baseline": "EKF yaw"}.get(label, "no gyros")) + " |")
    return rows, figures


def _counts(c: dict[str, int]) -> str:
    return ", ".join(f"{v} {k}" for k, v in c.items() if v) or "none"


def _heading_p95(d: dict, cal: Calibration, comp: NDArray) -> float:
    """p95 of |tilt-compensated heading − true heading − its median| over the used samples
    (the median removes the declination)."""
    m = d["mask"]
    c = cal.correct(d["raw"][m]) + np.outer(d["current"][m], comp)
    err = _tilt_compensated_yaw(c, d["roll"][m], d["pitch"][m]) - d["true_yaw"][m]
    err = np.angle(np.exp(1j * err))
    err = np.angle(np.exp(1j * (err - np.angle(np.mean(np.exp(1j * err))))))
    return float(np.degrees(np.percentile(np.abs(err), 95)))


def sitl_section() -> list[str]:
    md = ["## (b) ArduPilot SITL flights\n",
          "Errors against the JSON's ideal parameters: |COMPASS_OFS error| (mG), |COMPASS_MOT error| / "
          "|ideal| (%), max |matrix entry error|, and the heading p95 of the corrected field against the "
          "simulator's true yaw (after removing the mean declination) over the used samples.\n",
          "| log | fit | OFS err (mG) | MOT err (%) | matrix err | heading p95 (°) | notes |",
          "|---|---|---:|---:|---:|---:|---|"]
    verdict = []
    for name, ofs_target in (("flight_box_A", 5.0), ("flight_box_B", 5.0)):
        rows, fig = sitl_rows(name)
        md.extend(rows)
        for ext in (".tlog", ".bin"):
            o, mo, ma = fig[(ext, "ours")]
            verdict.append(f"- {name}{ext}: OFS {o:.1f} mG ≤ {ofs_target:g}: **{_met(o <= ofs_target)}**; "
                           f"MOT {100 * mo:.1f} % ≤ 5 %: **{_met(mo <= 0.05)}**; matrix {ma:.4f} ≤ 0.02: "
                           f"**{_met(ma <= 0.02)}**")
    md.append("")
    md.extend(verdict)
    md.append("")
    return md


# ---------------------------------------------------------------------------------------------
# (c) heavy mode with attitude, (d) speed


def heavy_section(trials: int, seed: int) -> list[str]:
    rng = np.random.default_rng(seed)
    inc = 64.0
    ned = 50.0 * syn.field_direction_ned(inc)
    head_aided, head_free = [], []
    for _ in range(trials):
        d, b = syn.random_distortion(rng)
        d = d * 50.0 / np.linalg.det(d) ** (1 / 3)
        n = 600
        yaw = rng.uniform(0, 2 * np.pi, n)
        tilt = np.arccos(rng.uniform(np.cos(np.radians(20)), 1.0, n))
        az = rng.uniform(0, 2 * np.pi, n)
        roll, pitch = tilt * np.cos(az), tilt * np.sin(az)
        rot = q_to_matrices(q_from_euler(roll, pitch, yaw))
        u = np.einsum("nji,j->ni", rot, ned) / 50.0
        raw = syn.samples(rng, u, d, b, 0.5)
        truth = Calibration(b, 50.0 * np.linalg.inv(d), 50.0)
        turn = syn.level_turn_directions(syn.level_turn_headings(), inc) * 50.0
        raw_turn = truth.uncorrect(turn)
        for out, res in ((head_aided, fit_aided(raw, down_in_body(roll, pitch), ned).calibration),
                         (head_free, fit(raw, field_strength=50.0, inclination_deg=inc).calibration)):
            err = syn.heading_rad(res.correct(raw_turn)) - syn.heading_rad(turn)
            out.append(np.degrees(np.abs(np.angle(np.exp(1j * err)))))
    pa, pf = np.percentile(np.concatenate(head_aided), 95), np.percentile(np.concatenate(head_free), 95)
    return ["## (c) Heavy mode with attitude\n",
            f"{trials} trials, yaw + tilt ≤ 20°, 600 samples, σ 0.5 µT, H = 50 µT given, inclination 64°, "
            "roll/pitch exact. Heading p95 of a level vehicle over 360°.\n",
            "| fit | heading p95 (°) |", "|---|---:|",
            f"| aided (gravity-referenced) | {pa:.3f} |", f"| attitude-free `fit(..., field_strength=H)` | {pf:.3f} |",
            "", f"- aided heading p95 {pa:.3f}° ≤ 0.5°: **{_met(pa <= 0.5)}**\n"]


def speed_numbers() -> dict[str, list[float]]:
    """fit_aided on 360 000 samples (2 h at 50 Hz, current fitted), with and without the gyros'
    heading: three runs each, (wall, CPU) seconds."""
    rng = np.random.default_rng(3)
    f = syn.flight_history(rng, 7200.0, 50.0)
    ned = np.array([23.2, 5.3, -52.8])
    cal = Calibration(np.array([-9.0, 14, -6]), np.diag([0.97, 1.03, 1.0]), float(np.linalg.norm(ned)))
    h = np.einsum("nji,j->ni", q_to_matrices(q_from_euler(f["roll"], f["pitch"], f["yaw"])), ned)
    raw = cal.uncorrect(h) + np.outer(f["current_a"], [0.6, -1.0, 0.4]) + rng.normal(scale=0.3, size=h.shape)
    g = down_in_body(f["roll"], f["pitch"])
    gyro = gyro_heading_of(rng, f["time_s"], f["yaw"])
    out: dict[str, list[float]] = {}
    for name, extra in (("heading", {"heading_rad": gyro, "time_s": f["time_s"]}), ("yaw-free", {})):
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            fit_aided(raw, g, ned, f["current_a"], **extra)
            out.setdefault(name, []).extend([time.perf_counter() - t0, time.process_time() - c0])
    return out


def speed_section() -> list[str]:
    """:func:`speed_numbers` in child processes: with OpenBLAS's default threads, and with one."""
    import os
    import subprocess

    md = ["## (d) Speed\n",
          "`fit_aided` on 360,000 samples (2 h at 50 Hz, current fitted), median of 3 runs, each in a child "
          "process: wall time (on a shared machine it includes waiting for a core) and CPU time (all threads). "
          "OpenBLAS's threads busy-wait on this loaded 2-core machine (a 17 × 10⁶ normal matrix took 10× the CPU "
          "of one thread), so the fit keeps its products below OpenBLAS's threading threshold; the rows with "
          "`OPENBLAS_NUM_THREADS=1` check that.\n",
          "| fit | BLAS threads | wall (s) | CPU (s) |", "|---|---|---:|---:|"]
    verdict = []
    for threads in ("default", "1"):
        env = dict(os.environ)
        if threads == "1":
            env["OPENBLAS_NUM_THREADS"] = "1"
        done = subprocess.run([sys.executable, __file__, "--speed-child"], capture_output=True, text=True,
                              env=env, timeout=900, check=True)
        numbers = json.loads(done.stdout.strip().splitlines()[-1])
        for name, runs in numbers.items():
            wall, cpu = float(np.median(runs[0::2])), float(np.median(runs[1::2]))
            md.append(f"| {name} | {threads} | {wall:.2f} | {cpu:.2f} |")
            if name == "heading":
                verdict.append(f"- with the gyros' heading, BLAS threads {threads}: {wall:.2f} s wall, {cpu:.2f} s "
                               f"CPU ≤ 2 s: **{_met(wall <= 2.0)}** (wall), **{_met(cpu <= 2.0)}** (CPU)")
    return [*md, "", *verdict, ""]


WORK = Path("/tmp/gcs_magcal_bench")
_PARAM_VALUE = 22


def long_flight_log(path: Path, size_bytes: int, source: Path = DATA / "flight_box_A.tlog") -> int:
    """A long flight tlog: ``source`` flown again and again until ``size_bytes``, every clock moved
    on (the tlog's, and each message's boot time: ``time_boot_ms`` / ``time_usec``, re-packed), so
    it reads as one flight on one boot; the parameters only in the first copy. Returns the copies.

    (benchmarks/replay_speed.py moves only the tlog clock: its copies repeat the boot times, as
    reboots would, which is no flight to fit.)"""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    conn = mavutil.mavlink_connection(str(source), dialect="ardupilotmega")
    records = []
    while (msg := conn.recv_msg()) is not None:
        if msg.get_type() == "BAD_DATA":
            continue
        field_name = next((f for f in ("time_boot_ms", "time_usec") if f in msg.get_fieldnames()), None)
        records.append((int(msg._timestamp * 1e6), msg, field_name, bytes(msg.get_msgbuf())))
    span_us = records[-1][0] - records[0][0] + 1_000_000
    packer = mav2.MAVLink(None)
    copies = 0
    with open(path, "wb") as out:
        while out.tell() < size_bytes:
            shift_us = copies * span_us
            for stamp, msg, field_name, raw in records:
                if copies and msg.get_msgId() == _PARAM_VALUE:
                    continue
                if copies and field_name is not None:
                    value = getattr(msg, field_name)
                    moved = value + (shift_us // 1000 if field_name == "time_boot_ms" else shift_us)
                    wide = msg.fieldtypes[msg.get_fieldnames().index(field_name)] == "uint64_t"
                    setattr(msg, field_name, moved if wide else moved % 2**32)  # a uint32 µs clock wraps
                    packer.seq, packer.srcSystem, packer.srcComponent = (msg.get_seq(), msg.get_srcSystem(),
                                                                         msg.get_srcComponent())
                    raw = msg.pack(packer, force_mavlink1=raw[0] == 0xFE)
                    setattr(msg, field_name, value)
                out.write((stamp + shift_us).to_bytes(8, "big") + raw)
            copies += 1
    return copies


def replay_flight_section(size_mb: float) -> list[str]:
    """``gcs-magcal replay LOG --flight --json`` of a ~``size_mb`` flight tlog, in a child process
    (its own CPU time and peak memory), and the fit alone of each compass inside it."""
    import resource
    import subprocess

    WORK.mkdir(exist_ok=True)
    path = WORK / f"flight_{size_mb:g}mb.tlog"
    if not path.exists() or path.stat().st_size < size_mb * 2**20:
        copies = long_flight_log(path, int(size_mb * 2**20))
        print(f"generated {path} ({copies} copies)", flush=True)
    cmd = [str(Path(sys.executable).with_name("gcs-magcal")), "replay", str(path), "--flight", "--json"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    rss_mb = after.ru_maxrss / 1024
    report = json.loads(done.stdout)
    used = [c.get("samples_used") for c in report.get("flight", {}).get("compasses", {}).values()]
    accepted = sum(bool(c.get("accepted")) for c in report["compasses"])
    mb = path.stat().st_size / 2**20
    return ["## (e) Whole `replay --flight` of a long flight log\n",
            f"`gcs-magcal replay {path.name} --flight --json`: a {mb:.0f} MB tlog, `flight_box_A.tlog` flown "
            f"{mb * 2**20 / (DATA / 'flight_box_A.tlog').stat().st_size:.0f} times over on one clock (every boot "
            "time moved on: `long_flight_log`), three compasses, 10 Hz; the gyros' heading included. Child "
            "process (OpenBLAS default threads), exit code "
            f"{done.returncode}; {accepted} of {len(report['compasses'])} compasses accepted, samples used per "
            f"compass {used}.\n",
            f"- wall {wall:.2f} s, CPU {cpu:.2f} s, peak RSS {rss_mb:.0f} MB ≤ 10 s: **{_met(wall <= 10.0)}** (wall), "
            f"**{_met(cpu <= 10.0)}** (CPU)\n"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--size-mb", type=float, default=100.0, help="the long flight log of (e)")
    ap.add_argument("--speed-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "flight_fit.md"))
    args = ap.parse_args()
    if args.speed_child:
        print(json.dumps(speed_numbers()))
        return
    md = [header("Calibrating from a flight", f"python benchmarks/flight_fit.py --trials {args.trials} "
                 f"--seed {args.seed}" + (" --skip-speed" if args.skip_speed else ""))]
    ned = earth_field(-35.36326, 149.16524, 584.0, dt.date(2026, 12, 16)).ned_ut
    for section in (lambda: monte_carlo(args.trials, args.seed, ned), sitl_section,
                    lambda: heavy_section(args.trials, args.seed)) + (
                        () if args.skip_speed else (speed_section, lambda: replay_flight_section(args.size_mb))):
        part = section()
        print("\n".join(part), flush=True)
        md.extend(part)
    Path(args.out).write_text("\n".join(md), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

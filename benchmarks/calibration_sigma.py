"""Is the stated uncertainty honest? error/σ of every σ the report states, over simulated sessions.

    python benchmarks/calibration_sigma.py [--trials 40] [--seed 1] [--skip-recordings]
    (writes benchmarks/results/calibration_sigma.md)

(a) Per mode (tumble, heavy, flight) and per log (ArduPilot DataFlash, ArduPilot tlog, PX4 tlog,
    and the same rates with white noise only: "ideal"), many sessions simulated at a compass
    driver's 100 Hz and logged as real logs hold them (:mod:`gcs_magcal.fit.synthetic_log`: EKF
    tilt errors correlated over seconds, a skew between the attitude and compass clocks, the
    compass logged at 10 Hz as the mean of the readings since the last, current that lags and is
    noisy and read at 2–10 Hz, interference not exactly linear in current, int16 mG quantisation),
    then fitted in-process as the session does (tumble: ``fit`` with the IGRF strength, an
    averaged compass's shrink undone first (``fit.averaging``); heavy:
    the gravity-referenced ``fit_aided`` when it is sure of every parameter, else ``fit``;
    flight: ``fit_aided`` with the gyros' heading, the current's lag searched by ``fit_with_lag``).
    Per component z = (estimate − truth)/σ for the offset (``offset_std_ut``), the matrix entries
    (``matrix_std``), the motor vector (``motor.std``): the fraction within 2σ (target ≥ 95 %) and
    3σ (≥ 99.7 %). The interference's truth is its best linear form over the currents flown
    (least squares of b + k I + k₂ I²/I_ref): what a firmware's linear COMPASS_MOT can hold.
    Heading: the predicted ``heading_error_deg`` (95 %, worst level heading, at the mean current)
    against the measured worst level heading error of the same calibration at that current: the
    fraction of sessions it covers (≥ 95 %) and both p95s.
(b) Every recording with truth in ``../shared/datasets`` (ArduPilot SITL tumbles and flights,
    tlog and DataFlash), through ``gcs-magcal replay``: the same z per offset component, and
    whether the tlog and the DataFlash log of one flight agree within their stated σ.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _machine import header  # noqa: E402

from gcs_magcal import Calibration  # noqa: E402
from gcs_magcal.fit import FitError, fit  # noqa: E402
from gcs_magcal.fit import synthetic_log as sl  # noqa: E402
from gcs_magcal.fit.aided import JACKKNIFE_BLOCKS, down_in_body, fit_aided  # noqa: E402
from gcs_magcal.fit.averaging import undo_averaging_shrink  # noqa: E402
from gcs_magcal.fit.pairing import Series, fit_with_lag  # noqa: E402
from gcs_magcal.fit.select import REL_STD_MAX  # noqa: E402
from gcs_magcal.geomag import earth_field  # noqa: E402
from gcs_magcal.report import level_heading_error_deg  # noqa: E402

RESULTS = HERE / "results" / "calibration_sigma.md"
DATASETS = HERE.parent.parent / "shared" / "datasets"
NOISE_UT = {"ArduPilot DataFlash": 0.3, "ArduPilot tlog": 0.3, "PX4 tlog": 0.3}
MODES = ("tumble", "heavy", "flight")
_SUBSAMPLE_HZ = 10.0  # the tool's tumble fit thins by direction; the heavy/tumble rows use every sample


@dataclass
class Outcome:
    z: dict[str, list[float]] = field(default_factory=lambda: {"offset": [], "matrix": [], "motor": []})
    heading_pred: list[float] = field(default_factory=list)
    heading_meas: list[float] = field(default_factory=list)
    refused: int = 0
    models: dict[str, int] = field(default_factory=dict)
    notes: dict[str, int] = field(default_factory=dict)

    def add(self, res, truth_b: NDArray, truth_a: NDArray, truth_k: NDArray | None) -> None:
        self.models[res.model] = self.models.get(res.model, 0) + 1
        for note in getattr(res, "sigma_notes", ()) or ():
            kind = _note_kind(note)
            self.notes[kind] = self.notes.get(kind, 0) + 1
        self.z["offset"] += list((res.calibration.offset - truth_b) / res.offset_std)
        sd = np.sqrt(np.maximum(np.diag(res.covariance)[3:9], 0.0))
        a = res.calibration.matrix
        est = np.array([a[0, 0], a[1, 1], a[2, 2], a[0, 1], a[0, 2], a[1, 2]])
        tru = np.array([truth_a[0, 0], truth_a[1, 1], truth_a[2, 2], truth_a[0, 1], truth_a[0, 2], truth_a[1, 2]])
        fitted = sd > 0
        self.z["matrix"] += list((est - tru)[fitted] / sd[fitted])
        if truth_k is not None and getattr(res, "motor_vector", None) is not None:
            self.z["motor"] += list((res.motor_vector - truth_k) / res.motor_std)


def _note_kind(note: str) -> str:
    """A sigma_notes entry's source, in one word (fit.aided, fit.timing)."""
    for kind in ("jackknife", "sandwich", "timing", "quadratic"):
        if kind in note:
            return kind
    return "τ"


def _best_linear(truth: sl.Truth, current: NDArray) -> tuple[NDArray, NDArray]:
    """(b, k) of the best linear form of b + k I + k₂ I²/I_ref over the currents flown."""
    i_ref = truth.reference_current_a
    m = np.column_stack([np.ones(len(current)), current])
    coef = np.linalg.lstsq(m, current**2 / i_ref, rcond=None)[0]  # I²/I_ref ≈ c₀ + c₁ I
    k2 = truth.motor_quadratic_ut
    return truth.offset_ut + coef[0] * k2, truth.motor_ut_per_a + coef[1] * k2


def _down_at(s: sl.LoggedSession, t: NDArray) -> NDArray:
    return down_in_body(np.interp(t, s.att_t, s.roll), np.interp(t, s.att_t, s.pitch))


def _rates_ok(motion: dict, t: NDArray, max_dps: float = 30.0) -> NDArray[np.bool_]:
    """The tool's angular-rate rule (from the gyros), at the sample times."""
    dt = 1.0 / sl.DRIVER_RATE_HZ
    rate = np.degrees(np.sqrt(sum(np.gradient(np.unwrap(motion[k]), dt) ** 2 for k in ("roll", "pitch", "yaw"))))
    return np.interp(t, motion["time_s"], rate) <= max_dps


def flight_trial(rng: np.random.Generator, effects: sl.LogEffects, ned: NDArray, out: Outcome) -> None:
    motion = sl.smooth_flight(rng)
    truth = sl.random_truth(rng, quadratic=effects.quadratic)
    s = sl.log_session(rng, effects, motion["time_s"], motion["roll"], motion["pitch"], motion["yaw"],
                       motion["current_a"], ned, truth, NOISE_UT[effects.name.split(" (")[0]])
    t = s.mag_t - effects.averaging_delay_s
    keep = _rates_ok(motion, t) & (t > s.att_t[0]) & (t < s.att_t[-1]) & (t > s.cur_t[0] + 1.0)
    t, raw = t[keep], s.raw_ut[keep]
    down = _down_at(s, t)
    heading = np.interp(t, s.heading_t, s.gyro_heading)
    motor = Series.of(s.cur_t, s.current_a)

    def fit_at(idx, motor_input):
        res = fit_aided(raw[idx], down[idx], ned, motor_input, heading_rad=heading[idx], time_s=t[idx],
                        jackknife_blocks=JACKKNIFE_BLOCKS)  # as session.flight's final fit
        return res.noise_std, res

    def score_at(idx, motor_input):
        return fit_aided(raw[idx], down[idx], ned, motor_input).noise_std

    try:
        _lag, res = fit_with_lag(t, motor, fit_at, score_at=score_at)
    except FitError:
        out.refused += 1
        return
    true_current = np.interp(t, motion["time_s"], motion["current_a"])
    b_lin, k_lin = _best_linear(truth, true_current)
    out.add(res, b_lin, truth.matrix, k_lin if res.motor_vector is not None else None)
    t_mean = res.mean_motor_input
    i_ref = truth.reference_current_a
    true_offset = truth.offset_ut + truth.motor_ut_per_a * t_mean + truth.motor_quadratic_ut * t_mean**2 / i_ref
    fitted = res.effective_calibration(t_mean)
    out.heading_pred.append(res.heading_error_deg)
    out.heading_meas.append(level_heading_error_deg(Calibration(true_offset, truth.matrix, fitted.field_strength),
                                                    fitted, ned))


def rotation_trial(rng: np.random.Generator, effects: sl.LogEffects, ned: NDArray, out: Outcome, heavy: bool) -> None:
    motion = sl.rotation_motion(rng, 60.0 if heavy else 90.0, rate_dps=30.0 if heavy else 60.0,
                                max_tilt_deg=20.0 if heavy else None)
    truth = sl.random_truth(rng, motor_ut_per_a=(0.0, 0.0))
    s = sl.log_session(rng, effects, motion["time_s"], motion["roll"], motion["pitch"], motion["yaw"],
                       motion["current_a"], ned, truth, NOISE_UT[effects.name.split(" (")[0]])
    h = float(np.linalg.norm(ned))
    inc = math.degrees(math.atan2(ned[2], math.hypot(ned[0], ned[1])))
    res = None
    try:
        if heavy:
            t = s.mag_t - effects.averaging_delay_s
            keep = (t > s.att_t[0]) & (t < s.att_t[-1])
            try:
                res = fit_aided(s.raw_ut[keep], _down_at(s, t[keep]), ned,
                                jackknife_blocks=JACKKNIFE_BLOCKS)  # as the session's final heavy fit
                if res.worst_relative_std > REL_STD_MAX:
                    res = None
            except FitError:
                res = None
        if res is None:
            raw = s.raw_ut
            if effects.averaged:  # as the session's fit_samples: the averaging shrink undone
                raw = undo_averaging_shrink(raw, s.mag_t, fit(raw, field_strength=h).calibration.offset)
            res = fit(raw, field_strength=h, inclination_deg=inc)
    except FitError:
        out.refused += 1
        return
    out.add(res, truth.offset_ut, truth.matrix, None)
    out.heading_pred.append(res.heading_error_deg)
    out.heading_meas.append(level_heading_error_deg(Calibration(truth.offset_ut, truth.matrix, h),
                                                    res.calibration, ned))


def _within(z: list[float], k: float) -> str:
    if not z:
        return "—"
    return f"{100 * np.mean(np.abs(z) <= k):.1f}"


def simulated(trials: int, seed: int, modes: tuple[str, ...] = MODES) -> tuple[list[str], list[str]]:
    ned = np.asarray(earth_field(-35.36, 149.17, 584.0, dt.date(2026, 1, 1)).ned_ut, dtype=float)
    lines = ["## (a) Simulated sessions", "",
             f"{trials} sessions per row, σ 0.3 µT per axis at the driver's 100 Hz. Flight: "
             "`synthetic_log.smooth_flight` (box legs, banked circles, climb, descent; 28 A hover), "
             "a motor term 0.5–2 µT/A with a quadratic part of 3 % of it at 30 A, offsets ±30 µT, "
             "soft iron ±5 %. Tumble: 90 s of 60°/s spins about random axes; heavy: 60 s of 30°/s "
             "yaw with the tilt swept to 20°. Logs (`synthetic_log.LOGS`): ArduPilot DataFlash "
             "(compass 10 Hz averaged, attitude and current 10 Hz, skew 20 ms), ArduPilot tlog "
             "(the same, current 2 Hz, skew 30 ms), PX4 tlog (50 Hz readings, current 2 Hz); every "
             "log with a 0.3° EKF tilt error correlated over 3 s, the current lagging by 0.1 s with "
             "0.3 A of noise. \"ideal\": the same rates, white noise only.", "",
             "The predicted heading error is a 95 % bound on the worst level heading's error (the 95 % "
             "quantile of max over ψ of |δψ(ψ)| under the fit's covariance, `fit.quality`); the measured "
             "one is the worst level heading's error against the truth. An honest bound covers it in "
             "about 95 % of sessions.", "",
             "| mode | log | sessions fitted | offset: ≤2σ % | ≤3σ % | max |z| | matrix: ≤2σ % | ≤3σ % | "
             "motor: ≤2σ % | ≤3σ % | heading: predicted covers % | predicted p95 (°) | measured p95 (°) | "
             "σ grown by (sessions) | CPU (s) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|"]
    verdict = []
    for mode in modes:
        for effects in (*sl.LOGS, sl.ARDUPILOT_DATAFLASH.ideal()):
            rng = np.random.default_rng(seed)
            out = Outcome()
            start = time.process_time()
            for _ in range(trials):
                if mode == "flight":
                    flight_trial(rng, effects, ned, out)
                else:
                    rotation_trial(rng, effects, ned, out, heavy=mode == "heavy")
            cpu = time.process_time() - start
            pred, meas = np.array(out.heading_pred), np.array(out.heading_meas)
            covers = f"{100 * np.mean(meas <= pred):.0f}" if len(pred) else "—"
            zo = out.z["offset"]
            notes = ", ".join(f"{k} {v}" for k, v in sorted(out.notes.items())) or "—"
            lines.append(
                f"| {mode} | {effects.name} | {len(pred)} of {trials} | {_within(zo, 2)} | {_within(zo, 3)} | "
                f"{np.max(np.abs(zo)) if zo else float('nan'):.1f} | {_within(out.z['matrix'], 2)} | "
                f"{_within(out.z['matrix'], 3)} | {_within(out.z['motor'], 2)} | {_within(out.z['motor'], 3)} | "
                f"{covers} | {np.percentile(pred, 95) if len(pred) else float('nan'):.3f} | "
                f"{np.percentile(meas, 95) if len(meas) else float('nan'):.3f} | {notes} | {cpu:.1f} |")
            print(lines[-1], flush=True)
            for name, z in out.z.items():
                if z and np.mean(np.abs(z) <= 2) < 0.95:
                    verdict.append(f"{mode} / {effects.name}: {name} within 2σ "
                                   f"{100 * np.mean(np.abs(z) <= 2):.1f} % (< 95 %)")
            if len(pred) and np.percentile(pred, 95) < np.percentile(meas, 95):
                verdict.append(f"{mode} / {effects.name}: predicted heading p95 "
                               f"{np.percentile(pred, 95):.3f}° below the measured {np.percentile(meas, 95):.3f}°")
    return lines, verdict


# ---------------------------------------------------------------------------------------------
# (b) recordings with truth


def _replay(path: Path, flight: bool) -> dict | None:
    import contextlib
    import io

    from gcs_magcal.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
        main(["replay", str(path), "--json", *(["--flight"] if flight else [])])
    try:
        return json.loads(buf.getvalue())
    except json.JSONDecodeError:
        return None


def _ideal_offsets_mg(meta: dict, instance: int) -> NDArray | None:
    n = instance + 1
    ideal = meta.get("ideal_parameters", {}).get(f"compass{n}")
    s = "" if instance == 0 else str(n)
    if ideal is not None:
        return np.array([ideal[f"COMPASS_OFS{s}_{a}"] for a in "XYZ"])
    t = meta.get("truth")
    if t is None or f"SIM_MAG{n}_OFS_X" not in t:
        return None
    return t[f"SIM_MAG{n}_SCALING"] * np.array([t[f"SIM_MAG{n}_OFS_{a}"] for a in "XYZ"])


def recordings(datasets: Path) -> tuple[list[str], list[str]]:
    lines = ["## (b) Real-firmware recordings with truth", "",
             "Every ArduPilot and PX4 SITL recording in `../shared/datasets` with a JSON of its truth "
             "(the PX4 session that never rotated has none), through `gcs-magcal replay FILE --json` "
             "(`--flight` for the flights). Per compass the planned COMPASS_OFS / CAL_MAGn_OFF against "
             "the ideal, in units of the stated σ (`offset_std_ut`), and the motor term against the "
             "ideal COMPASS_MOT in units of `motor.std`.", "",
             "| recording | compass | accepted | OFS error (mG) | σ (mG) | error/σ | max |z| | "
             "MOT error/σ | σ grown by |",
             "|---|---:|---|---|---|---|---:|---|---|"]
    verdict: list[str] = []
    flights: dict[str, dict[int, tuple[NDArray, NDArray]]] = {}
    for path in sorted((datasets / "px4-sitl").glob("*.tlog")):
        meta = json.loads(path.with_suffix(".json").read_text())
        ideal = meta.get("ideal_params")
        rep = _replay(path, False) if ideal else None
        for c in (rep or {}).get("compasses", []):
            names = [f"CAL_MAG{c['instance']}_{a}OFF" for a in "XYZ"]
            if not all(n in ideal and n in c.get("params", {}) for n in names) or c.get("offset_std_ut") is None:
                continue
            err = 1000.0 * (np.array([c["params"][n] for n in names]) - np.array([ideal[n] for n in names]))  # mG
            sd = 10.0 * np.array(c["offset_std_ut"])
            z = err / sd
            lines.append(f"| `px4-sitl/{path.name}` | {c['instance']} | {'yes' if c['accepted'] else 'no'} | "
                         f"{', '.join(f'{v:+.2f}' for v in err)} | {', '.join(f'{v:.2f}' for v in sd)} | "
                         f"{', '.join(f'{v:+.1f}' for v in z)} | {np.max(np.abs(z)):.1f} | — | — |")
            if np.max(np.abs(z)) > 3:
                verdict.append(f"{path.name} compass {c['instance']}: CAL_MAG OFF {np.max(np.abs(z)):.1f}σ off")
    for path in sorted((datasets / "ardupilot-sitl").glob("*")):
        if path.suffix not in (".tlog", ".bin"):
            continue
        meta = json.loads(path.with_suffix(".json").read_text())
        flight = "flight" in path.stem
        rep = _replay(path, flight)
        if rep is None:
            lines.append(f"| `{path.name}` | – | no report | | | | | | |")
            continue
        for c in rep["compasses"]:
            i = c["instance"]
            ideal = _ideal_offsets_mg(meta, i)
            if ideal is None or not c.get("params") or c.get("offset_std_ut") is None:
                continue
            s = "" if i == 0 else str(i + 1)
            ofs = np.array([c["params"][f"COMPASS_OFS{s}_{a}"] for a in "XYZ"])
            err = ofs - ideal
            sd = 10.0 * np.array(c["offset_std_ut"])
            z = err / sd
            mot = ""
            if flight and c.get("motor") and c["motor"].get("std"):
                ideal_mot = np.array([meta["ideal_parameters"][f"compass{i + 1}"][f"COMPASS_MOT{s}_{a}"]
                                      for a in "XYZ"])
                planned = np.array([c["params"][f"COMPASS_MOT{s}_{a}"] for a in "XYZ"])
                # COMPASS_MOT (mG/A, corrected frame) vs its σ: compensation_std ≈ motor std (A ≈ I)
                zm = (planned - ideal_mot) / (10.0 * np.array(c["motor"]["std"]))
                mot = ", ".join(f"{v:+.1f}" for v in zm)
                if np.max(np.abs(zm)) > 3:
                    verdict.append(f"{path.name} compass {i}: COMPASS_MOT {np.max(np.abs(zm)):.1f}σ off")
            notes = ", ".join(_note_kind(n) + " ×" + (n.rsplit("×", 1)[-1].split()[0] if "up to ×" in n else "√τ")
                              for n in c.get("sigma_notes") or []) or "—"
            lines.append(f"| `ardupilot-sitl/{path.name}` | {i} | {'yes' if c['accepted'] else 'no'} | "
                         f"{', '.join(f'{v:+.2f}' for v in err)} | {', '.join(f'{v:.2f}' for v in sd)} | "
                         f"{', '.join(f'{v:+.1f}' for v in z)} | {np.max(np.abs(z)):.1f} | {mot or '—'} | {notes} |")
            if np.max(np.abs(z)) > 3:
                verdict.append(f"{path.name} compass {i}: COMPASS_OFS {np.max(np.abs(z)):.1f}σ off")
            if flight:
                flights.setdefault(path.stem, {})[(i, path.suffix)] = (ofs, sd)
    lines += ["", "Same flight, tlog against DataFlash (difference / √(σ_tlog² + σ_bin²)):", "",
              "| flight | compass | tlog − bin (mG) | in σ |", "|---|---:|---|---|"]
    for stem, fits in sorted(flights.items()):
        for i in sorted({k[0] for k in fits}):
            if (i, ".tlog") not in fits or (i, ".bin") not in fits:
                continue
            (ot, st), (ob, sb) = fits[(i, ".tlog")], fits[(i, ".bin")]
            d = ot - ob
            zs = d / np.sqrt(st**2 + sb**2)
            lines.append(f"| {stem} | {i} | {', '.join(f'{v:+.2f}' for v in d)} | "
                         f"{', '.join(f'{v:+.1f}' for v in zs)} |")
            if np.max(np.abs(zs)) > 3:
                verdict.append(f"{stem} compass {i}: tlog and DataFlash {np.max(np.abs(zs)):.1f}σ apart")
    return lines, verdict


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-recordings", action="store_true")
    ap.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES),
                    help="simulated rows to run (e.g. --modes flight)")
    ap.add_argument("--datasets", type=Path, default=DATASETS)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    cmd = "python benchmarks/calibration_sigma.py" + (f" --trials {args.trials}" if args.trials != 40 else "")
    md = [header("Calibration σ: is the stated uncertainty honest?", cmd)]
    if args.modes != list(MODES):
        cmd += " --modes " + " ".join(args.modes)
    sim_lines, verdict = simulated(args.trials, args.seed, tuple(args.modes))
    rec_lines: list[str] = []
    if not args.skip_recordings and args.datasets.exists():
        rec_lines, rec_verdict = recordings(args.datasets)
        verdict += rec_verdict
    summary = ["**Summary:** " + ("every stated σ covers the truth (≥ 95 % within 2σ, predicted heading p95 ≥ "
                                  "measured; recordings within 3σ)." if not verdict else
                                  f"{len(verdict)} shortfalls:"), ""] + [f"- {v}" for v in verdict]
    args.out.write_text("\n".join([md[0].rstrip(), "", *summary, "", *sim_lines, "", *rec_lines, ""]) + "\n")
    print("\n".join(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

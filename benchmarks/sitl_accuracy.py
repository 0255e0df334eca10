"""Real firmware: our calibration of real ArduPilot / PX4 SITL sessions against their truth.

Run: python benchmarks/sitl_accuracy.py [--datasets ../shared/datasets]
     (writes benchmarks/results/sitl_accuracy.md)

1. **Accuracy** on the ArduPilot SITL tumbles (``ardupilot-sitl/*.tlog`` with a JSON of the
   injected error): each is replayed through ``gcs_magcal.cli.main(["replay", FILE, "--json"])``
   and, per compass, our COMPASS_OFS is compared with the ideal ``SIM_MAGn_SCALING·SIM_MAGn_OFS``
   (mG; goal ≤ 0.5 mG per axis) and our soft iron with the truth (goal ≤ 0.005 per element). A
   fit without a field-strength reference recovers ``COMPASS_SCALE·M(DIA, ODI) = E/SCALING`` only
   up to an overall factor, so both are scaled to determinant 1 before they are compared (the
   shape of the ellipsoid; ardupilot-sitl/README.md, "Mapping truth to ideal parameters"). The
   autopilot's own onboard result is judged the same way beside ours: the report's ``onboard``
   object, else the last MAG_CAL_REPORT in the log (``diag·scale_factor``, ``offdiag·scale_factor``).
   The truth is read here from the JSON beside each tlog; the tool never sees it.
2. **Report or refusal** for the other real-firmware sessions: the flights (they need a flight
   fit with motor compensation: ``--flight`` when replay has it) and the PX4 session (vehicle
   never rotated: a refusal is the right answer).
3. **Every dataset replays**: every tlog, .bin and CSV in ``../shared/datasets`` through the tool
   (CSVs through ``fit``): a report or one clear refusal, its exit code and message.

Times are seconds of one in-process replay (the interpreter already started): wall clock, and
the CPU time of this process (the fairer figure on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _machine import header  # noqa: E402
from fuzz_support import SHARED_DATASETS, recording_sources, run_argv  # noqa: E402
from test_sitl_precal import ardupilot_matrix, shape  # noqa: E402

RESULTS = HERE / "results" / "sitl_accuracy.md"
GOAL_OFS_MG = 0.5
GOAL_SHAPE = 0.005
_RUNS: dict[tuple[str, ...], object] = {}


def run(argv: list[str], label: str):
    """One in-process run of the tool (each command line once per benchmark run)."""
    key = tuple(argv)
    if key not in _RUNS:
        _RUNS[key] = run_argv(argv, label, timeout_s=300.0)
    return _RUNS[key]


def _time(outcome) -> str:
    return f"{outcome.seconds:.1f} / {outcome.cpu_seconds:.1f}"


def replay_has_flight_option() -> bool:
    from gcs_magcal.commands import replay

    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    return "--flight" in parser._option_string_actions


def truth_of(meta: dict, instance: int) -> tuple[np.ndarray, np.ndarray]:
    """Ideal COMPASS_OFS (mG) and ideal COMPASS_SCALE·M (= E/SCALING) of compass ``instance``."""
    t = meta["truth"]
    n = instance + 1
    k = t[f"SIM_MAG{n}_SCALING"]
    d = [t[f"SIM_MAG{n}_DIA_{a}"] for a in "XYZ"]
    o = [t[f"SIM_MAG{n}_ODI_{a}"] for a in "XYZ"]
    if not any(d):  # all-zero DIA: no soft iron
        d = [1.0, 1.0, 1.0]
    e = np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]])
    return k * np.array([t[f"SIM_MAG{n}_OFS_{a}"] for a in "XYZ"]), e / k


def suffix(instance: int) -> str:
    return "" if instance == 0 else str(instance + 1)


def offsets_mg(params: dict, instance: int) -> np.ndarray:
    return np.array([params[f"COMPASS_OFS{suffix(instance)}_{a}"] for a in "XYZ"])


def mag_cal_reports(path: Path) -> dict[int, dict]:
    """The last MAG_CAL_REPORT per compass_id, as COMPASS_* values (when the report has no onboard object)."""
    from pymavlink import mavutil

    out: dict[int, dict] = {}
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    while (msg := conn.recv_match(type="MAG_CAL_REPORT")) is not None:
        s = suffix(msg.compass_id)
        sf = msg.scale_factor or 1.0
        params = {f"COMPASS_OFS{s}_{a}": getattr(msg, f"ofs_{a.lower()}") for a in "XYZ"}
        params |= {f"COMPASS_DIA{s}_{a}": getattr(msg, f"diag_{a.lower()}") for a in "XYZ"}
        params |= {f"COMPASS_ODI{s}_{a}": getattr(msg, f"offdiag_{a.lower()}") for a in "XYZ"}
        params[f"COMPASS_SCALE{s}"] = sf
        out[msg.compass_id] = {"params": params, "fitness": msg.fitness, "status": msg.cal_status}
    return out


def errors(params: dict, instance: int, ideal_ofs: np.ndarray, ideal_matrix: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-axis COMPASS_OFS error (mG) and the largest element error of the det-1 shape."""
    ofs_err = offsets_mg(params, instance) - ideal_ofs
    shape_err = float(np.abs(shape(ardupilot_matrix(params, suffix(instance))) - shape(ideal_matrix)).max())
    return ofs_err, shape_err


def _fmt_vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"


def _summary(outcome) -> str:
    """One line for a report: compasses, accepted, models; for an error its message."""
    if outcome.verdict != "report":
        return outcome.detail[:200].replace("|", "/")
    rep = outcome.report
    if "compasses" not in rep:
        return f"fit: model {rep.get('model')}, {rep.get('samples')} samples"
    parts = [f"{c['instance']}: {'accepted' if c.get('accepted') else 'refused'} {c.get('model') or ''}".strip()
             for c in rep["compasses"]]
    return "compasses " + "; ".join(parts)


def accuracy_section(datasets: Path) -> tuple[list[str], list[dict]]:
    lines = ["## Accuracy on the ArduPilot SITL tumbles", "",
             f"Goal: COMPASS_OFS within {GOAL_OFS_MG} mG of the ideal on every axis, soft-iron shape "
             f"(COMPASS_SCALE·M scaled to det 1, vs E/SCALING scaled to det 1) within {GOAL_SHAPE} per element.",
             "",
             "| recording | compass | ours: OFS error (mG) | max | shape err | met | verdict | "
             "onboard: OFS error (mG) | max | shape err | fitness | time wall / CPU (s) |",
             "|---|---:|---|---:|---:|---|---|---|---:|---:|---:|---:|"]
    rows = []
    for path in sorted((datasets / "ardupilot-sitl").glob("*.tlog")):
        meta = json.loads(path.with_suffix(".json").read_text())
        if "flight" in path.stem or "truth" not in meta:
            continue
        outcome = run(["replay", str(path), "--json"], path.name)
        if outcome.verdict != "report":
            lines.append(f"| `{path.name}` | – | {outcome.verdict}: {outcome.detail[:120]} | | | NO | | | | | | "
                         f"{_time(outcome)} |")
            continue
        fallback = None
        for entry in outcome.report["compasses"]:
            i = entry["instance"]
            ideal_ofs, ideal_m = truth_of(meta, i)
            row = {"file": path.name, "instance": i, "seconds": outcome.seconds}
            if entry.get("params") and f"COMPASS_OFS{suffix(i)}_X" in entry["params"]:
                ofs_err, shape_err = errors(entry["params"], i, ideal_ofs, ideal_m)
                met = np.abs(ofs_err).max() <= GOAL_OFS_MG and shape_err <= GOAL_SHAPE
                ours = (f"{_fmt_vec(ofs_err)} | {np.abs(ofs_err).max():.2f} | {shape_err:.4f} | "
                        f"{'yes' if met else 'NO'}")
                row |= {"ofs_err_mg": np.abs(ofs_err).max(), "shape_err": shape_err, "met": bool(met)}
            else:
                ours = "no result | | | NO"
            verdict = ("accepted" if entry.get("accepted") else "refused") + f" ({entry.get('model')})"
            onboard = entry.get("onboard")
            if onboard and onboard.get("params"):
                src, ob_params, fitness = "report", onboard["params"], onboard.get("fitness")
            else:
                fallback = mag_cal_reports(path) if fallback is None else fallback
                got = fallback.get(i)
                src = "MAG_CAL_REPORT" if got else None
                ob_params, fitness = (got["params"], got["fitness"]) if got else (None, None)
            if ob_params:
                ob_ofs, ob_shape = errors(ob_params, i, ideal_ofs, ideal_m)
                theirs = (f"{_fmt_vec(ob_ofs)}{'' if src == 'report' else ' †'} | {np.abs(ob_ofs).max():.2f} | "
                          f"{ob_shape:.4f} | {fitness:.2f}")
                row |= {"onboard_ofs_err_mg": np.abs(ob_ofs).max(), "onboard_shape_err": ob_shape}
            else:
                theirs = "not run | | |"
            lines.append(f"| `{path.name}` | {i} | {ours} | {verdict} | {theirs} | {_time(outcome)} |")
            rows.append(row)
    if any("†" in line for line in lines):
        lines += ["", "† from the log's last MAG_CAL_REPORT (the report had no `onboard` object)."]
    lines += ["", "The truth's SCALING enters the ideal offset (COMPASS_OFS = SCALING·SIM_OFS) and the shape only as a "
              "factor; `onboard_poses_noisy` has SCALING 1.03 and noise 5 mG, its pose changes leave outliers.", ""]
    return lines, rows


def other_sessions_section(datasets: Path, flight: bool) -> list[str]:
    lines = ["## Other real-firmware sessions: report or refusal", "",
             "| recording | command | verdict | exit | message | OFS error vs ideal (mG) | time wall / CPU (s) |",
             "|---|---|---|---:|---|---|---:|"]
    files = sorted((datasets / "ardupilot-sitl").glob("flight_*")) + sorted((datasets / "px4-sitl").glob("*.tlog"))
    for path in files:
        if path.suffix not in (".tlog", ".bin"):
            continue
        argv = ["replay", str(path), "--json"] + (["--flight"] if flight and "flight" in path.stem else [])
        outcome = run(argv, path.name)
        err = ""
        meta_path = path.with_suffix(".json")
        if outcome.verdict == "report" and meta_path.exists():
            ideal = json.loads(meta_path.read_text()).get("ideal_parameters", {}).get("compass1")
            entry = next((c for c in outcome.report["compasses"] if c["instance"] == 0), None)
            if ideal and entry and entry.get("params") and "COMPASS_OFS_X" in entry["params"]:
                err = _fmt_vec(offsets_mg(entry["params"], 0) - offsets_mg(ideal, 0)) + " (compass 0)"
        command = " ".join(["replay", path.name, *argv[3:]])
        lines.append(f"| `{path.parent.name}/{path.name}` | `{command}` | {outcome.verdict} | {outcome.exit_code} | "
                     f"{_summary(outcome)} | {err} | {_time(outcome)} |")
    lines += ["", "Flights: " + ("replayed with `--flight`." if flight else
                                  "replay has no `--flight` yet (a flight fit with motor compensation is separate "
                                  "work), so these are plain replays; a refusal or a poor fit is expected."),
              "PX4: the vehicle sat level and still for the whole session, so no calibration can be fitted; "
              "the right answer is a refusal for coverage.", ""]
    return lines


def every_dataset_section(datasets: Path) -> tuple[list[str], int]:
    lines = ["## Every dataset replays", "",
             "Every tlog and .bin through `replay FILE --json`, every CSV through `fit FILE --json` "
             "(gauss files with `--scale 100`).", "",
             "| file | bytes | verdict | exit | message / result | flight log? | time wall / CPU (s) |",
             "|---|---:|---|---:|---|---|---:|"]
    bad = 0
    for src in recording_sources(datasets, "datasets"):
        outcome = run(src.argv(src.path), src.name)
        bad += outcome.verdict not in ("report", "error")
        what = {"report": "report", "error": "refusal"}.get(outcome.verdict, f"**{outcome.verdict}**")
        flight_log = "yes" if outcome.verdict == "report" and outcome.report.get("flight_log") else ""
        lines.append(f"| `{src.path.relative_to(datasets)}` | {src.path.stat().st_size} | {what} | "
                     f"{outcome.exit_code if outcome.exit_code is not None else '–'} | "
                     f"{_summary(outcome) if outcome.verdict in ('report', 'error') else outcome.detail[:200]} | "
                     f"{flight_log} | {_time(outcome)} |")
    verdict = "Every file ends" if bad == 0 else f"{bad} files do NOT end"
    lines += ["", f"{verdict} in a report or one clear refusal.",
              "\"flight log?\": the plain replay's note that `--flight` calibrates from it, given only when the "
              "vehicle climbed 3 m or more while armed or drawing current (the still PX4 session is not one).", ""]
    return lines, bad


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--datasets", type=Path, default=SHARED_DATASETS, help="the shared datasets folder")
    parser.add_argument("--out", type=Path, default=RESULTS, help="results file")
    args = parser.parse_args()
    command = "python benchmarks/sitl_accuracy.py " + " ".join(sys.argv[1:])
    text = [header("Real-firmware recordings (ArduPilot and PX4 SITL) through replay", command.strip())]
    flight = replay_has_flight_option()
    acc, rows = accuracy_section(args.datasets)
    text += acc
    text += other_sessions_section(args.datasets, flight)
    every, bad = every_dataset_section(args.datasets)
    text += every
    met = sum(r.get("met", False) for r in rows)
    summary = f"{met} of {len(rows)} compasses meet both goals; {bad} datasets without a report or clear refusal"
    text.insert(1, f"**Summary:** {summary}.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(text) + "\n", encoding="utf-8")
    print(f"{summary}; results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

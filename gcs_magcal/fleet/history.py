"""Flights, change detection and verdicts, from the database's rows.

**Flights.** Two logs are one flight when they come from the same vehicle (same sysid and the
same compass device ids) and their times overlap: a ground station's tlog and the vehicle's
DataFlash log, say. The flight is counted once. The log with the smaller mean offset σ is its
``flight_role`` ``primary`` (the other ``secondary``); each compass's verdict uses, of the
flight's sources, one that fitted that compass with the smaller σ (the report's ``source``), and
when the two sources' offsets differ by more than :data:`DISAGREE_Z` σ that is said. A
DataFlash log (no uid) takes the vehicle of the tlogs with its sysid and compass ids.

**Change detection** on each compass's history (one point per flight, in time order), with each
point's own σ (the fit's, widened by :data:`MODEL_FLOOR_UT` for what no fit states: the
int16 rounding, the sensor's temperature). For every change point j three models are fitted by
weighted least squares: constant; a **step** at j (before / after means); a **drift** from j
(a hinge: constant, then a straight line in time). A change is reported when the best model
beats "constant" by χ² ≥ :data:`MIN_CHI2` (a 5σ change) *and* it is big enough to matter
(:data:`MIN_CHANGE_UT`: a step of 1.5 µT = 15 mG turns a level heading by ~2° at 45 µT), the step
dated between the two flights around it with its delta and z = |Δ|/σ_Δ. Noise is what the σ
explain: a history whose scatter its σ cover has no change. The same change-point search on the
**motor interference** k (µT/A) finds interference that grows with current, and on the sensor
**noise** a failing sensor (noise ≥ :data:`FAILING_NOISE_RATIO` × its earlier level, or readings
saturating, or a field strength off IGRF by more than :data:`STRENGTH_TOLERANCE`).

**Verdict** per vehicle and compass: ``inspect`` (failing sensor, rising interference: look at
the hardware before calibrating), else ``recalibrate`` (the calibration in force gives more than
:data:`HEADING_LIMIT_DEG` of heading error on the latest flight), else ``ok``.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import itertools
import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

DISAGREE_Z = 5.0
MODEL_FLOOR_UT = 0.05
MIN_CHI2 = 25.0
MIN_CHANGE_UT = 1.5
MIN_MOTOR_CHANGE_UT_PER_A = 0.2  # 2 mG/A
MOTOR_FLOOR_UT_PER_A = 0.01
FAILING_NOISE_RATIO = 2.5
STRENGTH_TOLERANCE = 0.15
SATURATION_LIMIT = 0.01
HEADING_LIMIT_DEG = 2.0
RECAL_MIN_UT = 0.5
_AXES = "XYZ"


# -- flights -------------------------------------------------------------------------------
def _log_table(store: Any) -> list[dict[str, Any]]:
    return store.query(
        "SELECT l.hash, l.path, l.kind, l.sysid, l.vehicle, l.identity, l.start_time, l.end_time, "
        "list_sort(list(r.device_id)) AS devices, avg(list_aggregate(r.offset_std_ut, 'avg')) AS sigma "
        "FROM logs l LEFT JOIN compass_rows r USING (hash) WHERE l.status = 'ok' "
        "GROUP BY ALL ORDER BY l.start_time NULLS LAST, l.path")


def _canonical_vehicles(logs: Sequence[dict[str, Any]]) -> dict[str, str]:
    """hash → vehicle: a log identified by its compass ids takes the uid vehicle with the same
    compass ids (and sysid, when the log says one), when exactly one has them."""
    by_devices: dict[tuple, set[tuple[Any, str]]] = defaultdict(set)
    for log in logs:
        if log["identity"] == "sysid|uid" and log["devices"]:
            by_devices[tuple(log["devices"])].add((log["sysid"], log["vehicle"]))
    out = {}
    for log in logs:
        out[log["hash"]] = log["vehicle"]
        if log["identity"] == "sysid|uid" or not log["devices"]:
            continue
        names = {v for sysid, v in by_devices.get(tuple(log["devices"]), set())
                 if log["sysid"] is None or sysid == log["sysid"]}
        if len(names) == 1:
            out[log["hash"]] = next(iter(names))
    return out


def link_flights(store: Any) -> list[tuple[str, str, str]]:
    """(hash, flight_id, role) of every readable log. A log joins the earlier flight of its
    vehicle it overlaps most in time that has no log of its kind yet (a tlog and a DataFlash
    log of one flight; two tlogs are two flights, or one vehicle twice: said by the report)."""
    logs = _log_table(store)
    vehicle_of = _canonical_vehicles(logs)
    groups: list[list[dict[str, Any]]] = []
    by_vehicle: dict[str, list[list[dict[str, Any]]]] = defaultdict(list)
    for log in logs:
        vehicle = vehicle_of[log["hash"]]
        best, best_overlap = None, 0.0
        if log["start_time"] is not None:
            for group in by_vehicle[vehicle]:
                if any(g["kind"] == log["kind"] for g in group):
                    continue
                overlap = max(_overlap_s(g, log) for g in group)
                if overlap > best_overlap:
                    best, best_overlap = group, overlap
        if best is not None:
            best.append(log)
            continue
        group = [log]
        groups.append(group)
        by_vehicle[vehicle].append(group)
    links = []
    for group in groups:
        ranked = sorted(group, key=lambda g: (g["sigma"] is None, g["sigma"] or 0.0, g["kind"] != "dataflash"))
        flight_id = min(g["hash"] for g in group)[:16]
        for g in group:
            role = "only" if len(group) == 1 else ("primary" if g is ranked[0] else "secondary")
            links.append((g["hash"], flight_id, role))
    return links


def _overlap_s(a: dict[str, Any], b: dict[str, Any]) -> float:
    if a["start_time"] is None or b["start_time"] is None:
        return 0.0
    start = max(a["start_time"], b["start_time"])
    end = min(a["end_time"] or a["start_time"], b["end_time"] or b["start_time"])
    return (end - start).total_seconds()


# -- change detection -----------------------------------------------------------------------
@dataclasses.dataclass
class Change:
    kind: str  # "step" | "drift"
    at: int  # index of the first point after the change
    delta: np.ndarray  # step: after − before; drift: the change from ``at`` to the last point
    z: float
    rate_per_day: np.ndarray | None = None


def _wls_constant(x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = (w * x).sum(axis=0) / w.sum(axis=0)
    return mean, ((x - mean) ** 2 * w).sum(axis=0)


def find_change(t_days: np.ndarray, x: np.ndarray, sigma: np.ndarray, min_change: float,
                drift: bool = True) -> Change | None:
    """The best step or drift in ``x`` (n, k) with 1σ ``sigma`` (n, k); None when the constant
    model explains it (χ² gain < :data:`MIN_CHI2`) or the change is below ``min_change``."""
    n = len(x)
    if n < 4:
        return None
    w = 1.0 / sigma ** 2
    _, chi_null = _wls_constant(x, w)
    best: tuple[float, Change] | None = None
    for j in range(2, n - 1):  # at least two points on each side
        a, chi_a = _wls_constant(x[:j], w[:j])
        b, chi_b = _wls_constant(x[j:], w[j:])
        gain = float((chi_null - chi_a - chi_b).sum())
        var = 1.0 / w[:j].sum(axis=0) + 1.0 / w[j:].sum(axis=0)
        delta = b - a
        z = float(np.linalg.norm(delta / np.sqrt(var)))
        if best is None or gain > best[0]:
            best = (gain, Change("step", j, delta, z))
    if drift:
        for j in range(1, n - 2):  # a hinge: flat to j−1, a line from there
            ramp = np.clip(t_days - t_days[j - 1], 0.0, None)
            design = np.column_stack([np.ones(n), ramp])
            coef, chi = [], []
            for k in range(x.shape[1]):
                sw = np.sqrt(w[:, k])
                c, *_ = np.linalg.lstsq(design * sw[:, None], x[:, k] * sw, rcond=None)
                coef.append(c)
                chi.append(float((((design @ c) - x[:, k]) ** 2 * w[:, k]).sum()))
            coef_a = np.array(coef)
            gain = float((chi_null - np.array(chi)).sum())
            rate = coef_a[:, 1]
            span = float(t_days[-1] - t_days[j - 1])
            cov_rate = []
            for k in range(x.shape[1]):
                m = design.T @ (design * w[:, k][:, None])
                cov_rate.append(np.linalg.pinv(m)[1, 1])
            z = float(np.linalg.norm(rate / np.sqrt(np.array(cov_rate))))
            if best is None or gain > best[0]:
                best = (gain, Change("drift", j, rate * span, z, rate))
    if best is None or best[0] < MIN_CHI2:
        return None
    change = best[1]
    return change if float(np.linalg.norm(change.delta)) >= min_change else None


# -- verdicts ---------------------------------------------------------------------------------
def _arr(value: Any, n: int = 3) -> np.ndarray | None:
    if value is None:
        return None
    a = np.asarray(value, float)
    return a if a.shape == (n,) and np.isfinite(a).all() else None


def _day(t: Any) -> str:
    return t.date().isoformat() if isinstance(t, dt.datetime) else "?"


def _between(a: Any, b: Any) -> str:
    da, db_ = _day(a), _day(b)
    return f"{da} and {db_[5:] if da[:4] == db_[:4] else db_}"


def _axis_words(delta_ut: np.ndarray) -> str:
    k = int(np.argmax(np.abs(delta_ut)))
    return f"{delta_ut[k] * 10:+.0f} mG on {_AXES[k]}"


def compass_history(store: Any) -> dict[tuple[str, int], list[dict[str, Any]]]:
    """(vehicle, compass instance) → its rows, one per flight (the primary source), in time order."""
    logs = _log_table(store)
    vehicle_of = _canonical_vehicles(logs)
    rows = store.query(
        "SELECT r.*, l.path, l.start_time, l.kind, l.flight_id, l.flight_role, l.sysid, l.identity, l.vehicle "
        "FROM compass_rows r JOIN logs l USING (hash) WHERE l.status = 'ok' "
        "ORDER BY l.start_time NULLS LAST, l.path")
    by_flight: dict[tuple[str, int, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        row["vehicle"] = vehicle_of.get(row["hash"], row["vehicle"])
        by_flight[(row["vehicle"], row["instance"], row["flight_id"] or row["hash"])].append(row)
    out: dict[tuple[str, int], list[dict[str, Any]]] = defaultdict(list)
    for (vehicle, instance, _), group in by_flight.items():
        primary = dict(min(group, key=_source_rank))
        primary["other_sources"] = [g for g in group if g is not primary and g["hash"] != primary["hash"]]
        out[(vehicle, instance)].append(primary)
    for series in out.values():
        series.sort(key=lambda r: (r["start_time"] is None, r["start_time"] or dt.datetime.min.replace(tzinfo=dt.UTC)))
    return out


def _source_rank(row: dict[str, Any]) -> tuple[bool, float, bool]:
    """Which of a flight's sources a compass's verdict uses: one with a fit before one without
    (a tlog may stream fewer compasses than the DataFlash log holds), then the smaller mean
    offset σ, then the log the linker made primary."""
    sigma = _arr(row["offset_std_ut"]) if _arr(row["offset_ut"]) is not None else None
    return sigma is None, 0.0 if sigma is None else float(sigma.mean()), row["flight_role"] != "primary"


def judge(series: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Events, verdict and reasons of one compass's history (rows in time order)."""
    events: list[dict[str, Any]] = []
    reasons: list[str] = []
    fitted = [r for r in series if _arr(r["offset_ut"]) is not None and _arr(r["offset_std_ut"]) is not None]
    t0 = next((r["start_time"] for r in series if r["start_time"] is not None), None)

    def days(rows: Sequence[dict[str, Any]]) -> np.ndarray:
        return np.array([(r["start_time"] - t0).total_seconds() / 86400.0 if r["start_time"] and t0 else float(i)
                         for i, r in enumerate(rows)])

    def event(kind: str, rows: Sequence[dict[str, Any]], change: Change, text: str) -> None:
        before, after = rows[change.at - 1], rows[change.at]
        events.append({"kind": kind, "between": [before["path"], after["path"]],
                       "dates": [_day(before["start_time"]), _day(after["start_time"])],
                       "delta_ut": [round(float(v), 4) for v in change.delta], "z": round(change.z, 1),
                       "text": text})

    if len(fitted) >= 4:
        x = np.array([r["offset_ut"] for r in fitted], float)
        s = np.hypot(np.array([r["offset_std_ut"] for r in fitted], float), MODEL_FLOOR_UT)
        change = find_change(days(fitted), x, s, MIN_CHANGE_UT)
        if change is not None:
            before, after = fitted[change.at - 1], fitted[change.at]
            if change.kind == "step":
                text = (f"frame magnetised between {_between(before['start_time'], after['start_time'])}: "
                        f"{_axis_words(change.delta)}, {change.z:.0f}σ")
            else:
                per_week = change.rate_per_day * 7.0
                text = (f"offset drifting since {_day(before['start_time'])}: {_axis_words(per_week)} a week "
                        f"({_axis_words(change.delta)} in all), {change.z:.0f}σ")
            event(change.kind, fitted, change, text)
    motored = [r for r in series if _arr(r["motor_ut_per_a"]) is not None and _arr(r["motor_std_ut_per_a"]) is not None]
    if len(motored) >= 4:
        k = np.array([r["motor_ut_per_a"] for r in motored], float)
        s = np.hypot(np.array([r["motor_std_ut_per_a"] for r in motored], float), MOTOR_FLOOR_UT_PER_A)
        change = find_change(days(motored), k, s, MIN_MOTOR_CHANGE_UT_PER_A, drift=False)
        if change is not None:
            before = np.linalg.norm(k[:change.at].mean(axis=0)) * 10
            after = np.linalg.norm(k[change.at:].mean(axis=0)) * 10
            if after > before:
                b, a = motored[change.at - 1], motored[change.at]
                event("interference", motored, change,
                      f"motor interference rose between {_between(b['start_time'], a['start_time'])}: "
                      f"{before:.1f} → {after:.1f} mG/A, {change.z:.0f}σ")
    noisy = [r for r in series if r["noise_ut"] is not None and r["noise_ut"] > 0]
    if len(noisy) >= 4:
        log_noise = np.log(np.array([[r["noise_ut"]] for r in noisy], float))
        # the noise of a noise estimate from ~300 differences: ~6 %, widened for the motion's share
        change = find_change(days(noisy), log_noise, np.full_like(log_noise, 0.1), math.log(FAILING_NOISE_RATIO),
                             drift=False)
        if change is not None and change.delta[0] > 0:
            b, a = noisy[change.at - 1], noisy[change.at]
            event("failing", noisy, change,
                  f"sensor noise rose between {_between(b['start_time'], a['start_time'])}: "
                  f"{math.exp(log_noise[:change.at].mean()):.2f} → {math.exp(log_noise[change.at:].mean()):.2f} µT, "
                  f"failing sensor")
    latest = series[-1] if series else None
    if latest is not None:
        if (latest["saturated_fraction"] or 0.0) > SATURATION_LIMIT:
            reasons.append(f"{latest['saturated_fraction']:.0%} of the latest flight's readings saturated")
            events.append({"kind": "failing", "between": [latest["path"], latest["path"]], "delta_ut": [],
                           "z": None, "text": "readings saturate"})
        strength, igrf = latest["field_strength_ut"], latest["field_igrf_ut"]
        if strength and igrf and abs(strength / igrf - 1.0) > STRENGTH_TOLERANCE:
            reasons.append(f"field strength {strength:.1f} µT against {igrf:.1f} µT expected (IGRF)")
    recals = []
    for prev, cur in itertools.pairwise(series):
        a, b = _arr(prev["in_force_offset_ut"]), _arr(cur["in_force_offset_ut"])
        if a is not None and b is not None and np.linalg.norm(b - a) >= RECAL_MIN_UT:
            recals.append(f"recalibrated between {_between(prev['start_time'], cur['start_time'])}")
    for e in events:
        reasons.append(e["text"])
    reasons.extend(recals)
    for row in series:
        for other in row.get("other_sources") or []:
            if _disagree(row, other):
                reasons.append(f"the {row['kind']} and {other['kind']} logs of the flight of "
                               f"{_day(row['start_time'])} disagree beyond their σ")
    verdict = "ok"
    if any(e["kind"] in ("failing", "interference") for e in events):
        verdict = "inspect"
    elif latest is not None and (latest["heading_error_now_deg"] or 0.0) > HEADING_LIMIT_DEG:
        verdict = "recalibrate"
    if latest is not None and latest["heading_error_now_deg"] is not None:
        heading = latest["heading_error_now_deg"]
        if heading > HEADING_LIMIT_DEG:
            reasons.append(f"the calibration in force gives {heading:.1f}° heading error now "
                           f"(limit {HEADING_LIMIT_DEG:g}°)")
    if not series or not fitted:
        reasons.append("no flight gave a fit: nothing to judge the calibration against")
    if verdict == "ok" and fitted and not any("heading" in r for r in reasons):
        heading = latest["heading_error_now_deg"] if latest is not None else None
        if heading is not None:
            reasons.insert(0, f"heading error now {heading:.1f}°; no change beyond the σ")
    return {"verdict": verdict, "reasons": reasons, "events": events, "recalibrations": recals}


def _disagree(a: dict[str, Any], b: dict[str, Any]) -> bool:
    xa, xb, sa, sb = (_arr(a["offset_ut"]), _arr(b["offset_ut"]), _arr(a["offset_std_ut"]), _arr(b["offset_std_ut"]))
    if xa is None or xb is None or sa is None or sb is None:
        return False
    z = np.abs(xa - xb) / np.hypot(np.hypot(sa, sb), MODEL_FLOOR_UT)
    return bool(z.max() > DISAGREE_Z)

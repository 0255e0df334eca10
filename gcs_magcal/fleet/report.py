"""``fleet report``: the verdicts as a dict (``--json``, DESIGN.md's shape), a terminal table, and
one self-contained HTML page (inline SVG: offsets over time with σ bands and the events marked,
per vehicle and compass; no script, no network)."""

from __future__ import annotations

import datetime as dt
import html
from collections import defaultdict
from typing import Any

import numpy as np

from gcs_magcal.fleet.history import compass_history, judge


def _floats(value: Any) -> list[float] | None:
    return None if value is None else [round(float(v), 4) for v in value]


def build(store: Any) -> dict[str, Any]:
    """The report dict: ``logs`` counts and per vehicle and compass its verdict and history."""
    counts = store.query("SELECT count(*) FILTER (WHERE status = 'ok') AS ok, count(*) FILTER "
                         "(WHERE status <> 'ok') AS failed, count(DISTINCT flight_id) FILTER (WHERE status = 'ok') "
                         "AS flights FROM logs")[0]
    (last_run,) = store.db.execute("SELECT coalesce(max(skipped), 0) FROM runs WHERE run_id = "
                                   "(SELECT max(run_id) FROM runs)").fetchone()
    failures = store.query("SELECT path, status, error FROM logs WHERE status <> 'ok' ORDER BY path")
    vehicles: dict[str, dict[str, Any]] = {}
    for (vehicle, instance), series in sorted(compass_history(store).items()):
        judged = judge(series)
        first = series[0]
        entry = vehicles.setdefault(vehicle, {"vehicle": vehicle, "sysid": first["sysid"],
                                              "identity": first["identity"], "compasses": []})
        entry["compasses"].append({
            "instance": instance, "device_id": first["device_id"],
            "verdict": judged["verdict"], "reasons": judged["reasons"], "events": judged["events"],
            "history": [{
                "log": r["path"], "time": r["start_time"].isoformat() if r["start_time"] else None,
                "source": r["kind"], "other_sources": [o["path"] for o in r["other_sources"]],
                "offset_ut": _floats(r["offset_ut"]), "offset_std_ut": _floats(r["offset_std_ut"]),
                "in_force_offset_ut": _floats(r["in_force_offset_ut"]),
                "heading_error_now_deg": None if r["heading_error_now_deg"] is None
                else round(float(r["heading_error_now_deg"]), 3),
                "noise_ut": None if r["noise_ut"] is None else round(float(r["noise_ut"]), 4),
                "motor": {"vector": _floats(r["motor_ut_per_a"]), "std": _floats(r["motor_std_ut_per_a"])},
            } for r in series]})
    return {"logs": {"ingested": int(counts["ok"]), "skipped": int(last_run), "failed": int(counts["failed"]),
                     "flights": int(counts["flights"])},
            "vehicles": list(vehicles.values()), "failed_logs": failures}


def table_lines(report: dict[str, Any]) -> list[str]:
    """The terminal table (≤ 80 columns): one line per vehicle and compass, then its reasons."""
    from gcs_magcal.report import wrap

    logs = report["logs"]
    lines = [f"{logs['ingested']} logs ({logs['flights']} flights), {logs['failed']} failed", ""]
    lines.append(f"{'vehicle':<38} {'mag':>3} {'verdict':<12} {'flights':>7} {'hdg now':>8}")
    counts: dict[str, int] = defaultdict(int)
    for vehicle in report["vehicles"]:
        for c in vehicle["compasses"]:
            counts[c["verdict"]] += 1
            heading = next((h["heading_error_now_deg"] for h in reversed(c["history"])
                            if h["heading_error_now_deg"] is not None), None)
            name = vehicle["vehicle"] if len(vehicle["vehicle"]) <= 38 else vehicle["vehicle"][:35] + "..."
            hdg = "-" if heading is None else f"{heading:.1f}°"
            lines.append(f"{name:<38} {c['instance']:>3} {c['verdict']:<12} {len(c['history']):>7} {hdg:>8}")
            if c["verdict"] != "ok":
                for reason in c["reasons"]:
                    lines.extend(wrap(reason, "    "))
    lines.append("")
    lines.append("verdicts: " + ", ".join(f"{counts[v]} {v}" for v in ("ok", "recalibrate", "inspect")))
    for failure in report.get("failed_logs", [])[:20]:
        lines.extend(wrap(f"{failure['status']}: {failure['path']}: {failure['error']}", "  "))
    return lines


# -- HTML ----------------------------------------------------------------------------------
_COLOURS = ("#c0392b", "#27ae60", "#2471a3")
_MIN_SPAN_UT = 2.0  # the least height of a plot: about 2.5° of heading at 45 µT
_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Fleet compass health</title>
<style>
body{{font:14px system-ui,sans-serif;margin:1.5em;color:#222}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:left}} .ok{{color:#1e8449}}
.recalibrate{{color:#b9770e}} .inspect{{color:#c0392b;font-weight:bold}} section{{margin:1.5em 0}}
svg{{background:#fafafa;border:1px solid #ddd}}
</style></head><body>
<h1>Fleet compass health</h1>
<p>{summary}</p>
<table id="fleet"><tr><th>vehicle</th><th>compass</th><th>verdict</th><th>flights</th><th>reasons</th></tr>
{rows}
</table>
{plots}
</body></html>
"""


def _svg(history: list[dict[str, Any]], events: list[dict[str, Any]], width: int = 720, height: int = 220) -> str:
    """Offsets (X, Y, Z, µT) over time, each with its ±2σ band; the events as vertical lines."""
    points = [(h["time"], h["offset_ut"], h["offset_std_ut"]) for h in history
              if h["time"] and h["offset_ut"] and h["offset_std_ut"]]
    if len(points) < 2:
        return "<p>too few fitted flights to plot</p>"
    times = np.array([dt.datetime.fromisoformat(t).timestamp() for t, _, _ in points])
    x = np.array([p[1] for p in points], float)
    s = np.array([p[2] for p in points], float)
    pad = 40
    lo_t, hi_t = times.min(), max(times.max(), times.min() + 1)
    # each axis about its own median: the changes show, not the offsets' sizes
    centred = x - np.median(x, axis=0)
    lo_v, hi_v = float((centred - 2 * s).min()), float((centred + 2 * s).max())
    if hi_v - lo_v < _MIN_SPAN_UT:  # a steady compass looks steady, not its noise magnified
        mid = (hi_v + lo_v) / 2
        lo_v, hi_v = mid - _MIN_SPAN_UT / 2, mid + _MIN_SPAN_UT / 2
    span_v = hi_v - lo_v
    px = lambda t: pad + (t - lo_t) / (hi_t - lo_t) * (width - 2 * pad)  # noqa: E731
    py = lambda v: height - pad / 2 - (v - lo_v) / span_v * (height - pad)  # noqa: E731
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}">']
    for k, colour in enumerate(_COLOURS):
        upper = " ".join(f"{px(t):.1f},{py(v + 2 * e):.1f}" for t, v, e in zip(times, centred[:, k], s[:, k],
                                                                                   strict=True))
        lower = " ".join(f"{px(t):.1f},{py(v - 2 * e):.1f}" for t, v, e in
                         reversed(list(zip(times, centred[:, k], s[:, k], strict=True))))
        parts.append(f'<polygon points="{upper} {lower}" fill="{colour}" fill-opacity="0.18" stroke="none"/>')
        line = " ".join(f"{px(t):.1f},{py(v):.1f}" for t, v in zip(times, centred[:, k], strict=True))
        parts.append(f'<polyline points="{line}" fill="none" stroke="{colour}" stroke-width="1.5"/>')
        parts.append(f'<text x="{width - pad + 4}" y="{14 + 14 * k}" fill="{colour}">{"XYZ"[k]}</text>')
    by_log = {h["log"]: h["time"] for h in history}
    for e in events:
        after = by_log.get(e["between"][1]) if e.get("between") else None
        if after:
            ex = px(dt.datetime.fromisoformat(after).timestamp())
            parts.append(f'<line x1="{ex:.1f}" y1="0" x2="{ex:.1f}" y2="{height}" stroke="#000" '
                         f'stroke-dasharray="4 3"><title>{html.escape(e["text"])}</title></line>')
            parts.append(f'<text x="{ex + 3:.1f}" y="{height - 4}" font-size="11">{html.escape(e["kind"])}</text>')
    parts.append(f'<text x="4" y="12" font-size="11">offset − median, µT (±2σ bands), {span_v:.2f} µT tall'
                 "</text>")
    parts.append(f'<text x="{pad}" y="{height - 4}" font-size="11">{history[0]["time"][:10]}</text>')
    parts.append("</svg>")
    return "".join(parts)


def html_page(report: dict[str, Any]) -> str:
    """One page, no external resource: the fleet table, then a plot per vehicle and compass."""
    rows, plots = [], []
    for number, (vehicle, c) in enumerate((v, c) for v in report["vehicles"] for c in v["compasses"]):
        name = html.escape(vehicle["vehicle"])
        anchor = f"compass-{number}"
        reasons = "<br>".join(html.escape(r) for r in c["reasons"])
        rows.append(f'<tr><td><a href="#{anchor}">{name}</a></td><td>{c["instance"]}</td>'
                    f'<td class="{c["verdict"]}">{c["verdict"]}</td><td>{len(c["history"])}</td>'
                    f"<td>{reasons}</td></tr>")
        plots.append(f'<section id="{anchor}"><h3>{name}, compass {c["instance"]}: '
                     f'<span class="{c["verdict"]}">{c["verdict"]}</span></h3>'
                     f"{_svg(c['history'], c['events'])}</section>")
    logs = report["logs"]
    summary = (f"{logs['ingested']} logs, {logs['flights']} flights, {logs['failed']} failed; "
               f"{sum(len(v['compasses']) for v in report['vehicles'])} compasses on "
               f"{len(report['vehicles'])} vehicles")
    return _PAGE.format(summary=html.escape(summary), rows="\n".join(rows), plots="\n".join(plots))

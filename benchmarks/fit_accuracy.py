"""Monte-Carlo accuracy of every fit method against the Cramér–Rao bound (crlb.md).

Each trial draws a symmetric distortion D (eigenvalues 50 µT·(1 ± 15 %) along random axes,
normalised so det(D)^(1/3) = 50 µT, the field strength as the sensor sees it) and a bias b of
random direction and length up to 1.5 × 50 µT, then samples m = D u + b + e for the scenario's
attitudes. Reported per method: RMS offset error / CRLB (directions as nuisance parameters),
RMS error of the six D entries / CRLB, 95th-percentile and worst heading error of a level
vehicle turning 360° at 64° inclination, worst offset error and failures.

    python benchmarks/fit_accuracy.py [--trials 500] [--seed 1]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

from gcs_magcal import Calibration, fit
from gcs_magcal.fit import FitError
from gcs_magcal.fit import synthetic as syn

FIELD_UT = 50.0
INCLINATION_DEG = 64.0
METHODS = ("minmax", "sphere", "ls", "als", "ml", "ardupilot")


@dataclass(frozen=True)
class Scenario:
    name: str
    n: int
    noise_ut: float
    tilt_max_deg: float | None = None
    field_given: bool = False
    # targets for the default method (None = not required)
    offset_ratio: float | None = None
    matrix_ratio: float | None = None
    heading_p95_deg: float | None = None
    offset_max_ut: float | None = None


SCENARIOS = (
    Scenario("full sphere, 300, σ=0.3", 300, 0.3, offset_ratio=1.05, matrix_ratio=1.10),
    Scenario("full sphere, 1000, σ=3", 1000, 3.0, offset_ratio=1.05, heading_p95_deg=1.8),
    Scenario("full sphere, 300, σ=8", 300, 8.0, offset_ratio=1.15),
    Scenario("yaw, tilt ≤ 45°, 600, σ=0.5", 600, 0.5, tilt_max_deg=45, offset_ratio=1.25, heading_p95_deg=0.5),
    Scenario("yaw, tilt ≤ 20°, 600, σ=0.5, H given", 600, 0.5, tilt_max_deg=20, field_given=True,
             heading_p95_deg=2.0, offset_max_ut=5.0),
    # supplementary (no targets): the two bound-limited heading cases with twice the samples
    Scenario("supplementary: yaw, tilt ≤ 45°, 1200, σ=0.5", 1200, 0.5, tilt_max_deg=45),
    Scenario("supplementary: yaw, tilt ≤ 20°, 1200, σ=0.5, H given", 1200, 0.5, tilt_max_deg=20, field_given=True),
)


def crlb(distortion: NDArray[np.float64], directions: NDArray[np.float64], noise_ut: float) -> NDArray[np.float64]:
    """9 × 9 bound for θ = (b, D11, D22, D33, D12, D13, D23), directions as nuisance (crlb.md)."""
    n = directions @ np.linalg.inv(distortion).T
    n /= np.linalg.norm(n, axis=1)[:, None]
    u = directions
    g = np.column_stack([n, n[:, 0] * u[:, 0], n[:, 1] * u[:, 1], n[:, 2] * u[:, 2],
                         n[:, 0] * u[:, 1] + n[:, 1] * u[:, 0], n[:, 0] * u[:, 2] + n[:, 2] * u[:, 0],
                         n[:, 1] * u[:, 2] + n[:, 2] * u[:, 1]])
    return np.linalg.inv(g.T @ g / noise_ut**2)


def held_crlb(bound: NDArray[np.float64], distortion: NDArray[np.float64]) -> NDArray[np.float64]:
    """The bound with det(D) known (field strength given): J⁻¹ − J⁻¹cᵀ(cJ⁻¹cᵀ)⁻¹cJ⁻¹, c = ∂ log det D/∂θ."""
    inv = np.linalg.inv(distortion)
    c = np.r_[np.zeros(3), inv[0, 0], inv[1, 1], inv[2, 2], 2 * inv[0, 1], 2 * inv[0, 2], 2 * inv[1, 2]][None, :]
    k = bound @ c.T
    return bound - k @ k.T / float((c @ k)[0, 0])


def ideal_calibration(rng: np.random.Generator, bound: NDArray[np.float64], distortion: NDArray[np.float64],
                      bias: NDArray[np.float64]) -> Calibration:
    """An efficient unbiased estimate: θ̂ ~ N(θ, CRLB), as a calibration (A = H·D̂⁻¹)."""
    vals, vecs = np.linalg.eigh(0.5 * (bound + bound.T))
    delta = vecs @ (np.sqrt(np.maximum(vals, 0)) * rng.normal(size=9))
    e = delta[3:]
    d_hat = distortion + np.array([[e[0], e[3], e[4]], [e[3], e[1], e[5]], [e[4], e[5], e[2]]])
    return Calibration(bias + delta[:3], FIELD_UT * np.linalg.inv(d_hat), FIELD_UT)


def d_entries(d: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([d[0, 0], d[1, 1], d[2, 2], d[0, 1], d[0, 2], d[1, 2]])


def ardupilot_fit(x: NDArray[np.float64], field_ut: float | None) -> Calibration:
    """ArduPilot CompassCalibrator's fit (ardupilot.md §1.3), in µT: residual r − |M (x + o)|.

    o = −mean, r = 20 µT (200 mG); 25 sphere-LM steps on (r, o); then 20 ellipsoid-LM steps on
    (o, diag, offdiag) with r held. LM: λ = 1, factor 10, two solves per step, keep the better.
    """
    def matrix(p: NDArray[np.float64]) -> NDArray[np.float64]:
        d, od = p[3:6], p[6:9]
        return np.array([[d[0], od[0], od[1]], [od[0], d[1], od[2]], [od[1], od[2], d[2]]])

    def residual(p: NDArray[np.float64], r: float) -> NDArray[np.float64]:
        return r - np.linalg.norm((x + p[:3]) @ matrix(p).T, axis=1)

    def jac_sphere(p: NDArray[np.float64]) -> NDArray[np.float64]:
        v = x + p[:3]
        return np.column_stack([np.ones(len(x)), -v / np.linalg.norm(v, axis=1)[:, None]])

    def jac_ellipsoid(p: NDArray[np.float64], r: float) -> NDArray[np.float64]:
        m = matrix(p)
        v = x + p[:3]
        y = v @ m.T
        yh = y / np.linalg.norm(y, axis=1)[:, None]
        cols = [-(yh @ m)]
        cols.append(-(yh * v))
        cols.append(-np.column_stack([yh[:, 0] * v[:, 1] + yh[:, 1] * v[:, 0],
                                      yh[:, 0] * v[:, 2] + yh[:, 2] * v[:, 0],
                                      yh[:, 1] * v[:, 2] + yh[:, 2] * v[:, 1]]))
        return np.hstack(cols)

    def lm(params: NDArray[np.float64], steps: int, sphere: bool) -> NDArray[np.float64]:
        lam = 1.0
        r_of = (lambda q: q[9]) if sphere else (lambda q: params[9])
        def cost(q):
            res = residual(q, r_of(q))
            return float(res @ res)
        for _ in range(steps):
            res = residual(params, r_of(params))
            c0 = float(res @ res)
            if sphere:
                j = jac_sphere(params)
                idx = [9, 0, 1, 2]
            else:
                j = jac_ellipsoid(params, r_of(params))
                idx = list(range(9))
            jtj, jtr = j.T @ j, j.T @ res
            cands = []
            for lm_lam in (lam, lam / 10):
                step = np.linalg.solve(jtj + lm_lam * np.eye(len(idx)), jtr)
                q = params.copy()
                q[idx] -= step
                cands.append((cost(q), q))
            if cands[0][0] >= c0 and cands[1][0] >= c0:
                lam *= 10
            elif cands[1][0] <= cands[0][0]:
                lam /= 10
                params = cands[1][1]
            else:
                params = cands[0][1]
        return params

    p = np.r_[-x.mean(axis=0), np.ones(3), np.zeros(3), 20.0]
    p = lm(p, 25, sphere=True)
    p = lm(p, 20, sphere=False)
    r = float(p[9])
    h = field_ut if field_ut is not None else r
    return Calibration(-p[:3], matrix(p) * h / r, h)


def heading_errors_deg(cal: Calibration, distortion: NDArray[np.float64], bias: NDArray[np.float64]) -> float:
    """Worst heading error (degrees) of a level vehicle turning 360° (crlb.md's last paragraph)."""
    psi = syn.level_turn_headings(360)
    raw = syn.level_turn_directions(psi, INCLINATION_DEG) @ distortion.T + bias
    err = syn.heading_rad(cal.correct(raw)) - psi
    return float(np.degrees(np.abs(np.angle(np.exp(1j * err))).max()))


def run_scenario(sc: Scenario, trials: int, rng: np.random.Generator) -> tuple[dict, dict]:
    errs: dict[str, dict[str, list[float]]] = {m: {"b2": [], "d2": [], "head": [], "bmax": [], "pred": []}
                                               for m in METHODS}
    fails = dict.fromkeys(METHODS, 0)
    models: dict[str, int] = {}
    bound_b, bound_d, times, ideal_heading, bound_used = [], [], [], [], []
    for _ in range(trials):
        d, b = syn.random_distortion(rng, FIELD_UT)
        d *= FIELD_UT / np.linalg.det(d) ** (1 / 3)
        u = syn.body_directions(rng, sc.n, sc.tilt_max_deg, INCLINATION_DEG)
        x = syn.samples(rng, u, d, b, sc.noise_ut)
        c = crlb(d, u, sc.noise_ut)
        c_used = held_crlb(c, d) if sc.field_given else c
        bound_used.append(np.trace(c_used[:3, :3]))
        ideal_heading.append(heading_errors_deg(ideal_calibration(rng, c_used, d, b), d, b))
        bound_b.append(np.trace(c[:3, :3]))
        bound_d.append(np.trace(c[3:, 3:]))
        h = FIELD_UT if sc.field_given else None
        for m in METHODS:
            try:
                t0 = time.perf_counter()
                if m == "ardupilot":
                    cal = ardupilot_fit(x, h)
                else:
                    res = fit(x, h, method=m, inclination_deg=INCLINATION_DEG)
                    cal = res.calibration
                    if m == "ml":
                        times.append(time.perf_counter() - t0)
                        models[res.model + (" (radius held)" if res.radius_held else "")] = \
                            models.get(res.model + (" (radius held)" if res.radius_held else ""), 0) + 1
                        errs[m]["pred"].append(res.heading_error_deg)
            except (FitError, np.linalg.LinAlgError, ValueError):
                fails[m] += 1
                continue
            d_hat = cal.field_strength * np.linalg.inv(cal.matrix)
            d_hat = 0.5 * (d_hat + d_hat.T)
            e_b = cal.offset - b
            errs[m]["b2"].append(float(e_b @ e_b))
            errs[m]["bmax"].append(float(np.linalg.norm(e_b)))
            errs[m]["d2"].append(float(np.sum((d_entries(d_hat) - d_entries(d)) ** 2)))
            errs[m]["head"].append(heading_errors_deg(cal, d, b))
    rb, rd = np.sqrt(np.mean(bound_b)), np.sqrt(np.mean(bound_d))
    table = {}
    for m in METHODS:
        e = errs[m]
        if not e["b2"]:
            table[m] = None
            continue
        table[m] = {
            "offset_ratio": np.sqrt(np.mean(e["b2"])) / rb,
            "matrix_ratio": np.sqrt(np.mean(e["d2"])) / rd,
            "offset_rms": np.sqrt(np.mean(e["b2"])),
            "offset_max": max(e["bmax"]),
            "head_p95": float(np.percentile(e["head"], 95)),
            "head_max": max(e["head"]),
            "pred_p95": float(np.percentile(e["pred"], 95)) if e["pred"] else None,
            "head_p95_se": bootstrap_p95_se(np.array(e["head"]), rng),
            "fails": fails[m],
        }
    info = {"crlb_offset": rb, "crlb_matrix": rd, "models": models, "ml_ms": 1e3 * float(np.median(times)),
            "ideal_head_p95": float(np.percentile(ideal_heading, 95)),
            "crlb_offset_held": float(np.sqrt(np.mean(bound_used)))}
    return table, info


def bootstrap_p95_se(values: NDArray[np.float64], rng: np.random.Generator, resamples: int = 400) -> float:
    """Standard error of the 95th percentile, by bootstrap (how far the p95 column is from exact)."""
    idx = rng.integers(0, len(values), size=(resamples, len(values)))
    return float(np.std(np.percentile(values[idx], 95, axis=1)))


def verdict(sc: Scenario, row: dict | None) -> list[str]:
    if row is None:
        return ["**not met** (every trial failed)"]
    out = []
    for key, target, label in (("offset_ratio", sc.offset_ratio, "offset ratio"),
                               ("matrix_ratio", sc.matrix_ratio, "matrix ratio"),
                               ("head_p95", sc.heading_p95_deg, "heading p95"),
                               ("offset_max", sc.offset_max_ut, "worst offset error")):
        if target is not None:
            ok = row[key] <= target and (key != "offset_max" or row["fails"] == 0)
            out.append(f"{label} {row[key]:.3g} ≤ {target:g}: **{'met' if ok else 'NOT met'}**")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fit_accuracy.md"))
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    md = [header("Fit accuracy against the Cramér–Rao bound",
                 f"python benchmarks/fit_accuracy.py --trials {args.trials} --seed {args.seed}")]
    md.append(f"{args.trials} Monte-Carlo trials per scenario; D symmetric, eigenvalues 50 µT·(1 ± 15 %), "
              "det(D)^(1/3) = 50 µT; |b| uniform up to 75 µT; heading: level vehicle, 360°, inclination 64°. "
              "Ratios: RMS error over trials / √(mean CRLB trace) (offset: 3 entries, matrix: 6 entries of D). "
              "`ardupilot` = CompassCalibrator-style sphere LM then ellipsoid LM with r held. "
              "Default method = `ml` (model=auto).\n")
    for sc in SCENARIOS:
        table, info = run_scenario(sc, args.trials, rng)
        md.append(f"\n## {sc.name}\n")
        md.append(f"CRLB: offset {info['crlb_offset']:.3g} µT, matrix {info['crlb_matrix']:.3g} µT. "
                  f"Heading p95 of an ideal efficient estimator (θ̂ drawn from N(θ, CRLB)"
                  f"{', det D known' if sc.field_given else ''}): "
                  f"{info['ideal_head_p95']:.3g}°. "
                  f"Models chosen by `ml` auto: {info['models']}; median `ml` fit time {info['ml_ms']:.1f} ms.\n")
        md.append("| method | offset RMS / CRLB | matrix RMS / CRLB | offset RMS µT | worst offset µT | "
                  "heading p95 ° | heading max ° | failures |")
        md.append("|---|---:|---:|---:|---:|---:|---:|---:|")
        for m in METHODS:
            r = table[m]
            if r is None:
                md.append(f"| {m} | – | – | – | – | – | – | {args.trials} |")
                continue
            md.append(f"| {m} | {r['offset_ratio']:.3f} | {r['matrix_ratio']:.3f} | {r['offset_rms']:.3g} | "
                      f"{r['offset_max']:.3g} | {r['head_p95']:.3g} | {r['head_max']:.3g} | {r['fails']} |")
        if sc.field_given and table["ml"]:
            md.append(f"\nWith det D known (the field strength given) the offset bound is "
                      f"{info['crlb_offset_held']:.3g} µT; "
                      f"`ml` offset RMS / that bound = {table['ml']['offset_rms'] / info['crlb_offset_held']:.3f}.")
        if table["ml"]:
            md.append(f"\n`ml` heading p95 {table['ml']['head_p95']:.3g}° ± {table['ml']['head_p95_se']:.2g}° "
                      "(bootstrap standard error).")
        if table["ml"] and table["ml"]["pred_p95"] is not None:
            md.append(f"\n`ml` predicted heading_error_deg (p95 over trials): {table['ml']['pred_p95']:.3g}°.")
        checks = verdict(sc, table["ml"])
        if checks:
            md.append("\nTargets (default method): " + "; ".join(checks) + "\n")
        print("\n".join(md[-(len(METHODS) + 6):]), flush=True)
    md.append(f"\nTotal run time {time.time() - t0:.0f} s.\n")
    Path(args.out).write_text("\n".join(md), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""Mount-rotation check: correct rotations, false changes and heading after upload.

Run: python benchmarks/rotation_check.py [--seeds 1] [--samples 600]
(writes benchmarks/results/rotation_check.md; a few minutes on a shared machine)

Each trial is one compass of one firmware (ArduPilot COMPASS_ORIENT, PX4 CAL_MAGn_ROT, every
distinct rotation of the enum as the true mounting):

1. raw readings ``m = D · R_trueᵀ · Q_iᵀ f + b + e`` (gcs_magcal.fit.synthetic: soft iron up to
   ±15 %, hard iron up to 1.5× the field, e ~ N(0, 0.3 µT²) — an IST8310's noise), attitudes
   ``Q_i`` from a tumble (uniform), a heavy session (any yaw, tilt ≤ 30°) or a yaw-only one
(tilt ≤ 8°, as recordings/ardupilot_yaw_heavy), reported by the
   AHRS with a constant 0.5° levelling error plus 0.7° of white error per sample;
2. the firmware's fitting frame: ArduPilot rotates by the COMPASS_ORIENT in force, PX4 not;
3. the tool's fit (``gcs_magcal.fit.fit``, IGRF strength), then ``check_rotation`` and the
   gate's ``judge_rotation`` on an external compass: the rotation written and the offsets and
   matrix re-expressed as the session does;
4. the heading a level vehicle would then show, against the truth, over 360° of heading.

"Wrong in force": the rotation in force is the truth turned by yaw 90° (a GPS puck turned on
its mast); "right in force": in force = truth, so any change is a false change. Outcomes:
*correct* (the rotation after upload is the true one), *refused* (the gate refuses and nothing
is written), *wrong* (a wrong rotation would be uploaded — the failure).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import header

from gcs_magcal.attitude import q_to_matrices
from gcs_magcal.checks.gate import judge_rotation
from gcs_magcal.checks.rotation import Mount, check_rotation, check_with_reference, reexpress
from gcs_magcal.firmware import rotations as rot
from gcs_magcal.fit import fit
from gcs_magcal.fit.synthetic import random_attitudes, random_distortion

RESULTS = Path(__file__).resolve().parent / "results" / "rotation_check.md"
FIELD_NED_UT = np.array([21.5, 1.4, 43.3])  # Zurich, IGRF 2026
NOISE_UT = 0.3
ATTITUDE_WHITE_DEG = 0.7
ATTITUDE_BIAS_DEG = 0.5


def _rotvec_quats(vectors: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(vectors, axis=1)
    axis = vectors / np.where(angle > 0, angle, 1.0)[:, None]
    return np.column_stack([np.cos(angle / 2), np.sin(angle / 2)[:, None] * axis])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.column_stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _level_heading_error_deg(firmware: str, true_mount: np.ndarray, written_mount: np.ndarray,
                             distortion: np.ndarray, bias: np.ndarray, cal, frame_written: bool) -> float:
    """Worst heading error of a level vehicle after the upload: the firmware's corrected body
    field (ArduPilot A'(R_w m − b'); PX4 R_w A (m − b)) against the true body field."""
    psi = np.radians(np.arange(0.0, 360.0, 2.0))
    c, s = np.cos(psi), np.sin(psi)
    f = FIELD_NED_UT
    body = np.column_stack([c * f[0] + s * f[1], -s * f[0] + c * f[1], np.full_like(psi, f[2])])
    raw_sensor = (body @ np.linalg.inv(true_mount).T) @ distortion.T + bias
    if firmware == "ardupilot" and frame_written:
        seen = cal.correct(raw_sensor @ written_mount.T)
    else:
        seen = cal.correct(raw_sensor) @ written_mount.T
    err = np.arctan2(seen[:, 1], seen[:, 0]) - np.arctan2(body[:, 1], body[:, 0])
    err = (err + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.max(np.abs(err))))


def trial(firmware: str, true: rot.Rotation, in_force: rot.Rotation, tilt: float | None, n: int,
          seed: int, reference: bool = False) -> tuple[str, float | None, bool]:
    """(outcome, heading error after upload or None when refused, the rotation was changed).

    ``reference``: the vehicle also has an internal compass (board rotation right, its own
    errors and fit), which gives the heading when the inclination cannot decide (the session's
    rule, ``check_with_reference``)."""
    rng = np.random.default_rng(seed)
    q = random_attitudes(rng, n, tilt)
    body = np.einsum("nji,j->ni", q_to_matrices(q), FIELD_NED_UT)
    strength = float(np.linalg.norm(FIELD_NED_UT))
    distortion, bias = random_distortion(rng, 1.0, 0.15, 1.5 * strength)
    times = np.arange(n) * 50_000.0
    raw_sensor = (body @ np.linalg.inv(true.matrix).T) @ distortion.T + bias + rng.normal(0, NOISE_UT, (n, 3))
    frame = in_force.matrix if firmware == "ardupilot" else np.eye(3)
    raw_fit = raw_sensor @ frame.T
    level_error = _rotvec_quats(np.tile(np.radians([ATTITUDE_BIAS_DEG, -ATTITUDE_BIAS_DEG, 0.0]), (n, 1)))
    white = _rotvec_quats(rng.normal(0, np.radians(ATTITUDE_WHITE_DEG), (n, 3)))
    q_reported = _qmul(_qmul(q, level_error), white)
    result = fit(raw_fit, field_strength=strength, model="auto")
    cal = result.calibration
    check = check_rotation(cal.correct(raw_fit), q_reported, FIELD_NED_UT, firmware=firmware, in_force=in_force,
                           frame_rotation=frame, field_strength_ut=strength)
    if reference and check.status == "ambiguous":
        d_ref, b_ref = random_distortion(rng, 1.0, 0.15, 0.6 * strength)
        raw_ref = body @ d_ref.T + b_ref + rng.normal(0, 0.45, (n, 3))  # an AK09916's noise
        ref_body = fit(raw_ref, field_strength=strength, model="auto").calibration.correct(raw_ref)
        check = check_with_reference(times, cal.correct(raw_fit), times, q_reported, FIELD_NED_UT, lag_us=0.0,
                                     reference_time_us=times, reference_body_ut=ref_body, reference_lag_us=0.0,
                                     reference_name="the internal compass", firmware=firmware,
                                     in_force=in_force, frame_rotation=frame, field_strength_ut=strength)
    param = "COMPASS_ORIENT" if firmware == "ardupilot" else "CAL_MAG0_ROT"
    mount = Mount(firmware, in_force, True, param, None, frame)
    verdict = judge_rotation(check, mount)
    if verdict.reasons:
        return "refused", None, False
    written = verdict.target or in_force
    if verdict.target is not None and firmware == "ardupilot":
        cal = reexpress(cal, frame, verdict.target.matrix)
    heading = _level_heading_error_deg(firmware, true.matrix, written.matrix, distortion, bias, cal,
                                       frame_written=True)
    if rot.same_rotation(written, true):
        outcome = "correct"
    else:  # kept because nothing could tell (ambiguous, warned), or decided wrongly
        outcome = "kept, undecidable" if check.status == "ambiguous" else "wrong"
    return outcome, heading, verdict.target is not None


def _wrong_in_force(firmware: str, true: rot.Rotation) -> rot.Rotation:
    """A rotation yaw 90° away from the truth (the commonest mistake: a GPS puck turned)."""
    turned = rot.euler_matrix(0, 0, 90) @ true.matrix
    for c in rot.candidates(firmware):
        if np.allclose(c.matrix, turned, atol=1e-6):
            return c
    return rot.lookup(firmware, 0) if true.value != 0 else rot.lookup(firmware, 2)


def run(seeds: int, n: int) -> dict:
    rows = {}
    for firmware in ("ardupilot", "px4"):
        for mode, tilt, reference in (("tumble", None, False), ("heavy (yaw, tilt ≤ 30°)", 30.0, False),
                                      ("yaw only (tilt ≤ 8°)", 8.0, False),
                                      ("yaw only + internal compass heading", 8.0, True)):
            for case in ("wrong in force", "right in force"):
                stats = {"correct": 0, "refused": 0, "kept, undecidable": 0, "wrong": 0, "changed": 0,
                         "headings": []}
                for true in rot.candidates(firmware):
                    in_force = _wrong_in_force(firmware, true) if case == "wrong in force" else true
                    for s in range(seeds):
                        outcome, heading, changed = trial(firmware, true, in_force, tilt, n,
                                                          seed=1000 * s + true.value, reference=reference)
                        stats[outcome] += 1
                        stats["changed"] += changed
                        if heading is not None:
                            stats["headings"].append(heading)
                rows[(firmware, mode, case)] = stats
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=1, help="trials per rotation and case")
    parser.add_argument("--samples", type=int, default=600, help="samples per trial")
    args = parser.parse_args()
    t0 = time.perf_counter()
    rows = run(args.seeds, args.samples)
    elapsed = time.perf_counter() - t0
    text = header("Mount-rotation check", f"python benchmarks/rotation_check.py --seeds {args.seeds} "
                                         f"--samples {args.samples}")
    text += (f"Every distinct rotation of each enum as the true mounting, {args.seeds} trials each, "
             f"{args.samples} samples per trial; noise {NOISE_UT} µT, attitude error {ATTITUDE_BIAS_DEG}° "
             f"levelling + {ATTITUDE_WHITE_DEG}° white; soft iron ±15 %, hard iron ≤ 1.5× the field. "
             f"'Wrong in force': the rotation in force is the truth turned by yaw 90°. "
             f"Heading error: worst over 360° of a level vehicle after the upload (accepted trials). "
             f"Run time {elapsed:.0f} s.\n\n"
             "'Kept, undecidable': several rotations fit the inclination alike and the one in force is "
             "among them, so it is kept with a warning (no heading reference); 'wrong': the check "
             "decided on a wrong rotation.\n\n"
             "| firmware | session | rotation in force | trials | correct | refused | kept, undecidable | "
             "wrong | changed | heading error median / max |\n|---|---|---|---:|---:|---:|---:|---:|---:|---|\n")
    for (firmware, mode, case), s in rows.items():
        total = s["correct"] + s["refused"] + s["kept, undecidable"] + s["wrong"]
        h = np.asarray(s["headings"])
        heading = f"{np.median(h):.2f}° / {np.max(h):.2f}°" if len(h) else "—"
        text += (f"| {firmware} | {mode} | {case} | {total} | {s['correct'] / total:.1%} | "
                 f"{s['refused'] / total:.1%} | {s['kept, undecidable'] / total:.1%} | {s['wrong'] / total:.1%} | "
                 f"{s['changed'] / total:.1%} | "
                 f"{heading} |\n")
    right = [s for (_, _, case), s in rows.items() if case == "right in force"]
    false_changes = sum(s["changed"] for s in right)
    text += (f"\nGoals: 100 % correct on tumbles; heavy sessions refuse when unsure (never 'wrong'); "
             f"false changes when the rotation in force is right: {false_changes} of "
             f"{sum(s['correct'] + s['refused'] + s['kept, undecidable'] + s['wrong'] for s in right)} (goal 0); "
             f"wrong decisions: {sum(s['wrong'] for s in rows.values())} (goal 0).\n")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

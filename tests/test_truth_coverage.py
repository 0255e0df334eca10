"""The coach and the gate agree in every mode (issue 19, deliver 6).

Each mode's coach is driven to "done" on simulated motions, and the gate's coverage rule
(``checks.gate``, with the need the session gives it) is then asked about the same samples
after the final fit. The case of the issue: ``calibrate --heavy --max-tilt 20`` turned through
full yaw turns level and tilted 14–20° each way; the coach said covered and the gate refused
"only 16 of the 22 sections a vehicle can reach by yaw with tilts up to 20° were covered (17
needed)" — the coach let "nothing reachable empty at the thinning spacing" stand for the
sections. Pure Python, 20 Hz samples, a fit every 0.5 s, the coach every 0.2 s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_coach_closed_loop import coach_step
from test_coverage_tumbles import FIELD_NED_UT, TRUE_OFFSET_UT, TRUTH, distort, slerp_toward

from gcs_magcal import fit
from gcs_magcal.attitude import q_from_euler, q_mul, q_to_matrix
from gcs_magcal.calibration import Calibration
from gcs_magcal.checks.gate import _check_coverage_need
from gcs_magcal.coach import coverage_need
from gcs_magcal.coach.coverage import CoverageMap, sections_lit
from gcs_magcal.coach.flight import FlightCoach
from gcs_magcal.coach.tumble import Coach

RATE_HZ = 20
DT_US = 1_000_000 // RATE_HZ


def _yaw_turns(poses: list[tuple[float, float]], rate_deg_s: float = 30.0):
    """Full yaw turns at each (roll, pitch) in degrees, repeated."""
    while True:
        for roll, pitch in poses:
            for k in range(int(360 / rate_deg_s * RATE_HZ)):
                yield q_from_euler(math.radians(roll), math.radians(pitch), math.radians(k * rate_deg_s / RATE_HZ))


def _each_way(tilts: tuple[float, ...]) -> list[tuple[float, float]]:
    return [(0.0, 0.0)] + [(r, p) for t in tilts for r, p in ((0, -t), (0, t), (-t, 0), (t, 0))]


def coach_until_done(coach: Coach, truth: Calibration, motion, need, *, model: str, follow_after_s: float | None,
                     limit_s: float = 600.0, seed: int = 0):
    """Run the loop: the scripted ``motion`` (an iterator of attitudes), then from ``follow_after_s``
    (None: never) a pilot turning toward the coach's target at 60°/s. Returns (done_at_s, the
    gate's coverage check on the final fit's mask, the targets asked for)."""
    rng = np.random.default_rng(seed)
    cov, fr, advice, targets = CoverageMap(), None, None, []
    q = next(motion)
    for k in range(int(limit_s * RATE_HZ)):
        t_us = k * DT_US
        fr = coach_step(coach, cov, fr, q, t_us, k, RATE_HZ, rng, 0.1, truth, model)
        if k % (RATE_HZ // 5) == 0:
            advice = coach.advise(cov, fr, q, FIELD_NED_UT, now_us=t_us, need=need)
            if advice.done:
                final = fit(cov.kept_ut, field_strength=truth.field_strength, model=model)
                cov.recentre(final.calibration)  # the gate judges the final fit's sections
                return t_us * 1e-6, _check_coverage_need(need, cov.mask), targets
            if advice.target_q is not None:
                targets.append(advice.target_q)
        following = follow_after_s is not None and t_us * 1e-6 >= follow_after_s
        if following and advice is not None and advice.target_q is not None:
            q = slerp_toward(q, advice.target_q, 60.0 / RATE_HZ)
        elif not following:
            q = next(motion)
    return None, None, targets


def _tilt_deg(q) -> float:
    return math.degrees(math.acos(float(np.clip(q_to_matrix(q)[2, 2], -1.0, 1.0))))


HARD_IRON_ONLY = Calibration(TRUE_OFFSET_UT, np.eye(3), TRUTH.field_strength)  # what a heavy fit keeps new


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_heavy_yaw_turns_tilted_to_the_limit_each_way_end_only_when_the_gate_agrees(seed):
    """The issue's motion, tilts exactly at --max-tilt 20 included. Today's coach says done after
    ~58 s with 16 sections lit; the gate needs 17 of 22. Done must mean the gate's yes; a pilot
    who, after the script, follows the coach gets there."""
    need = coverage_need.yaw_and_tilt(FIELD_NED_UT, 20.0)  # CalibrationSession.coverage_need, heavy
    done_at, check, targets = coach_until_done(Coach("tilt", max_tilt_deg=20.0), HARD_IRON_ONLY,
                                               _yaw_turns(_each_way((14.0, 17.0, 20.0))), need, model="offset",
                                               follow_after_s=120.0, seed=seed)
    assert done_at is not None, "the coach never said done"
    assert check.passed, check.message
    assert all(_tilt_deg(q) <= 20.5 for q in targets)


@pytest.mark.parametrize("max_tilt_deg", [20.0, 30.0])
def test_a_pilot_following_the_tilt_coach_ends_where_the_gate_agrees(max_tilt_deg):
    need = coverage_need.yaw_and_tilt(FIELD_NED_UT, max_tilt_deg)
    done_at, check, targets = coach_until_done(Coach("tilt", max_tilt_deg=max_tilt_deg), HARD_IRON_ONLY,
                                               _yaw_turns([(0.0, 0.0)]), need, model="offset", follow_after_s=12.0)
    assert done_at is not None and check.passed, None if check is None else check.message
    assert targets and max(_tilt_deg(q) for q in targets) <= max_tilt_deg + 0.5


def _tumble(seed: int):
    rng = np.random.default_rng(seed)
    q = q_from_euler(0.0, 0.0, 0.0)
    while True:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        step = math.radians(90.0 / RATE_HZ)
        for _ in range(int(RATE_HZ * rng.uniform(2, 5))):
            q = q_mul(q, np.r_[math.cos(step / 2), math.sin(step / 2) * axis])
            yield q / np.linalg.norm(q)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_tumble_ends_where_the_gate_agrees(seed):
    need = coverage_need.full_sphere()
    done_at, check, _ = coach_until_done(Coach("full"), TRUTH, _tumble(seed), need, model="auto",
                                         follow_after_s=60.0, seed=seed)
    assert done_at is not None and check.passed, None if check is None else check.message


def _six_sides():
    """PX4's onboard motion: each side down, a full turn about the vertical there."""
    sides = ((0, 0), (180, 0), (0, -90), (0, 90), (-90, 0), (90, 0))
    while True:
        for roll, pitch in sides:
            for k in range(int(12 * RATE_HZ)):
                yaw = math.radians(30.0 * k / RATE_HZ)
                z = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
                yield q_mul(z, q_from_euler(math.radians(roll), math.radians(pitch), 0.0))


def test_px4_onboard_six_sides_the_coach_counts_what_the_gate_counts():
    """``--onboard`` on PX4: the gate judges the six sides' sections (coverage_need.six_sides);
    the session hands the coach that need, so its done is the gate's yes."""
    need = coverage_need.six_sides(FIELD_NED_UT)
    done_at, check, _ = coach_until_done(Coach("full"), TRUTH, _six_sides(), need, model="auto",
                                         follow_after_s=None, limit_s=300.0)
    assert done_at is not None and check.passed, None if check is None else check.message


def _flight(pitch_deg: float):
    """Level circles (every heading) pitched ``pitch_deg``, then banks both ways: what the
    flight coach counts; (time_s, quaternions)."""
    t = np.arange(0.0, 90.0, 0.1)
    yaw = np.radians(10.0) * t
    roll = np.where(t < 72, 0.0, np.where(t < 81, np.radians(15.0), np.radians(-15.0)))
    pitch = np.full(len(t), np.radians(pitch_deg))
    return t, [q_from_euler(r, p, y) for r, p, y in zip(roll, pitch, yaw, strict=True)]


@pytest.mark.parametrize("pitch_deg", [0.0, -25.0])
def test_the_flight_coach_is_done_only_when_the_gate_counts_the_level_circle(pitch_deg):
    """The flight coach counts the gate's own need (``coverage_need.flight``, the level circle's
    sections) besides headings and banks. The gate counts the sections of every fitted sample:
    it counted those of the thinned coverage map, where circles flown pitched 25° nose down lit
    4 of the 6 sections although every sample's direction lit all 6 (a coach done, a gate no)."""
    t, qs = _flight(pitch_deg)
    coach = FlightCoach(None)
    for time_s, q in zip(t, qs, strict=True):
        coach.observe_attitude(time_s, q, True)
    rng = np.random.default_rng(0)
    raw = distort(np.asarray(qs), rng, 0.1, TRUTH)
    need = coverage_need.flight(FIELD_NED_UT)
    # the flight gate (session.flight.judge_flight): every fitted sample's section, final calibration
    check = _check_coverage_need(need, sections_lit(CoverageMap(TRUTH).directions(raw)))
    assert coach.missing(FIELD_NED_UT) == [] and check.passed, check.message
    thinned = CoverageMap(TRUTH)
    thinned.extend(raw)
    assert need.met(thinned.mask) is (pitch_deg == 0.0)  # why the gate no longer counts the thinned set


"""Coverage and completion on generated tumbles (full, partial, one-sided).

A tumble rotates the earth field through a smooth attitude history and distorts it with a known
hard/soft iron: raw = A⁻¹ (Rᵀ f) + b + noise, so ``Calibration(b, A, |f|)`` is the truth. The
helpers here are shared by the coach tests.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_magcal import fit
from gcs_magcal.attitude import q_from_euler, q_to_matrices
from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage import SECTION_CENTRES, CoverageMap
from gcs_magcal.coach.tumble import Coach
from gcs_magcal.fit import FitError

FIELD_NED_UT = np.array([21.5, 1.5, 43.0])  # about Zurich: 48 µT, 63° down
TRUE_OFFSET_UT = np.array([12.0, -30.0, 25.0])
TRUE_MATRIX = np.array([[1.10, 0.05, 0.02], [0.05, 0.95, -0.03], [0.02, -0.03, 1.02]])
TRUTH = Calibration(TRUE_OFFSET_UT, TRUE_MATRIX, float(np.linalg.norm(FIELD_NED_UT)))


def distort(attitudes: np.ndarray, rng: np.random.Generator, noise_ut: float = 0.1, truth: Calibration = TRUTH):
    """Raw readings (N, 3) for attitudes (N, 4): the truth calibration maps them back to Rᵀ f."""
    body = np.einsum("nji,j->ni", q_to_matrices(attitudes), FIELD_NED_UT)
    return truth.uncorrect(body) + rng.normal(0.0, noise_ut, body.shape)


def slerp_toward(q: np.ndarray, target: np.ndarray, max_step_deg: float) -> np.ndarray:
    """Turn attitude q toward target by at most max_step_deg (shortest way)."""
    if np.dot(q, target) < 0:
        target = -target
    theta = math.acos(min(1.0, float(np.dot(q, target))))
    if 2 * math.degrees(theta) <= max_step_deg or theta < 1e-9:
        return target / np.linalg.norm(target)
    t = math.radians(max_step_deg) / (2 * theta)
    out = (math.sin((1 - t) * theta) * q + math.sin(t * theta) * target) / math.sin(theta)
    return out / np.linalg.norm(out)


def _waypoint(kind: str, rng: np.random.Generator) -> np.ndarray:
    if kind == "full":
        q = rng.normal(size=4)
        return q / np.linalg.norm(q)
    yaw = rng.uniform(-math.pi, math.pi)
    if kind == "partial":  # tilt ≤ 35°
        return q_from_euler(*np.radians(rng.uniform(-35, 35, 2)), yaw)
    if kind == "one_sided":  # rolled right 0..90° only, small pitch
        return q_from_euler(math.radians(rng.uniform(0, 90)), math.radians(rng.uniform(-20, 20)), yaw)
    raise ValueError(kind)


def tumble(kind: str, seconds: float = 60.0, rate_hz: float = 50.0, rate_deg_s: float = 90.0, seed: int = 0):
    """Attitudes (N, 4): turning at ``rate_deg_s`` through random waypoints of the kind
    (full: any orientation; partial: tilt ≤ 35°; one_sided: rolled right only)."""
    rng = np.random.default_rng(seed)
    q, goal, out = np.array([1.0, 0, 0, 0]), _waypoint(kind, rng), []
    for _ in range(int(seconds * rate_hz)):
        if abs(np.dot(q, goal)) > 0.9999:
            goal = _waypoint(kind, rng)
        q = slerp_toward(q, goal, rate_deg_s / rate_hz)
        out.append(q)
    return np.array(out)


def run_coverage(raw: np.ndarray, *, fit_every: int = 50, coach: Coach | None = None, attitudes=None):
    """Feed samples through a CoverageMap (re-centred on the fit) and optionally a coach."""
    cov, fr, advice = CoverageMap(), None, None
    for k, x in enumerate(raw):
        cov.add(x)
        if coach is not None:
            coach.observe_sample(k * 20_000, x, cov)
        if k % fit_every == fit_every - 1 and cov.n_kept >= 30:
            try:
                fr = fit(cov.kept_ut, field_strength=TRUTH.field_strength)
                cov.recentre(fr.calibration)
            except FitError:  # too early: not enough directions yet
                fr = None
            if coach is not None:
                advice = coach.advise(cov, fr, attitudes[k], FIELD_NED_UT, now_us=k * 20_000)
    return cov, fr, advice


def test_full_tumble_covers_the_sphere_and_completes():
    rng = np.random.default_rng(1)
    att = tumble("full")
    cov, fr, advice = run_coverage(distort(att, rng), coach=Coach(), attitudes=att)
    assert cov.fraction >= 0.9
    assert np.linalg.norm(fr.calibration.offset - TRUE_OFFSET_UT) < 0.3
    assert advice.done, advice.reasons_not_done


def test_partial_tumble_leaves_the_upside_down_half_dark_and_does_not_complete():
    rng = np.random.default_rng(2)
    att = tumble("partial")
    # An upright-only tumble cannot pin a full soft-iron matrix: keep it from the truth.
    raw = distort(att, rng)
    cov = CoverageMap()
    cov.extend(raw)
    cov.recentre(TRUTH)
    assert 0.15 < cov.fraction < 0.6
    # Body-field directions pointing up (z < −0.5) need the vehicle upside down.
    assert not cov.mask[SECTION_CENTRES[:, 2] < -0.5].any()
    assert cov.mask[SECTION_CENTRES[:, 2] > 0.8].all()
    coach = Coach()
    advice = coach.advise(cov, None, att[-1], FIELD_NED_UT)
    assert not advice.done
    assert any("more sections" in r for r in advice.reasons_not_done)


def test_one_sided_tumble_is_refused_for_balance():
    rng = np.random.default_rng(3)
    att = tumble("one_sided")
    coach = Coach()
    _cov, _fr, advice = run_coverage(distort(att, rng), coach=coach, attitudes=att)
    assert not advice.done
    assert "the left half of the sphere is thin" in advice.reasons_not_done, advice.reasons_not_done
    # And the coach asks for the other side.
    assert "left" in advice.instruction.lower() or "upside" in advice.instruction.lower()


@pytest.mark.parametrize("noise_ut, expect_done", [(0.05, True), (4.0, False)])
def test_same_coverage_done_on_a_clean_sensor_not_on_a_noisy_one(noise_ut, expect_done):
    rng = np.random.default_rng(4)
    att = tumble("full", seconds=40)
    _cov, fr, advice = run_coverage(distort(att, rng, noise_ut), coach=Coach(), attitudes=att)
    assert advice.done is expect_done, (fr.heading_error_deg, advice.reasons_not_done)
    if not expect_done:
        assert any("heading uncertainty" in r for r in advice.reasons_not_done)

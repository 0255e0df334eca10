"""``calibrate --onboard``: the coach and the maps driven by the autopilot's own progress.

ArduPilot's MAG_CAL_PROGRESS completion mask is checked bit by bit against AP_GeodesicGrid
(libraries/AP_Math/AP_GeodesicGrid.cpp: the first triangle and its four sub-triangles, the
opposite triangle 10) and CompassCalibrator::update_completion_mask (``mask[s / 8] |= 1 << (s %
8)``), then against the simulated vehicle's calibrator (its own grid, written separately). PX4's
side prompts are checked against the simulated PX4's side detection. Messages are real pymavlink
frames; the live test runs ``calibrate --onboard`` over TCP with the simulated pilot following the
screen.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.attitude import q_from_euler, q_to_matrix
from gcs_magcal.coach.coverage import NUM_SECTIONS, CoverageMap, sections_of
from gcs_magcal.coach.coverage_need import six_sides
from gcs_magcal.coach.tumble import Coach
from gcs_magcal.firmware.onboard import PX4_SIDE_EULER_DEG, OnboardLog, OnboardMonitor
from gcs_magcal.session.machine import SessionConfig, State
from gcs_magcal.session.onboard_driver import onboard_mask, px4_advice, px4_step
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.sim import SimVehicle
from gcs_magcal.sim.onboard_ardupilot import CompassCalibrator
from gcs_magcal.sim.onboard_px4 import GRAVITY_M_S2, SIDES, side_of

_PARSER = mavlink2.MAVLink(None)
G = (1 + 5 ** 0.5) / 2
#: AP_GeodesicGrid's first triangle (a, b, c), as in its constructor
TRIANGLE_0 = np.array([(-G, 1.0, 0.0), (-1.0, 0.0, -G), (-G, -1.0, 0.0)])


def frame(msg, sysid: int = 1):
    return _PARSER.decode(bytearray(msg.pack(mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1))))


def progress(compass_id: int, mask: list[int], pct: int = 40):
    return frame(mavlink2.MAVLink_mag_cal_progress_message(compass_id, 7, 2, 1, pct, mask, 0.0, 0.0, 0.0))


def feed(log: OnboardLog, monitor: OnboardMonitor, messages) -> None:
    for msg in messages:
        for event in monitor.observe(msg, from_vehicle=True, time_us=1_000_000):
            log.handle(event)


def ardupilot_mask(sections) -> list[int]:
    """CompassCalibrator::update_completion_mask: ``_completion_mask[section / 8] |= 1 << (section % 8)``."""
    mask = [0] * 10
    for s in sections:
        mask[s // 8] |= 1 << (s % 8)
    return mask


# direction → ArduPilot section: the centre of triangle 0 is its sub-triangle 0 (the middle one); near
# a vertex, sub 1 (a, ma, mc), 2 (ma, b, mb), 3 (mc, mb, c) (_subtriangle_index); triangle 10 = −triangle 0
_A, _B, _C = TRIANGLE_0
SOURCE_SECTIONS = [(_A + _B + _C, 0), (0.8 * _A + 0.1 * _B + 0.1 * _C, 1), (0.1 * _A + 0.8 * _B + 0.1 * _C, 2),
                   (0.1 * _A + 0.1 * _B + 0.8 * _C, 3), (-(_A + _B + _C), 40), (-(0.8 * _A + 0.1 * _B + 0.1 * _C), 41)]


@pytest.mark.parametrize(("direction", "section"), SOURCE_SECTIONS)
def test_mask_bits_are_ardupilots_sections(direction, section):
    assert int(sections_of(direction)[0]) == section  # our grid is AP_GeodesicGrid's
    log, monitor = OnboardLog(), OnboardMonitor("ardupilot")
    feed(log, monitor, [progress(2, ardupilot_mask([section]))])
    mask = onboard_mask(log, 2)
    assert mask is not None and np.flatnonzero(mask).tolist() == [section]
    assert onboard_mask(log, 0) is None  # another compass: nothing heard


def test_mask_of_the_simulated_calibrator_is_our_coverage_of_the_same_samples():
    """The simulated CompassCalibrator (sim/geodesic.py, its own grid) lights exactly the sections our
    coverage gives the same body-frame samples (its fit still at the start: corrected = raw)."""
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(120, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    cal = CompassCalibrator(0, lambda severity, text: None)
    cal.start(now_s=0.0, retry=False, delay_s=0.0, offsets_max=1800, tolerance_mg=16.0, field_strength_mg=480.0,
              orientation=0, external=True, auto_rot=0)
    for k, d in enumerate(directions):
        cal.new_sample(480.0 * d, (0.0, 0.0, 0.0), 0.1 * k)
    kept = cal._samples  # the samples it accepted (closer ones are refused)
    log, monitor = OnboardLog(), OnboardMonitor("ardupilot")
    feed(log, monitor, [progress(0, cal.completion_mask)])
    ours = np.zeros(NUM_SECTIONS, dtype=bool)
    ours[sections_of(kept)] = True
    assert 30 < ours.sum() < NUM_SECTIONS
    assert np.array_equal(onboard_mask(log, 0), ours)


def coach_with_samples(n: int = 200, seed: int = 1) -> tuple[Coach, CoverageMap]:
    rng = np.random.default_rng(seed)
    coach, coverage = Coach(), CoverageMap()
    for k, d in enumerate(rng.normal(size=(n, 3))):
        raw = 48.0 * d / np.linalg.norm(d)
        coverage.add(raw)
        coach.observe_sample(k * 20_000, raw, coverage)
    return coach, coverage


@pytest.mark.parametrize("missing", [5, 37, 62])
def test_coach_aims_at_the_section_the_autopilot_lacks(missing):
    coach, coverage = coach_with_samples()
    mask = np.ones(NUM_SECTIONS, dtype=bool)
    mask[missing] = False
    field = np.array([20.0, 1.0, 43.0])
    q_now = q_from_euler(0.3, -0.2, 1.0)
    advice = coach.advise_onboard(coverage, mask, None, field, progress=0.6)
    assert not advice.done and advice.progress == pytest.approx(0.6) and advice.sections_lit == 79
    assert int(sections_of(advice.target_direction)[0]) == missing
    # with the attitude: the target attitude brings the body-frame field R_tᵀ f into that section
    coach2, coverage2 = Coach(), CoverageMap()  # no samples yet: the current field comes from the attitude
    advice = coach2.advise_onboard(coverage2, mask, q_now, field, progress=0.6)
    assert int(sections_of(advice.target_direction)[0]) == missing
    body = q_to_matrix(advice.target_q).T @ field
    assert int(sections_of(body)[0]) == missing


def test_coach_is_done_when_the_autopilot_reported():
    coach, coverage = coach_with_samples()
    advice = coach.advise_onboard(coverage, np.zeros(NUM_SECTIONS, dtype=bool), None, None, progress=0.3, done=True)
    assert advice.done and advice.progress == 1.0 and advice.instruction.startswith("Done")


@pytest.mark.parametrize("side", sorted(PX4_SIDE_EULER_DEG))
def test_px4_side_attitudes_are_the_sides_px4_detects(side):
    roll, pitch = PX4_SIDE_EULER_DEG[side]
    for heading in (0.0, 1.3, -2.5):
        q = q_from_euler(math.radians(roll), math.radians(pitch), heading)
        specific_force = q_to_matrix(q).T @ np.array([0.0, 0.0, -GRAVITY_M_S2])  # what the accelerometer reads
        assert SIDES[side_of(specific_force)] == side


def text(s: str, severity: int = 6):
    return frame(mavlink2.MAVLink_statustext_message(severity, s.encode()))


def test_px4_prompts_become_plain_instructions():
    log, monitor = OnboardLog(), OnboardMonitor("px4")
    level = q_from_euler(0.05, -0.03, 0.7)
    feed(log, monitor, [text("[cal] calibration started: 2 mag"), text("[cal] pending: back front left right up down"),
                        text("[cal] hold vehicle still on a pending side")])
    advice = px4_advice(log, level)
    assert advice.instruction == "Hold it level, right side up, still (6 sides left)"  # the nearest pending side
    assert advice.remaining_deg < 10
    feed(log, monitor, [text("[cal] down orientation detected"), text("[cal] Rotate vehicle"),
                        text("[cal] down side calibration: progress <8>")])
    advice = px4_advice(log, level)
    assert advice.instruction == "Turn it slowly about the vertical, keeping it level, right side up (6 sides left)"
    assert advice.progress == pytest.approx(0.08)
    # the target turns the heading on, about the vertical: gravity stays where it is in the body
    down = np.array([0.0, 0.0, 1.0])
    assert np.allclose(q_to_matrix(advice.target_q).T @ down, q_to_matrix(level).T @ down)
    feed(log, monitor, [text("[cal] down side done, rotate to a different side"), text("[cal] progress <16>"),
                        text("[cal] pending: back front left right up"),
                        text("[cal] hold vehicle still on a pending side")])
    assert px4_step(log) == ("hold", None, ["back", "front", "left", "right", "up"])
    left_down = q_from_euler(-1.4, 0.1, 0.2)
    advice = px4_advice(log, left_down)
    assert advice.instruction == "Hold the left side down, still (5 sides left)"
    feed(log, monitor, [text("[cal] calibration done: mag")])
    assert px4_advice(log, left_down).done


def test_six_sides_need_is_what_the_six_sides_reach():
    field = np.array([21.0, 1.5, 42.0])
    need = six_sides(field)
    assert 30 <= need.n_reachable <= 50 and need.n_needed == math.ceil(0.75 * need.n_reachable)
    # a level vehicle turned about the vertical sees the field on a cone about its z axis: those sections
    yaws = np.radians(np.arange(0, 360, 5))
    level = [q_to_matrix(q_from_euler(0.0, 0.0, y)).T @ field for y in yaws]
    assert need.reachable[sections_of(level)].all()
    # the cones lie about 27° from each body axis: the directions between the axes stay out of reach
    for diagonal in ([1, 1, 1], [-1, 1, 1], [1, -1, -1]):
        assert not need.reachable[sections_of(diagonal)[0]]


#: the screen (and the pilot reading it) is refreshed every 0.1 s of wall time: at 4× that is 0.4 s
#: of vehicle time, near enough to a person's pace for the pilot to lead the autopilot's calibrator
SPEED = 4.0


@pytest.fixture()
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def follow_run(sim: SimVehicle, views=(), attach=None):
    url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
    options = LiveOptions(url=url, config=SessionConfig(onboard=True, max_collect_s=300.0), onboard=True)

    def pilot(advice):
        if advice.target_q is not None:
            sim.set_target_attitude(advice.target_q)

    with open(os.devnull, "w") as quiet:
        runner = SessionRunner(options, out=quiet, prompt=lambda q: False, advice_observers=[pilot],
                               views=list(views), choose=lambda question, choices, default: "cancel")
        if attach is not None:
            attach.runner = runner
        return runner, runner.run()


class Snapshots:
    """A view keeping what the screen was given, with the autopilot's masks at that moment."""

    def __init__(self) -> None:
        self.runner = None
        self.seen: list = []

    def start(self):
        return self

    def stop(self) -> None:
        """Nothing to close."""

    def update(self, status) -> None:
        driver = self.runner.onboard if self.runner is not None else None
        self.seen.append((status, {} if driver is None else driver.masks()))


@pytest.mark.usefixtures("_private_dirs")
def test_px4_pilot_following_the_prompts_ends_with_px4_and_our_fit_passes():
    """The pilot does what the screen says (PX4's side prompts); collection ends when PX4 says done;
    our coach and our gate both judge by the six sides' coverage (six sides light under 60
    sections: a whole-sphere coach would never be done), so when the coach says covered the
    gate agrees; our fit passes, and the default is the result nearer the truth."""
    with SimVehicle("px4", seed=2, motion="follow", speed=SPEED) as sim:
        _, result = follow_run(sim)
        truth = {c["instance"]: c["calibration"] for c in sim.truth["compasses"]}
    session, report = result.session, result.report
    ended = next(t.reason for t in session.transitions if t.new == State.FIT.value)
    assert ended.startswith("the onboard calibrator has finished (done); "), ended
    for entry in report["compasses"]:
        assert entry["onboard"]["status"] == "success"
        assert entry["accepted"], entry["reasons"]
        true_offset = np.asarray(truth[entry["instance"]]["offset_ut"])
        assert np.linalg.norm(np.subtract(entry["offset_ut"], true_offset)) < 0.3
    assert report["onboard_run"]["choice"] == "cancel"


@pytest.mark.usefixtures("_private_dirs")
def test_after_px4_gives_up_the_gate_asks_for_what_our_coach_asks_for():
    """While PX4's run lasts, the gate judges its six sides; once it failed and our coach took
    over (whole sphere), the gate judges the whole sphere, or the coach's "covered" and the gate's
    refusal could disagree (26 of the six sides' 36 sections lit by a covered sphere)."""
    from gcs_magcal import events as ev
    from gcs_magcal.firmware import get_firmware
    from gcs_magcal.session.machine import CalibrationSession

    session = CalibrationSession(get_firmware("px4"), config=SessionConfig(onboard=True),
                                 coach_factory=lambda: Coach("full"))
    assert session.coverage_need().n_reachable == six_sides(None).n_reachable < NUM_SECTIONS
    session.onboard.handle(ev.OnboardEvent(0, "started", None, "[cal] calibration started: 2 mag", {}))
    assert session.coverage_need().n_reachable < NUM_SECTIONS
    session.onboard.handle(ev.OnboardEvent(1, "failed", None, "[cal] calibration failed: mag", {}))
    assert session.coverage_need().n_reachable == NUM_SECTIONS


def test_a_failed_px4_run_hands_over_to_our_coach_and_ends_with_our_result():
    """The pilot ignores PX4's side prompts, so PX4 gives up ("This calibration requires
    rotation"). Collection does not end there: our own coach takes over, the pilot follows it,
    and the session ends when our coach is satisfied, with our fit accepted."""
    holder = Snapshots()

    def pilot(advice):
        runner = holder.runner
        if runner is not None and runner.session is not None and runner.session.onboard.state == "failed" \
                and advice.target_q is not None:
            sim.set_target_attitude(advice.target_q)

    with SimVehicle("px4", seed=5, motion="follow", speed=SPEED) as sim:
        options = LiveOptions(url=f"tcp:127.0.0.1:{sim.listen_tcp()}", onboard=True,
                              config=SessionConfig(onboard=True, max_collect_s=300.0))
        with open(os.devnull, "w") as quiet:
            holder.runner = SessionRunner(options, out=quiet, prompt=lambda q: False, advice_observers=[pilot],
                                          choose=lambda question, choices, default: "cancel")
            result = holder.runner.run()
    session, report = result.session, result.report
    assert session.onboard.state == "failed"
    ended = next(t.reason for t in session.transitions if t.new == State.FIT.value)
    assert ended == "the coach says every compass is covered", ended
    for entry in report["compasses"]:
        assert entry["onboard"]["status"] == "failed"
        assert entry["accepted"], entry["reasons"]


@pytest.mark.usefixtures("_private_dirs")
def test_ardupilot_screen_shows_the_autopilots_mask_and_the_coach_leads_it_to_the_end():
    """The maps on the screen are the autopilot's masks while its calibrator runs, the banner its
    progress; the pilot follows the screen. (How soon the autopilot finishes depends on how often
    the pilot reads the screen in vehicle time, which a loaded machine changes: the benchmark
    measures that, in-process.)"""
    view = Snapshots()
    with SimVehicle("ardupilot", seed=4, motion="follow", speed=SPEED) as sim:
        _, result = follow_run(sim, views=[view], attach=view)
    shown = [(s, masks) for s, masks in view.seen if masks]
    assert shown, "the autopilot's mask never reached the screen"
    for status, masks in shown:
        for c in status.compasses:
            if c.instance in masks:
                assert c.label.endswith("· onboard")
                assert c.mask == tuple(bool(m) for m in masks[c.instance])
    assert max(c.sections_lit for s, _ in shown for c in s.compasses) > 60
    assert any(s.advice is not None and "autopilot's calibrator" in " ".join(s.advice.reasons_not_done)
               for s, _ in shown)
    ended = next(t.reason for t in result.session.transitions if t.new == State.FIT.value)
    assert ended.startswith(("the onboard calibrator has finished (success)",
                             "the onboard calibrator did not finish within 60 s")), ended
    progress = [e["onboard"]["completion_pct"] for e in result.report["compasses"]]
    assert min(progress) > 33.3, progress  # step two reached: its first fit ran, its mask guided the coach


def test_rerun_shows_the_autopilots_mask(tmp_path):
    import rerun as rr

    from gcs_magcal.ui.rerun_view import RerunView

    path = tmp_path / "onboard.rrd"
    mask = np.zeros(NUM_SECTIONS, dtype=bool)
    mask[[0, 1, 40]] = True
    with RerunView(path, spawn=False) as view:
        view.log_onboard_mask(1.0, 2, mask)
        view.log_onboard_mask(1.5, 2, mask)  # unchanged: not logged again
    chunks = [c for c in rr.chunk.RrdReader(path).stream() if c.entity_path == "/corrected/compass2/onboard_coverage"]
    assert len(chunks) == 1

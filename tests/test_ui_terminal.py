"""The terminal view rendered to text at 80×24, and its live / plain-line modes."""

import io
import re

import numpy as np
import pytest
from rich.console import Console
from test_coverage_tumbles import FIELD_NED_UT, TRUTH, distort, tumble

from gcs_magcal import fit
from gcs_magcal.attitude import q_from_euler
from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage import CoverageMap
from gcs_magcal.coach.tumble import Coach
from gcs_magcal.fit import fit_from_current
from gcs_magcal.session.status import CompassStatus, LiveStatus, compass_status
from gcs_magcal.ui.terminal import LIT, TARGET, TerminalView, plain_line, render_text


def flat(text: str) -> str:
    """Text without escape codes, box drawing and line breaks (the banner wraps long words)."""
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)
    return " ".join(re.sub("[│╭╮╰╯─]", " ", text).split())


def snapshot(n_compasses: int = 1, seconds: float = 8.0, warn: bool = False) -> LiveStatus:
    att = tumble("full", seconds=seconds)
    compasses, advices = [], []
    for i in range(n_compasses):
        rng = np.random.default_rng(i)
        raw = distort(att, rng)
        cov, coach = CoverageMap(), Coach()
        for k, x in enumerate(raw):
            cov.add(x)
            coach.observe_sample(k * 20_000, x, cov)
        fr = fit(cov.kept_ut, field_strength=TRUTH.field_strength)
        cov.recentre(fr.calibration)
        adv = coach.advise(cov, fr, q_from_euler(0, 0, 0), FIELD_NED_UT, now_us=len(raw) * 20_000)
        c = compass_status(i, cov, fr, adv, device_id=97539 + i, rate_hz=50.0, field_ut=48.2)
        if warn:
            c = CompassStatus(**{**c.__dict__, "warnings": ("Field strength 140% of expected: " + "x" * 90,)})
        compasses.append(c)
        advices.append(adv)
    return LiveStatus("collecting", tuple(compasses), advices[0], tuple(q_from_euler(0, 0, 0)), 75.0, "ArduPilot")


@pytest.mark.parametrize("n", [1, 2, 3])
def test_render_fits_80x24_and_shows_the_instruction_and_the_map(n):
    status = snapshot(n, warn=True)
    text = render_text(status, 80, 24)
    lines = text.splitlines()
    assert len(lines) <= 24
    assert max(len(line) for line in lines) <= 80
    assert flat(status.advice.instruction) in flat(text)
    assert LIT in text and TARGET in text  # lit cells and the target marker
    assert text.count("belly") == n and text.count("top") >= n
    for c in status.compasses:
        assert f"compass {c.instance}" in text and f"{c.sections_lit}/80" in text
    assert "01:15" in text and "ArduPilot" in text
    assert "⚠" in text  # the warning shows, truncated to the width


def test_lit_cells_grow_with_coverage():
    few, many = render_text(snapshot(seconds=3.0)), render_text(snapshot(seconds=20.0))
    assert many.count(LIT) > few.count(LIT)


def test_done_is_shown_in_capitals():
    s = snapshot()
    done = LiveStatus(s.state, s.compasses, s.advice.__class__(None, "Done: hold still", 0.0, True), None, 1.0)
    assert "DONE: HOLD STILL" in render_text(done)


def test_plain_lines_on_a_pipe():
    out = io.StringIO()
    view = TerminalView(Console(file=out, force_terminal=False, width=200))
    assert not view.is_live
    status = snapshot()
    with view:
        view.update(status)
    text = out.getvalue()
    assert "c0 " in text and flat(status.advice.instruction) in flat(text)  # wrapped at 80 columns
    assert "\x1b[" not in text  # no escape codes in a pipe
    assert plain_line(status).splitlines() == [plain_line(status)]


def test_live_screen_on_a_terminal():
    out = io.StringIO()
    view = TerminalView(Console(file=out, force_terminal=True, width=80, height=24), refresh_hz=20)
    assert view.is_live
    status = snapshot()
    with view:
        view.update(status)
    assert flat(status.advice.instruction) in flat(out.getvalue())


def test_yaw_and_tilt_mode_says_what_it_keeps():
    s = snapshot()
    # the live fit says what it keeps (here a fit told to keep the whole current matrix)
    raw = distort(tumble("full", seconds=8.0), np.random.default_rng(0))
    fr = fit_from_current(raw, Calibration(np.zeros(3), np.eye(3), TRUTH.field_strength), TRUTH.field_strength,
                          model="offset")
    tilt = Coach("tilt").advise(CoverageMap(), fr, q_from_euler(0, 0, 0), FIELD_NED_UT)
    text = render_text(LiveStatus(s.state, s.compasses, tilt, s.attitude_q, 5.0, "ArduPilot", "press Enter to stop"))
    assert "yaw-and-tilt: fitting offset only, keeping soft-iron" in flat(text)
    assert "press Enter to stop" in text and len(text.splitlines()) <= 24

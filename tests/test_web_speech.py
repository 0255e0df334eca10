"""The spoken coach: the phrase made from the screen's instruction, the milestones, the pacing,
and the ground station's engine (real espeak-ng where installed)."""

import dataclasses
import io
import itertools
import shutil
import wave

import pytest
from test_web_server import snapshot

from gcs_magcal.coach.tumble import Advice
from gcs_magcal.web.document import page_state
from gcs_magcal.web.speaker import SpeakerView
from gcs_magcal.web.speech import MIN_GAP_S, STEADY_S, Announcer, spoken_phrase


@pytest.mark.parametrize(("shown", "said"), [
    ("Left side down 40°, yaw left 30°, then yaw slowly (41° to go)",
     "Left side down 40 degrees, yaw left 30 degrees, then yaw slowly"),
    ("Nose straight down (12° to go)", "Nose straight down"),
    ("Upside down, right side down 45° (approximate: no attitude stream)", "Upside down, right side down 45 degrees"),
    ("Done: hold still", "Done. Hold still"),
    ("fly a full circle (3 of 12 heading sectors not flown); bank both ways (roll past ±5°, a circle each way)",
     "Fly a full circle. Bank both ways"),
    ("Hold it like this, turning slowly", "Hold it like this, turning slowly"),
])
def test_the_spoken_phrase_is_the_instruction_without_the_counting(shown, said):
    assert spoken_phrase(shown) == said


def with_advice(status, text: str, done: bool = False, progress: float = 0.2):
    advice = Advice(None, text, 30.0, done, progress=progress)
    compasses = tuple(dataclasses.replace(c, progress=progress, done=done) for c in status.compasses)
    return dataclasses.replace(status, advice=advice, compasses=compasses)


def run(announcer: Announcer, statuses: list, dt: float = 0.1) -> list[tuple[float, str]]:
    out = []
    for k, s in enumerate(statuses):
        said = announcer.observe(s, page_state(s), k * dt)
        if said is not None:
            out.append((round(k * dt, 2), said.text))
    return out


def test_a_new_instruction_is_said_once_it_stands_and_never_faster_than_a_person_follows():
    base = snapshot()
    # 30 s of statuses at 10 Hz: the degrees to go count down, the target flips every 0.5 s for
    # the first 3 s (a coach between two near targets), then changes every second
    statuses = []
    for k in range(300):
        t = k * 0.1
        if t < 3:
            text = ("Nose down 45°" if int(t * 2) % 2 else "Nose up 45°") + f" ({90 - k % 50}° to go)"
        else:
            text = f"Roll onto the {'left' if int(t) % 2 else 'right'} side ({40 - k % 30}° to go)"
        statuses.append(with_advice(base, text))
    said = run(Announcer(), statuses)
    times = [t for t, _ in said]
    assert said and all(b - a >= MIN_GAP_S - 1e-9 for a, b in itertools.pairwise(times))
    assert all("to go" not in text and ("degrees" in text or "side" in text) for _, text in said)
    assert times[0] >= 3.0 + STEADY_S - 0.1  # nothing said while it flipped every half second
    assert len(said) <= 30 / MIN_GAP_S


def test_milestones_half_way_compass_done_and_the_end():
    base = snapshot(n_compasses=2)
    seq = [with_advice(base, "Nose down 45° (50° to go)", progress=0.2)] * 10
    half = with_advice(base, "Nose down 45° (20° to go)", progress=0.6)
    seq += [half] * 40
    one_done = dataclasses.replace(half, compasses=(dataclasses.replace(half.compasses[0], done=True, progress=1.0),
                                                    half.compasses[1]))
    seq += [one_done] * 40
    seq += [with_advice(base, "Done: hold still", done=True, progress=1.0)] * 40
    seq += [dataclasses.replace(seq[-1], state=state) for state in ("fit", "review", "upload", "verify")
            for _ in range(40)]
    seq += [dataclasses.replace(seq[-1], state="done", verified=True)] * 40
    said = [text for _, text in run(Announcer(), seq)]
    assert "Half way" in said and "Compass 0 is done" in said and "Compass 1 is done" not in said  # the last: "Done"
    assert said.index("Half way") < said.index("Compass 0 is done")
    assert "Done. Hold still" in said
    assert said[-1] == "Verified. The calibration is good"
    assert "Hold still. Verifying" in said


def test_the_ground_station_says_plainly_when_it_has_no_engine():
    out = io.StringIO()
    view = SpeakerView(out=out, engine=None)
    view.engine = None
    with view:
        view.update(with_advice(snapshot(), "Nose down 45° (50° to go)"))
    assert "no speech engine is installed" in out.getvalue() and "espeak-ng" in out.getvalue()


@pytest.mark.skipif(shutil.which("espeak-ng") is None, reason="espeak-ng is not installed (apt install espeak-ng)")
def test_espeak_ng_says_the_instruction(tmp_path):
    wav = tmp_path / "said.wav"
    out = io.StringIO()
    clock = iter(range(0, 100, 1))
    view = SpeakerView(out=out, engine=["espeak-ng", "-w", str(wav)], clock=lambda: float(next(clock)))
    with view:
        for _ in range(3):
            view.update(with_advice(snapshot(), "Nose down 45° (50° to go)"))
    assert [u.text for u in view.said] == ["Nose down 45 degrees"]
    with wave.open(str(wav)) as w:  # espeak-ng really spoke: about a second of audio
        assert w.getnframes() / w.getframerate() > 0.5

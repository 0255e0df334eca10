"""One compass label everywhere in human output: the 0-based stream index of ``--compass`` and of
the JSON report's ``instance``.

``gcs-magcal demo`` (human output) shows the coach's screen, the report ("Compass N (device D)"),
the verification ("compass N: verified") and the result table; every number after "compass"
must be one of the report's instances, and the report's header and the verification must name
the same set — so a 1-based label anywhere (compass 1..3 for instances 0..2) fails. The plan's
own texts (ArduPilot's device-id save, PX4's notes) and the verifier's verdict are checked
directly as well.
"""

import json
import re
from pathlib import Path

import numpy as np

from gcs_magcal.cli import main
from gcs_magcal.replay import replay
from gcs_magcal.upload.verify import judge_field

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
LABEL = re.compile(r"\b[Cc]ompass (\d+)\b")


def test_demo_uses_one_compass_numbering(capsys):
    assert main(["demo", "--speed", "4"]) == 0
    out = capsys.readouterr().out
    report = json.loads((Path(re.search(r"session saved in\s+(\S+)", out).group(1)) / "report.json").read_text())
    instances = {c["instance"] for c in report["compasses"]}
    assert instances == {0, 1, 2}
    headers = {int(n): int(d) for n, d in re.findall(r"^Compass (\d+) \(device (\d+)\): ", out, re.MULTILINE)}
    assert headers == {c["instance"]: c["device_id"] for c in report["compasses"]}
    verified = {int(n) for n in re.findall(r"^compass (\d+): verified", out, re.MULTILINE)}
    assert verified == instances
    table = {int(n) for n in re.findall(r"^(\d+) +[+-]\d", out, re.MULTILINE)}  # result beside the truth
    assert table == instances
    assert {int(n) for n in LABEL.findall(out)} == instances


def test_plan_and_verify_texts_use_the_stream_index():
    session, _ = replay(RECORDINGS / "ardupilot_3compass_tumble.tlog")
    saves = [step.description for step in session.plan.commands]
    assert [int(n) for text in saves for n in LABEL.findall(text)] == [0, 1, 2]
    session, _ = replay(RECORDINGS / "px4_2compass_tumble.tlog")
    for note in session.plan.notes:
        assert {int(n) for n in LABEL.findall(note)} <= {0, 1}, note
    rng = np.random.default_rng(1)
    steady = 48.0 * np.array([0.6, 0.0, 0.8]) + rng.normal(0, 0.05, (50, 3))
    assert judge_field(2, steady, 48.0).message.startswith("compass 2: verified")
    assert judge_field(0, steady * 1.5, 48.0).message.startswith("compass 0: NOT verified")
    assert judge_field(1, steady[:3], 48.0).message.startswith("compass 1: only 3 readings")

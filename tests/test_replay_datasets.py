"""Every file in ``recordings/`` replays to a report or one clear refusal, never a traceback.

The copies of the real recordings (``../shared/datasets``: the SITL tumbles and PX4 session, a
slice of a public CSV) and our own simulated ones: tlogs and DataFlash logs go through
``gcs-magcal replay FILE --json``, CSVs through ``gcs-magcal fit FILE --json``, as a user would
run them. A report is one JSON document on stdout and nothing else; a refusal is one
``error: …`` message (with at most one ``try: …``) and a documented exit code. The benchmark
``benchmarks/sitl_accuracy.py`` does the same over the whole of ``../shared/datasets``.
"""

from __future__ import annotations

import pytest
from fuzz_support import ROOT, recording_sources, run_argv

SOURCES = recording_sources(ROOT / "recordings", "recordings")


def test_recordings_of_every_kind_are_here():
    assert {".tlog", ".bin", ".csv"} <= {src.path.suffix for src in SOURCES}


@pytest.mark.parametrize("src", SOURCES, ids=[src.path.name for src in SOURCES])
def test_recording_replays_to_a_report_or_a_clear_refusal(src):
    outcome = run_argv(src.argv(src.path), src.name, timeout_s=120.0)
    assert outcome.verdict in ("report", "error"), (
        f"{outcome.verdict}: {outcome.detail} {outcome.where}\n{outcome.traceback or outcome.output}")
    if outcome.verdict == "report":
        assert outcome.report.get("compasses") or outcome.report.get("offset_ut")  # replay / fit reports

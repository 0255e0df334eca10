"""Damaged copies of every recording in ``recordings/`` replay to a report or one clear error.

A fixed-seed subset of the fuzz benchmark (``benchmarks/fuzz_replay.py``, 10 000 cases over
these files and ``../shared/datasets``). To stay fast, each case damages a 16 KB window of a
recording: the start (headers, parameter download, the first samples) or the middle (no FMT, no
parameters, a cut frame), so the readers' recovery is exercised, not the fit's speed. A case is
run in-process through ``gcs_magcal.cli.main``; a case still running after 20 s is a hang
(SIGALRM; pytest-timeout catches one stuck in C code). A failure names its reproducer,
``python benchmarks/fuzz_replay.py --case SOURCE:MUTATION:SEED``.
"""

from __future__ import annotations

import pytest
from fuzz_support import ROOT, cases, recording_sources, reproducer, run_argv, run_case, source

WINDOW_BYTES = 16_384
N_CASES = 220
SEED = 10


def _windowed_sources():
    out = []
    for src in recording_sources(ROOT / "recordings", "recordings"):
        size = src.path.stat().st_size
        out.append(source(f"{src.name}@0+{WINDOW_BYTES}"))
        if size > 2 * WINDOW_BYTES:
            out.append(source(f"{src.name}@{size // 2}+{WINDOW_BYTES}"))
    return out


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("fuzz")
    return [run_case(case, workdir, timeout_s=20.0) for case in cases(_windowed_sources(), N_CASES, seed=SEED)]


def _listing(bad) -> str:
    return "\n".join(f"{o.verdict}: {reproducer(o.case)}\n    {o.detail} {o.where}" for o in bad[:20])


def test_every_kind_of_recording_is_damaged():
    kinds = {src.path.suffix for src in _windowed_sources()}
    assert {".tlog", ".bin"} <= kinds  # the readers of both formats are under test


@pytest.mark.timeout(600)
def test_no_damaged_recording_crashes_or_hangs(outcomes):
    bad = [o for o in outcomes if o.verdict in ("crash", "hang")]
    if bad:
        pytest.fail(f"{len(bad)} of {len(outcomes)} cases crashed or hung:\n{_listing(bad)}", pytrace=False)


def test_every_damaged_recording_ends_in_a_report_or_one_clear_error(outcomes):
    bad = [o for o in outcomes if o.verdict not in ("report", "error")]
    if bad:
        pytest.fail(f"{len(bad)} of {len(outcomes)} cases ended otherwise:\n{_listing(bad)}", pytrace=False)
    assert {o.verdict for o in outcomes} == {"report", "error"}  # both ends are reached


#: cases the benchmark once crashed on, kept as they were found
FOUND_BY_THE_BENCHMARK = (
    "recordings/ardupilot_dataflash_3_6.bin:bitflip:1000315",  # an ATT row's TimeUS bit-flipped past int64
    "recordings/ardupilot_dataflash_damaged.bin:values:1000305",  # a TimeUS of 2**64 - 1 written in
)


@pytest.mark.parametrize("case", FOUND_BY_THE_BENCHMARK)
def test_cases_the_benchmark_found(case, tmp_path):
    outcome = run_case(case, tmp_path, timeout_s=20.0)
    assert outcome.verdict in ("report", "error"), f"{reproducer(case)}\n    {outcome.detail} {outcome.where}"


@pytest.mark.parametrize(("rows", "said"), [
    ("1,2,3\n4,5\n", "data row 2 has 2 column(s)"),
    ("1,2,3\n4,5,\x01\x02" + "junk" * 20 + "\n", "data row 2, column 2: '\\x01\\x02junkjunk"),
])
def test_a_damaged_csv_row_is_named_not_a_python_message(tmp_path, rows, said):
    """The fuzz benchmark's most frequent CSV refusal said "list index out of range" or quoted a
    whole cell of junk; the error names the row and the column instead."""
    path = tmp_path / "cut.csv"
    path.write_text("x,y,z\n" + rows, encoding="utf-8")
    outcome = run_argv(["fit", str(path), "--json"], "csv", timeout_s=20.0)
    assert outcome.verdict == "error" and said in outcome.detail, outcome.detail
    assert "index out of range" not in outcome.detail and len(outcome.detail) < 200

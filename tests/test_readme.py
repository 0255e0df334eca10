"""The README's quick start is what CI runs: keep the two in step."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _quick_start_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- quick-start -->", 2)[1]
    return [line.strip() for line in block.splitlines() if line.strip().startswith("python3 -m venv")]


def test_quick_start_has_exactly_two_commands():
    commands = _quick_start_commands()
    assert len(commands) == 2
    assert commands[0].endswith("gcs-magcal demo")
    assert commands[1].endswith("pytest")


def test_ci_runs_the_readme_test_command_verbatim():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert _quick_start_commands()[1] in ci


def test_readme_stays_short_and_points_to_every_docs_page():
    # the README is the short path a pilot follows; reference material lives in docs/ (issue 14)
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 220
    unlinked = [p.name for p in sorted((ROOT / "docs").glob("*.md")) if f"(docs/{p.name})" not in text]
    assert not unlinked, f"README.md does not link to {unlinked}"

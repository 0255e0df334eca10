"""Every shell and Python example in README.md and docs/ runs, so the docs cannot rot.

The rules (docs/development.md, "Docs whose examples run"): fenced blocks tagged ``bash``,
``sh``, ``shell`` or ``console`` run as one ``bash -e`` script (for ``console``, only the
``$ `` lines), ``python`` blocks with the venv's Python; ``text``, ``json`` and untagged blocks
are shown, not run. An HTML comment on the line before a block changes that:
``<!-- needs: REASON -->`` skips it with that reason (``hardware``, ``slow`` …),
``<!-- expect-exit: N -->`` expects exit code N. The quick-start block is what ``.ci/run``
runs, so it is not run again here.

Each block runs in a scratch folder (with ``recordings/`` linked in) with the venv first on
the ``PATH``, its own ``HOME``, sessions and backup folders, and the loopback ports 5760 and
14550 replaced by free ones; background jobs die with the block. Everything talks to the
simulated vehicle on 127.0.0.1 or to the files in ``recordings/``.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL = {"bash", "sh", "shell", "console"}
RUN = SHELL | {"python"}
TIMEOUT_S = 120.0  # one block, wall time, on a loaded 2-core machine (a demo takes ~12 s idle)
_FENCE = re.compile(r"^```([\w-]*)\s*$")
_MARKER = re.compile(r"^<!--\s*([\w-]+)\s*:?\s*(.*?)\s*-->$")
_PORTS = ("5760", "14550")


@dataclass(frozen=True)
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    lang: str
    body: str
    markers: dict[str, str]

    @property
    def id(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"

    def script(self) -> str:
        if self.lang != "console":
            return self.body
        return "\n".join(line[2:] for line in self.body.splitlines() if line.startswith("$ "))


def blocks(page: Path) -> list[Block]:
    """The fenced code blocks of a Markdown page, with the markers on the lines just above."""
    lines = page.read_text(encoding="utf-8").splitlines()
    found = []
    i = 0
    while i < len(lines):
        fence = _FENCE.match(lines[i])
        if fence is None:
            i += 1
            continue
        start, lang = i, fence.group(1).lower()
        end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), len(lines))
        markers: dict[str, str] = {}
        j = start - 1
        while j >= 0 and (m := _MARKER.match(lines[j].strip())):
            markers[m.group(1)] = m.group(2)
            j -= 1
        found.append(Block(page, start + 1, lang, "\n".join(lines[start + 1:end]) + "\n", markers))
        i = end + 1
    return found


ALL = [b for page in PAGES for b in blocks(page)]
RUNNABLE = [b for b in ALL if b.lang in RUN]


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_docs_have_examples_and_the_markers_are_known():
    assert len(PAGES) > 5 and len(RUNNABLE) > 10
    for block in ALL:
        unknown = set(block.markers) - {"needs", "expect-exit", "quick-start"}
        assert not unknown, f"{block.id}: unknown marker {unknown} (see docs/development.md)"
        if "expect-exit" in block.markers:
            assert block.markers["expect-exit"].isdigit(), block.id
        if block.markers.get("needs", "x") == "":
            pytest.fail(f"{block.id}: say what the block needs, e.g. <!-- needs: hardware -->")
    quick = [b for b in ALL if "quick-start" in b.markers]
    assert len(quick) == 1 and quick[0].page.name == "README.md"


@pytest.mark.parametrize("block", RUNNABLE, ids=[b.id for b in RUNNABLE])
def test_example_runs(block: Block, tmp_path: Path):
    if "quick-start" in block.markers:
        pytest.skip("the quick start is what .ci/run runs")
    if "needs" in block.markers:
        pytest.skip(f"needs {block.markers['needs']}")
    scratch = tmp_path / "work"
    scratch.mkdir()
    (scratch / "recordings").symlink_to(ROOT / "recordings")
    text = block.script()
    for port in _PORTS:
        kind = socket.SOCK_DGRAM if port == "14550" else socket.SOCK_STREAM
        text = re.sub(rf"\b{port}\b", str(_free_port(kind)), text)
    venv_bin = Path(sys.executable).parent
    env = {**os.environ, "PATH": f"{venv_bin}{os.pathsep}{os.environ.get('PATH', '')}",
           "HOME": str(tmp_path / "home"), "GCS_MAGCAL_SESSIONS_DIR": str(tmp_path / "sessions"),
           "GCS_MAGCAL_BACKUP_DIR": str(tmp_path / "backups"), "CI": "1", "COLUMNS": "80"}
    if block.lang == "python":
        (scratch / "example.py").write_text(text)
        argv = [sys.executable, "example.py"]
    else:
        (scratch / "example.sh").write_text(text)
        argv = ["bash", "-e", "-o", "pipefail", "example.sh"]
    proc = subprocess.Popen(argv, cwd=scratch, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"{block.id} did not finish within {TIMEOUT_S:g} s:\n{out[-3000:]}")
    finally:
        with contextlib.suppress(ProcessLookupError):  # background jobs (`sim … &`) end with the block
            os.killpg(proc.pid, signal.SIGKILL)
    expected = int(block.markers.get("expect-exit", "0"))
    assert proc.returncode == expected, f"{block.id} exited {proc.returncode}, expected {expected}:\n{out[-3000:]}"
    assert "Traceback" not in out, f"{block.id}:\n{out[-3000:]}"


def test_every_page_starts_with_its_question_and_every_link_resolves():
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        if page.parent.name == "docs":
            opening = [line.strip() for line in text.splitlines()[:8] if line.strip()]
            assert any(line.rstrip("*").endswith("?") for line in opening), f"{page.name}: no question at the top"
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            if "://" not in target:
                assert (page.parent / target).exists(), f"{page.relative_to(ROOT)}: broken link {target}"

"""The live terminal screen (rich), sized for an 80×24 SSH session.

Per compass: the coverage sphere as two hemispheres seen from above the vehicle (nose up the
screen, right side to the right; the "belly" half holds field directions with body z > 0, the
"top" half z < 0): cells of the display grid with samples solid (█), the rest of a lit geodesic
section shaded (▒), empty ones dotted, the coach's target marked ◆; a
progress bar; samples, sample rate, residual and heading uncertainty. Above them the instruction
in a large bold banner; below, the warnings.

:class:`TerminalView` draws only the latest snapshot, on its own thread (at most 4 Hz, and only
when a new one came), so it never falls behind the stream; on a non-terminal (a pipe, CI) it prints one plain progress
line a second instead, with the coach's instruction under it when that changes (80 columns).
:func:`render_text` renders a snapshot to plain text at a given size (tests, docs/coach.md's
capture).
"""

from __future__ import annotations

import io
import math
import threading
import time
from functools import lru_cache
from typing import IO

import numpy as np
from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.panel import Panel
from rich.text import Text

from gcs_magcal.coach.coverage import display_cells_of
from gcs_magcal.report import wrap
from gcs_magcal.session.status import CompassStatus, LiveStatus

LIT, SECTION, EMPTY, TARGET = "█", "▒", "·", "◆"


@lru_cache(maxsize=16)
def _hemisphere_cells(rows: int, cols: int, sign: int) -> tuple[tuple[int, ...], ...]:
    """Display cell under each character of a hemisphere disc (−1 outside the disc).

    Orthographic view along body z: screen up = body +x (nose), right = body +y; z = sign·√(1−x²−y²).
    """
    out = []
    for r in range(rows):
        x = 1 - 2 * (r + 0.5) / rows
        row = []
        for c in range(cols):
            y = 2 * (c + 0.5) / cols - 1
            rr = x * x + y * y
            if rr > 1:
                row.append(-1)
                continue
            row.append(int(display_cells_of([x, y, sign * math.sqrt(1 - rr)])[0]))
        out.append(tuple(row))
    return tuple(out)


def _target_pos(target: tuple[float, float, float] | None, rows: int, cols: int, sign: int) -> tuple[int, int] | None:
    if target is None or np.sign(target[2] or 1) != sign:
        return None
    x, y = target[0], target[1]
    return (min(rows - 1, int((1 - x) / 2 * rows)), min(cols - 1, int((y + 1) / 2 * cols)))


_STYLES = {TARGET: "bold yellow", " ": "", LIT: "green", SECTION: "green", EMPTY: "dim", "\n": ""}


def _hemisphere(c: CompassStatus, rows: int, cols: int, sign: int) -> Text:
    cells = _hemisphere_cells(rows, cols, sign)
    mark = _target_pos(c.target_direction, rows, cols, sign)
    chars = []
    for r, row in enumerate(cells):
        for col, cell in enumerate(row):
            if mark == (r, col):
                chars.append(TARGET)
            elif cell < 0:
                chars.append(" ")
            elif c.display_mask[cell]:
                chars.append(LIT)
            elif c.mask[cell // 4]:
                chars.append(SECTION)
            else:
                chars.append(EMPTY)
        if r < rows - 1:
            chars.append("\n")
    # one span per run of a style, not per character: rich renders spans, and a screen of three
    # compasses has ~1300 characters of maps redrawn several times a second
    t = Text()
    run, style = "", None
    for ch in chars:
        if _STYLES[ch] != style and run:
            t.append(run, style=style or None)
            run = ""
        style = _STYLES[ch]
        run += ch
    if run:
        t.append(run, style=style or None)
    return t


def _bar(fraction: float, width: int) -> Text:
    n = max(0, min(width, round(fraction * width)))
    t = Text("━" * n, style="green")
    t.append("━" * (width - n), style="dim")
    return t


def _fmt(v: float | None, fmt: str, unit: str) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:{fmt}}{unit}"


def _fixed(t: Text, width: int) -> Text:
    """``t`` cropped or padded to exactly ``width`` cells (one line of a compass column)."""
    t.truncate(width, overflow="crop", pad=True)
    return t


def _compass_lines(c: CompassStatus, width: int, rows: int) -> list[Text]:
    """One compass's column as lines of exactly ``width`` cells: title, the two hemispheres side
    by side, their labels, the progress bar and two lines of figures. Lines, not nested tables:
    the screen is redrawn several times a second, and rich lays out a table cell by cell."""
    cols = max(7, min(2 * rows + 1, (width - 1) // 2))
    belly = _hemisphere(c, rows, cols, +1).split("\n")
    top = _hemisphere(c, rows, cols, -1).split("\n")
    title = (c.label or f"compass {c.instance}") + (f"  id {c.device_id}" if c.device_id else "")
    lines = [Text(title, style="bold")]
    lines += [Text.assemble(b, " ", t) for b, t in zip(belly, top, strict=True)]
    lines.append(Text("belly".center(cols) + " " + "top".center(cols), style="dim"))
    done = "  done" if c.done else ""
    bar = _bar(c.progress, max(4, width - 6))
    bar.append(f" {c.progress * 100:3.0f}%" + done, style="bold green" if c.done else "")
    lines.append(bar)
    if c.silent:
        lines.append(Text("sends no readings: left out", style="bold yellow"))
    else:
        lines.append(Text(f"{c.sections_lit}/80 sect {c.kept} kept {c.rate_hz:.0f} Hz"))
    lines.append(Text(f"res {_fmt(c.residual_ut, '.2f', ' µT')}  hdg ±{_fmt(c.heading_error_deg, '.2f', '°')}"
                      f"  |B| {_fmt(c.field_ut, '.1f', '')}"))
    return [_fixed(line, width) for line in lines]


def _banner(status: LiveStatus, width: int) -> RenderableType:
    adv = status.advice  # the words are LiveStatus.instruction: the web page shows the same
    if adv is None:
        text = Text(status.instruction, style="bold", justify="center")
        return Panel(text, style="bold white on blue", width=width)
    style = "bold black on green" if adv.done else "bold white on blue"
    text = Text(status.instruction.upper() if adv.done else status.instruction, justify="center", style="bold")
    return Panel(text, style=style, width=width)


def build_screen(status: LiveStatus, width: int = 80, height: int = 24) -> RenderableType:
    """The screen for one snapshot, laid out for ``width`` × ``height``."""
    n = max(1, len(status.compasses))
    col_w = max(20, (width - (n - 1)) // n)
    # Vertical budget: header 1, banner 3, compass block (rows + 5), warnings, footer 1.
    rows = max(3, min(9, height - 4 - 5 - 4))
    if n > 2:
        rows = min(rows, (col_w - 1) // 4 | 1)
    header = Text(no_wrap=True, overflow="ellipsis")
    header.append("gcs-magcal", style="bold")
    if status.autopilot:
        header.append(f"  {status.autopilot}")
    header.append(f"  {status.state}", style="bold cyan")
    m, s = divmod(int(status.elapsed_s), 60)
    header.append(f"  {m:02d}:{s:02d}")
    if status.attitude_q is not None:
        from gcs_magcal.coach.tumble import describe_attitude

        header.append(f"  now: {describe_attitude(status.attitude_q)}", style="dim")
    banner_lines = 2 + (math.ceil(len(status.advice.instruction) / (width - 4)) if status.advice else 1)
    parts: list[RenderableType] = [header, _banner(status, width)]
    if status.compasses:
        columns = [_compass_lines(c, col_w - 1, rows) for c in status.compasses]
        parts += [Text(" ", no_wrap=True, overflow="crop").join(line) for line in zip(*columns, strict=True)]
    used = 1 + banner_lines + (rows + 5 if status.compasses else 0)
    warns: list[str] = []
    for c in status.compasses:
        warns += [f"compass {c.instance}: {w}" for w in c.warnings]
    if status.advice is not None:
        warns += [w for w in status.advice.warnings if not any(w in x for x in warns)]
    notes: list[str] = []
    adv = status.advice
    if adv is not None and adv.kept_parameters:
        notes.append(f"yaw-and-tilt: fitting {adv.fit_model} only, keeping {', '.join(adv.kept_parameters)}")
    if status.message and adv is not None:
        notes.append(status.message)
    room = max(0, height - used - len(notes))
    for w in warns[:room]:
        parts.append(Text(f"⚠ {w}", style="bold yellow", no_wrap=True, overflow="ellipsis"))
    for note in notes[: max(0, height - used - min(room, len(warns)))]:
        parts.append(Text(note, style="dim", no_wrap=True, overflow="ellipsis"))
    return Group(*parts)


def render_text(status: LiveStatus, width: int = 80, height: int = 24) -> str:
    """The screen as plain text, at most ``height`` lines of at most ``width`` cells."""
    console = Console(
        file=io.StringIO(), width=width, height=height, color_system=None, force_terminal=False, legacy_windows=False
    )
    console.print(build_screen(status, width, height))
    lines = [ln.rstrip() for ln in console.file.getvalue().splitlines()]
    return "\n".join(lines[:height])


def plain_line(status: LiveStatus) -> str:
    """One line of progress for a non-terminal (≤ 80 columns for up to four compasses):
    elapsed time, state, and per compass its progress and predicted heading uncertainty."""
    m, s = divmod(int(status.elapsed_s), 60)
    bits = [f"[{m:02d}:{s:02d}] {status.state}"]
    for c in status.compasses:
        if c.silent:
            bits.append(f"c{c.instance} silent")
            continue
        progress = "done" if c.done else f"{c.progress * 100:.0f}%"
        bits.append(f"c{c.instance} {progress} ±{_fmt(c.heading_error_deg, '.2f', '°')}")
    return "  ".join(bits)


def plain_advice(status: LiveStatus) -> list[str]:
    """The coach's instruction and warnings for a non-terminal, one indented line each."""
    lines: list[str] = []
    for c in status.compasses:
        if c.silent:
            lines.append(f"  compass {c.instance} sends no readings: left out")
    if status.advice is not None:
        lines.append(f"  → {status.advice.instruction}")
        lines += [f"  warning: {w}" for w in status.advice.warnings]
    return [short for line in lines for short in wrap(line.strip(), "  ", "    ")]


class TerminalView:
    """Live screen on a terminal, plain lines (≤ 1 a second) otherwise. Use as a context manager.

    ``update(status)`` only stores the snapshot; a drawing thread redraws at most ``refresh_hz``
    times a second, and only when a new snapshot came since the last drawing (a redraw costs
    a few ms of CPU: at the stream's pace it would cost more than the session itself).
    """

    def __init__(self, console: Console | None = None, *, refresh_hz: float = 4.0, file: IO[str] | None = None):
        self.console = console or Console(file=file)
        self.refresh_hz = refresh_hz
        self._status: LiveStatus | None = None
        self._drawn: LiveStatus | None = None  # the snapshot on the screen
        self._lock = threading.Lock()
        self._live: Live | None = None
        self._stop = threading.Event()
        self._drawer: threading.Thread | None = None
        self._last_line = -math.inf
        self._printed: tuple[str, list[str]] = ("", [])  # the last plain line and advice printed

    @property
    def is_live(self) -> bool:
        return self.console.is_terminal

    def _renderable(self) -> RenderableType:
        with self._lock:
            status = self._drawn = self._status
        if status is None:
            return Text("waiting for the vehicle…")
        w, h = self.console.size
        return build_screen(status, w, h)

    def start(self) -> TerminalView:
        if self.is_live and self._live is None:
            self._live = Live(
                get_renderable=self._renderable,
                console=self.console,
                auto_refresh=False,
                screen=False,
                transient=False,
                redirect_stdout=False,
                redirect_stderr=False,
            )
            self._live.start(refresh=True)
            self._stop.clear()
            self._drawer = threading.Thread(target=self._draw_loop, name="terminal-view", daemon=True)
            self._drawer.start()
        return self

    def _draw_loop(self) -> None:
        live = self._live
        while live is not None and not self._stop.wait(1.0 / self.refresh_hz):
            with self._lock:
                fresh = self._status is not self._drawn
            if fresh:
                live.refresh()

    def update(self, status: LiveStatus) -> None:
        with self._lock:
            self._status = status
        if not self.is_live:
            now = time.monotonic()
            if now - self._last_line >= 1.0:
                self._last_line = now
                self._print_plain(status)

    def _print_plain(self, status: LiveStatus) -> None:
        """The progress line, then the instruction and warnings when they changed (a pipe gets
        each once, not every second); nothing when it would repeat the line before."""
        line, advice = plain_line(status), plain_advice(status)
        last_line, last_advice = self._printed
        lines = [a for a in advice if a not in last_advice]
        if line.partition("] ")[2] != last_line.partition("] ")[2]:  # more than the clock moved
            lines.insert(0, line)
            last_line = line
        self._printed = (last_line, advice)
        for text in lines:
            self.console.print(text, markup=False, highlight=False, soft_wrap=True)

    def stop(self) -> None:
        if self._live is not None:
            self._stop.set()
            if self._drawer is not None:
                self._drawer.join(timeout=2.0)
                self._drawer = None
            self._live.stop()  # draws the last snapshot
            self._live = None
        elif self._status is not None and not self.is_live:
            self._print_plain(self._status)

    def __enter__(self) -> TerminalView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

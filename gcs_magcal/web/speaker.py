"""``--speak``: the coach said aloud on the ground station, by a local speech engine.

The engine is a program run once per utterance (``espeak-ng``, else ``espeak``, ``spd-say``
or macOS's ``say``, whichever is on the PATH first), with the words as its last argument. It
says what the :class:`~gcs_magcal.web.speech.Announcer` decides — the same words, at the same
pace, as the browser. A newer utterance cuts off one still being said. Without an engine the
view says so once, plainly, and the session goes on silent.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import IO

from gcs_magcal.report import wrap
from gcs_magcal.session.status import LiveStatus
from gcs_magcal.web.document import page_state
from gcs_magcal.web.speech import Announcer, Utterance

#: the engines tried, in order: the program and its options (the words follow)
ENGINES: tuple[tuple[str, ...], ...] = (("espeak-ng", "-s", "150"), ("espeak", "-s", "150"), ("spd-say", "-w"),
                                         ("say",))


def find_engine() -> list[str] | None:
    """The first installed engine's command line (without the words), or None."""
    for engine in ENGINES:
        path = shutil.which(engine[0])
        if path is not None:
            return [path, *engine[1:]]
    return None


class SpeakerView:
    """A view that speaks (the terminal view's interface). ``engine``: the command line to run
    with the words appended; None finds one (:func:`find_engine`)."""

    def __init__(self, *, out: IO[str] | None = None, engine: Sequence[str] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.out = out or sys.stdout
        self.engine = list(engine) if engine is not None else find_engine()
        self.clock = clock
        self._announcer = Announcer()
        self._process: subprocess.Popen[bytes] | None = None
        self.said: list[Utterance] = []

    def start(self) -> SpeakerView:
        if self.engine is None:
            lines = wrap("--speak: no speech engine is installed, so nothing will be said here (install "
                         "espeak-ng: sudo apt install espeak-ng); the web page can still speak", "", "  ")
        else:
            lines = [f"--speak: saying the instructions with {self.engine[0].rsplit('/', 1)[-1]}"]
        print("\n".join(lines), file=self.out, flush=True)
        return self

    def update(self, status: LiveStatus) -> None:
        said = self._announcer.observe(status, page_state(status), self.clock())
        if said is None:
            return
        self.said.append(said)
        if self.engine is None:
            return
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()  # the newer words matter more
        try:
            self._process = subprocess.Popen([*self.engine, said.text], stdin=subprocess.DEVNULL,
                                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except OSError as err:
            print(f"--speak: {self.engine[0]} did not start ({err}); going on silent", file=self.out, flush=True)
            self.engine = None

    def stop(self) -> None:
        process, self._process = self._process, None
        if process is not None:
            try:
                process.wait(timeout=5.0)  # let the last words ("verified") be said
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()

    def __enter__(self) -> SpeakerView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

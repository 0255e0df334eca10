"""What the coach says aloud: the phrase made from the instruction the screen shows, and the
milestones ("half way", "compass 2 is done", "hold still"), paced so a person can follow.

One function makes every spoken phrase (:func:`spoken_phrase`): the terminal's and the page's
instruction text (``LiveStatus.instruction``, the coach's ``Advice``) with what a listener does
not need taken out — the "(41° to go)" count, which changes every tenth of a second, and the
"(approximate: …)" notes — and the degree sign said as a word. The browser (Web Speech API) and
the ground station's ``--speak`` engine both say what :class:`Announcer` hands them, so the two
never disagree with the screen or with each other.

Pacing (:class:`Announcer`): a new instruction is said once it has stood for
:data:`STEADY_S` (the coach may flip between two near targets), and nothing is said sooner than
:data:`MIN_GAP_S` after the last utterance; milestones wait their turn the same way, and a
state change (fitting, writing) is said as soon as the gap allows — the end of the session
(verified, refused) at once, since nothing comes after it. Pure: statuses
and a clock in, utterances out.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from gcs_magcal.session.status import LiveStatus

#: seconds between two utterances at least (a phrase takes 1–2 s to say; then room to act)
MIN_GAP_S = 3.0
#: a changed instruction is said once it has stood this long
STEADY_S = 0.8

_PARENS = re.compile(r"\s*\([^)]*\)")
_DEGREES = re.compile(r"(\d+)\s*°")

#: what each page state says once, when the session reaches it
STATE_PHRASES = {
    "fitting": "Fitting. Hold still",
    "review": "Done. Check the result at the ground station",
    "writing": "Writing the calibration",
    "verifying": "Hold still: verifying",
    "verified": "Verified. The calibration is good",
    "refused": "Refused. See the ground station",
    "done": "Finished. Nothing was written",
}
#: the states that end a session: said at once, whatever was said just before (nothing follows)
FINAL_STATES = frozenset({"verified", "refused", "done"})
_FINAL_PHRASES = frozenset(STATE_PHRASES[s] for s in FINAL_STATES)


def spoken_phrase(text: str) -> str:
    """The words to say for an instruction or milestone text, as short as the screen's.

    >>> spoken_phrase("Left side down 40°, yaw left 30°, then yaw slowly (41° to go)")
    'Left side down 40 degrees, yaw left 30 degrees, then yaw slowly'
    """
    words = _PARENS.sub("", text)
    words = _DEGREES.sub(lambda m: f"{m.group(1)} degrees", words)
    words = words.replace("±", "plus or minus ").replace("°", " degrees")
    words = re.sub(r"\s*;\s*", ". ", words)
    words = re.sub(r"\s*:\s*", ". ", words)
    words = re.sub(r"\s+", " ", words).strip(" .,")
    return ". ".join(part[:1].upper() + part[1:] for part in words.split(". "))


@dataclass(frozen=True)
class Utterance:
    """One thing said: ``id`` increases by one per utterance; ``at_s`` on the announcer's clock."""

    id: int
    text: str
    kind: str  # "instruction" | "milestone" | "state"
    at_s: float


class Announcer:
    """Decides what to say from the stream of statuses (see the module docstring).

    ``observe(status, state_word, now_s)`` per status, in order; it returns the utterance to
    say now, if any (also kept as :attr:`last`).
    """

    def __init__(self, *, min_gap_s: float = MIN_GAP_S, steady_s: float = STEADY_S) -> None:
        self.min_gap_s, self.steady_s = min_gap_s, steady_s
        self.last: Utterance | None = None
        self._said_phrase = ""  # the last instruction phrase said
        self._candidate: tuple[str, float] = ("", 0.0)  # the instruction phrase now shown, since when
        self._pending: list[tuple[str, str]] = []  # milestones and states waiting for the gap
        self._done: set[int] = set()
        self._half = False
        self._state = ""

    def _milestones(self, status: LiveStatus, state_word: str) -> list[tuple[str, str]]:
        out = []
        if state_word != self._state:
            self._state = state_word
            if state_word in STATE_PHRASES:
                out.append(("state", STATE_PHRASES[state_word]))
        live = [c for c in status.compasses if not c.silent]
        if state_word == "collecting" and live:
            if not self._half and sum(c.progress for c in live) / len(live) >= 0.5:
                self._half = True
                out.append(("milestone", "Half way"))
            for c in live:
                if c.done and c.instance not in self._done:
                    self._done.add(c.instance)
                    if len(live) > 1 and len(self._done) < len(live):
                        out.append(("milestone", f"Compass {c.instance} is done"))
        return out

    def observe(self, status: LiveStatus, state_word: str, now_s: float) -> Utterance | None:
        for kind, text in self._milestones(status, state_word):
            self._pending = [p for p in self._pending if p[0] != kind or kind == "milestone"]
            self._pending.append((kind, text))
        phrase = spoken_phrase(status.instruction) if state_word == "collecting" else ""
        if phrase != self._candidate[0]:
            self._candidate = (phrase, now_s)
        final = any(kind == "state" and text in _FINAL_PHRASES for kind, text in self._pending)
        if self.last is not None and now_s - self.last.at_s < self.min_gap_s and not final:
            return None
        if self._pending:
            # a state change first (it ends what came before), then the milestones in order
            states = [p for p in self._pending if p[0] == "state"]
            kind, text = states[-1] if states else self._pending[0]
            self._pending = [] if states else self._pending[1:]
            return self._say(kind, spoken_phrase(text), now_s)
        phrase, since = self._candidate
        if phrase and phrase != self._said_phrase and now_s - since >= self.steady_s:
            self._said_phrase = phrase
            return self._say("instruction", phrase, now_s)
        return None

    def _say(self, kind: str, text: str, now_s: float) -> Utterance:
        self.last = Utterance((self.last.id + 1) if self.last else 1, text, kind, now_s)
        return self.last

"""The states of a calibration session and the one table of transitions between them
(ArduPilot's CompassCalibrator keeps its states the same way: explicit, and a transition the table
does not allow is refused)."""

from __future__ import annotations

from enum import StrEnum


class State(StrEnum):
    CONNECT = "connect"
    READ_PARAMS = "read_parameters"
    COLLECT = "collect"
    FIT = "fit"
    REVIEW = "review"
    UPLOAD = "upload"
    VERIFY = "verify"
    DONE = "done"
    FAILED = "failed"


#: allowed transitions; FAILED is reachable from every non-terminal state
TRANSITIONS: dict[State, frozenset[State]] = {
    State.CONNECT: frozenset({State.READ_PARAMS}),
    State.READ_PARAMS: frozenset({State.COLLECT}),
    State.COLLECT: frozenset({State.FIT}),
    State.FIT: frozenset({State.REVIEW}),
    State.REVIEW: frozenset({State.UPLOAD, State.DONE}),
    State.UPLOAD: frozenset({State.VERIFY}),
    State.VERIFY: frozenset({State.DONE}),
    State.DONE: frozenset(),
    State.FAILED: frozenset(),
}
TERMINAL = frozenset({State.DONE, State.FAILED})

"""The page's view of a :class:`~gcs_magcal.session.status.LiveStatus`: the state word and the JSON
document that ``GET /status`` returns and the WebSocket streams.

The state words are the page contract of DESIGN.md: ``connecting`` (connecting, reading the
parameters), ``collecting``, ``fitting``, ``review`` (the yes/no is at the terminal),
``writing``, ``verifying``, then ``verified`` (written and the corrected field verified),
``refused`` (no compass passed the gate, verification failed, or the session failed: nothing
more is written; ``message`` says why) or ``done`` (ended without a write, e.g. the pilot said
no).

The document carries the fields the terminal view reads (per compass: progress, samples kept,
rate, residual, heading uncertainty, the coverage masks as strings of 0/1 — 80 sections, 320
display cells —, the coach's target), plus ``instruction`` (``LiveStatus.instruction``: the
terminal's banner text), ``state``, per compass ``coverage`` (the fraction of sections lit),
the results and the last utterance (``speech``).
"""

from __future__ import annotations

import math
from typing import Any

from gcs_magcal.session.status import CompassStatus, LiveStatus

_STATE_WORDS = {"connect": "connecting", "read_parameters": "connecting", "collect": "collecting",
                "fit": "fitting", "review": "review", "upload": "writing", "verify": "verifying"}

#: every word the page's ``#state`` can show (DESIGN.md)
STATE_WORDS = ("connecting", "collecting", "fitting", "review", "writing", "verifying", "verified",
               "refused", "done")


def page_state(status: LiveStatus | None) -> str:
    """The session state in the page's words (see the module docstring)."""
    if status is None:
        return "connecting"
    if status.state in _STATE_WORDS:
        return _STATE_WORDS[status.state]
    if status.state == "failed":
        return "refused"
    if status.verified:
        return "verified"
    if status.results and not any(r.accepted for r in status.results):
        return "refused"
    return "done"


def _number(v: float | None, digits: int = 3) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


def _bits(mask: tuple[bool, ...]) -> str:
    return "".join("1" if m else "0" for m in mask)


def _compass(c: CompassStatus) -> dict[str, Any]:
    return {"instance": c.instance, "device_id": c.device_id, "label": c.label or f"compass {c.instance}",
            "coverage": _number(c.fraction), "progress": _number(c.progress), "done": c.done,
            "sections_lit": c.sections_lit, "samples": c.samples, "kept": c.kept, "rate_hz": _number(c.rate_hz, 1),
            "residual_ut": _number(c.residual_ut), "heading_error_deg": _number(c.heading_error_deg),
            "field_ut": _number(c.field_ut, 2), "silent": c.silent, "warnings": list(c.warnings),
            "target_direction": None if c.target_direction is None else [_number(v) for v in c.target_direction],
            "mask": _bits(c.mask), "display_mask": _bits(c.display_mask)}


def status_document(status: LiveStatus | None, seq: int = 0, speech: dict[str, Any] | None = None,
                    published: float | None = None) -> dict[str, Any]:
    """The JSON document for ``status`` (None: nothing heard yet, "connecting")."""
    state = page_state(status)
    doc: dict[str, Any] = {"seq": seq, "state": state, "published": published, "speech": speech}
    if status is None:
        return doc | {"session_state": "connect", "instruction": "Connecting to the vehicle…", "compasses": [],
                      "results": [], "verified": None, "autopilot": "", "elapsed_s": 0.0, "message": "",
                      "advice": None, "attitude_q": None, "attitude": None}
    adv = status.advice
    attitude = None
    if status.attitude_q is not None:
        from gcs_magcal.coach.tumble import describe_attitude

        attitude = describe_attitude(status.attitude_q)
    advice = None if adv is None else {
        "instruction": adv.instruction, "done": bool(adv.done), "progress": _number(adv.progress),
        "remaining_deg": _number(adv.remaining_deg, 1), "warnings": list(adv.warnings),
        "target_q": None if adv.target_q is None else [_number(v, 4) for v in adv.target_q],
        "sections_lit": adv.sections_lit, "sections_needed": adv.sections_needed}
    return doc | {
        "session_state": status.state, "instruction": status.instruction, "autopilot": status.autopilot,
        "elapsed_s": _number(status.elapsed_s, 1), "message": status.message, "advice": advice,
        "attitude_q": None if status.attitude_q is None else [_number(v, 4) for v in status.attitude_q],
        "attitude": attitude, "compasses": [_compass(c) for c in status.compasses],
        "results": [{"instance": r.instance, "accepted": r.accepted, "reasons": list(r.reasons),
                     "heading_error_deg": _number(r.heading_error_deg)} for r in status.results],
        "verified": status.verified}

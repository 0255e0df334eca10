"""``calibrate --onboard``: drive the autopilot's own calibrator beside our fit of the same motion.

:class:`OnboardDriver` is an explicit state machine over the link's ``command_long``::

    idle ──start──▶ running ──(every compass reported / PX4 done, failed)──▶ finished
      │                │                                                      │
      └─refused        └──cancel──▶ cancelled ◀──────────cancel───────────────┤
                                                                              └─accept──▶ accepted

ArduPilot (``shared/reference/ardupilot.md`` §1.7): a DO_CANCEL_MAG_CAL first (stale reports of
an earlier run would otherwise look like this one's, QGC #14659), then DO_START_MAG_CAL with the
compasses' priority-index mask, retry, autosave and autoreboot off, so nothing is written until
DO_ACCEPT_MAG_CAL; DO_CANCEL_MAG_CAL on Ctrl-C, errors or "ours"/"cancel". Any start, even a
cancelled one, leaves "Compass calibrated requires reboot": the vehicle will not arm until rebooted.

PX4 (``px4-gcs-peers.md`` §1.1): PREFLIGHT_CALIBRATION param2 = 1 starts; params 1–6 all zero
cancel (the second, TEMPORARILY_REJECTED ACK is ignored, ``command_long`` returns the first).
PX4 saves its own result when it says ``[cal] calibration done``; accepting it sends nothing, and
declining it writes the values from before the run back. PX4 needs no reboot for CAL_MAG changes.

While it runs, the coach and the views follow the autopilot's own progress (:meth:`OnboardDriver.overlay`):
on ArduPilot the MAG_CAL_PROGRESS completion mask per compass (:func:`onboard_mask`, the same
80-section grid as ours) replaces our coverage map and the coach aims at the sections it lacks;
on PX4 its ``[cal]`` side prompts become the instruction (:func:`px4_advice`). The session ends
collection when the onboard calibrator ends (``CalibrationSession._on_onboard``).

The pure parts (what to show, which result is the default, whether a reboot is needed) are
functions of the session's :class:`~gcs_magcal.firmware.onboard.OnboardLog` and the report.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal import events as ev
from gcs_magcal.attitude import q_angle_deg, q_from_axis_angle, q_from_euler, q_mul, q_to_euler
from gcs_magcal.coach.coverage import NUM_SECTIONS, mask_from_bytes
from gcs_magcal.coach.tumble import Advice, most_needed
from gcs_magcal.errors import LinkError
from gcs_magcal.firmware.onboard import (
    MAV_CMD_DO_ACCEPT_MAG_CAL,
    MAV_CMD_DO_CANCEL_MAG_CAL,
    MAV_CMD_DO_START_MAG_CAL,
    MAV_CMD_PREFLIGHT_CALIBRATION,
    MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_NAMES,
    PX4_SIDE_EULER_DEG,
    PX4_SIDE_WORDS,
    OnboardLog,
)
from gcs_magcal.numbers import fmt
from gcs_magcal.upload.armed import vehicle_armed

CHOICES = ("onboard", "ours", "cancel")
MAG_CAL_RUNNING_STEP_TWO = 3  # MAG_CAL_STATUS
#: vehicle time the onboard calibrator may take after our coach is satisfied
DEFAULT_WAIT_S = 60.0

#: state → the states it may go to (``_go`` refuses anything else)
TRANSITIONS: dict[str, frozenset[str]] = {
    "idle": frozenset({"running", "refused"}),
    "running": frozenset({"finished", "cancelled"}),
    "finished": frozenset({"accepted", "cancelled"}),
    "refused": frozenset(), "accepted": frozenset(), "cancelled": frozenset(),
}


def mask_of(indices: Sequence[int] | None, all_indices: Sequence[int]) -> int:
    """DO_START/ACCEPT/CANCEL_MAG_CAL param1: 0 for every compass, else bit k for priority index k."""
    if indices is None or set(indices) >= set(all_indices):
        return 0
    return sum(1 << int(i) for i in indices)


def onboard_mask(log: OnboardLog, index: int) -> NDArray[np.bool_] | None:
    """The autopilot's latest completion mask of compass ``index``: MAG_CAL_PROGRESS.completion_mask,
    bit ``s % 8`` of byte ``s // 8`` = section s of the 80-section grid of :mod:`gcs_magcal.coach.coverage`
    (AP_GeodesicGrid, CompassCalibrator::update_completion_mask), on the corrected body-frame field.
    None: no progress heard for it (PX4 sends none). ArduPilot stops the progress of a compass that
    has reported, so its last mask stays."""
    event = log.progress.get(index)
    data = {} if event is None else event.data or {}
    return None if "completion_mask" not in data else mask_from_bytes(data["completion_mask"])


def px4_step(log: OnboardLog) -> tuple[str, str | None, list[str]]:
    """Where PX4's ``[cal]`` protocol is, from the lines since the last start: (phase, side, pending
    sides). Phase: "starting", "hold" (hold a pending side still until PX4 detects it), "turn" (PX4
    found ``side``: turn about the vertical with it down), or the run's end (done, failed, …)."""
    if log.state in ("done", "failed", "cancelled", "refused"):
        return str(log.state), None, []
    phase, side, pending = "starting", None, []
    for event in log.events:
        data = event.data or {}
        if event.kind == "started":
            phase, side, pending = "starting", None, []
        elif "pending" in data:
            phase, side, pending = "hold", None, list(data["pending"])
        elif event.kind == "status" and "orientation detected" in event.text:
            phase, side = "turn", data.get("side")
        elif event.kind == "status" and ("side done" in event.text or "already completed" in event.text):
            pending = [s for s in pending if s != data.get("side")]
            phase, side = "hold", None
    return phase, side, pending


def _side_attitude(side: str, heading_rad: float) -> NDArray[np.float64]:
    roll, pitch = PX4_SIDE_EULER_DEG[side]
    return q_from_euler(math.radians(roll), math.radians(pitch), heading_rad)


def px4_advice(log: OnboardLog, attitude_q: ArrayLike | None, warnings: Sequence[str] = ()) -> Advice:
    """PX4's side prompt as the coach's advice: "Hold the left side down, still (4 sides left)" with
    the attitude of the nearest pending side as the target, then "Turn it slowly about the vertical,
    keeping the left side down" (target: a quarter turn of heading on). Progress is PX4's own."""
    phase, side, pending = px4_step(log)
    event = log.progress.get(None)
    progress = 0.0 if event is None else float(event.data.get("completion_pct", 0)) / 100.0
    common = dict(warnings=list(warnings), progress=1.0 if phase == "done" else progress,
                  reasons_not_done=() if phase == "done" else (f"PX4's calibrator is at {progress * 100:.0f}%",))
    q_now = None if attitude_q is None else np.asarray(attitude_q, dtype=float)
    left = f" ({len(pending)} side{'s' if len(pending) != 1 else ''} left)" if pending else ""
    if phase == "done":
        return Advice(q_now, "Done: hold still", 0.0, True, **common)
    if phase == "turn" and side in PX4_SIDE_WORDS:
        target = None if q_now is None else q_mul(q_from_axis_angle([0.0, 0.0, 1.0], math.pi / 2), q_now)
        return Advice(target, f"Turn it slowly about the vertical, keeping {PX4_SIDE_WORDS[side]}{left}", 90.0,
                      False, **common)
    if phase == "hold" and pending:
        sides = [s for s in pending if s in PX4_SIDE_EULER_DEG]
        heading = 0.0 if q_now is None else q_to_euler(q_now)[2]
        targets = {s: _side_attitude(s, heading) for s in sides}
        nearest = sides[0] if q_now is None else min(sides, key=lambda s: q_angle_deg(q_now, targets[s]))
        remaining = 180.0 if q_now is None else q_angle_deg(q_now, targets[nearest])
        return Advice(targets[nearest], f"Hold {PX4_SIDE_WORDS[nearest]}, still{left}", remaining, False, **common)
    if phase in ("failed", "cancelled", "refused"):
        return Advice(None, f"PX4's calibration {phase}" + (f": {log.reason}" if log.reason else ""), 0.0, False,
                      **common)
    return Advice(None, "Hold the vehicle still on one of its six sides", 180.0, False, **common)


def status_line(log: OnboardLog, autopilot: str, indices: Sequence[int]) -> str:
    """What the screen says of the onboard run: per-compass completion (ArduPilot), or PX4's side
    prompt in words ("hold the left side down")."""
    if autopilot != "px4":
        parts = []
        for i in indices:
            if i in log.results:
                parts.append(f"{i}: {log.results[i].status.replace('_', ' ')}")
            else:
                event = log.progress.get(i)
                parts.append(f"{i}: {event.data.get('completion_pct', 0) if event else 0}%")
        return "onboard " + " · ".join(parts)
    phase, side, pending = px4_step(log)
    if phase not in ("starting", "hold", "turn"):
        return f"onboard {phase}" + (f": {log.reason}" if log.reason else "")
    progress = log.progress.get(None)
    pct = f" ({progress.data['completion_pct']}%)" if progress is not None else ""
    if phase == "turn":
        return f"onboard: {side} side found: turn the vehicle slowly, that side down{pct}"
    if pending:
        return f"onboard: hold {PX4_SIDE_WORDS.get(pending[0], pending[0])}, still ({len(pending)} sides left){pct}"
    return "onboard: starting"


@dataclass(frozen=True)
class OnboardChoice:
    """The default of the onboard question and why (the report's ``onboard_run.why``)."""

    choice: str  # onboard | ours | cancel
    why: str
    ours_heading_deg: float | None  # the worst predicted level-heading error of our fits
    onboard_heading_deg: float | None  # the worst level-heading difference of the onboard result from ours
    compasses: tuple[int, ...] = ()  # the compasses judged (those that sent readings)

    def to_dict(self) -> dict[str, Any]:
        return {"default": self.choice, "why": self.why, "ours_heading_deg": self.ours_heading_deg,
                "onboard_heading_deg": self.onboard_heading_deg, "compasses": list(self.compasses)}


def choose_default(compasses: Sequence[Mapping[str, Any]]) -> OnboardChoice:
    """Which result the prompt offers first (docs/onboard.md): the one that passes with the lower
    predicted level-heading error. Ours: the gate's verdict and the fit's own predicted error.
    The onboard one: status success, and its heading error taken as its distance from ours
    (``report.level_heading_error_deg``), so it wins only when that is below our own
    uncertainty. Only compasses that sent readings count (a silent slot has no fit of ours and
    nothing to compare; counting it handed PX4 the choice, issue 19). A figure that is not known
    never wins, ties go to ours (it carries an uncertainty); neither passing: cancel."""
    speaking = [c for c in compasses if not c.get("silent")]
    judged = tuple(int(c["instance"]) for c in speaking if c.get("instance") is not None)
    ours_ok = bool(speaking) and all(c.get("accepted") for c in speaking)
    onboard = [c.get("onboard") or {} for c in speaking]
    onboard_ok = bool(speaking) and all(o.get("status") == "success" and o.get("calibration_known", True)
                                        and o.get("offset_ut") is not None for o in onboard)
    ours_deg = _worst([c.get("heading_error_deg") for c in speaking])
    theirs_deg = _worst([o.get("heading_error_deg") for o in onboard])
    if ours_ok and onboard_ok:
        if ours_deg is not None and theirs_deg is not None and theirs_deg < ours_deg:
            return OnboardChoice("onboard", f"both passed; the onboard result is {fmt(theirs_deg)}° from ours, "
                                 f"within our predicted ±{fmt(ours_deg)}°", ours_deg, theirs_deg, judged)
        if theirs_deg is None:
            why = "both passed; the onboard result's heading error is not known, ours is"
        else:
            why = (f"both passed; ours predicts ±{fmt(ours_deg)}°, the onboard result is {fmt(theirs_deg)}° "
                   f"from ours" if ours_deg is not None else "both passed; ours is preferred")
        return OnboardChoice("ours", why, ours_deg, theirs_deg, judged)
    if ours_ok:
        return OnboardChoice("ours", "only ours passed (the onboard run did not succeed)", ours_deg, theirs_deg,
                             judged)
    if onboard_ok:
        return OnboardChoice("onboard", "only the onboard result passed (ours was refused by the gate)", ours_deg,
                             theirs_deg, judged)
    return OnboardChoice("cancel", "neither passed", ours_deg, theirs_deg, judged)


def default_choice(compasses: Sequence[Mapping[str, Any]]) -> str:
    """The choice of :func:`choose_default`."""
    return choose_default(compasses).choice


def _worst(values: Sequence[Any]) -> float | None:
    """The largest figure, None when any is missing (an unknown one cannot be compared)."""
    if not values or any(v is None for v in values):
        return None
    return max(float(v) for v in values)


def reboot_needed(log: OnboardLog, autopilot: str, *, started: bool = False) -> bool:
    """ArduPilot will not arm after any onboard attempt (seen on the link, or ``started`` by us)
    until rebooted; PX4 applies CAL_MAG at once."""
    return autopilot == "ardupilot" and (log.reboot_required or started)


class OnboardDriver:
    """Runs the onboard calibrator of one session over ``link`` (see the module docstring)."""

    def __init__(self, link: Any, session: Any, *, say: Callable[[str], None] = print,
                 wait_s: float = DEFAULT_WAIT_S, timeout_s: float = 3.0) -> None:
        self.link = link
        self.session = session
        self.say = say
        self.wait_s = wait_s
        self.timeout_s = timeout_s
        self.autopilot = link.firmware.name
        self.state = "idle"
        self.history: list[str] = ["idle"]
        self.choice: str | None = None
        self.decision: OnboardChoice | None = None  # the default offered and why (choose_default)
        self.before: dict[str, float] = {}  # PX4: the CAL_MAG values before the run (put back on "cancel")
        self.rebooted = False

    # -- the state machine ---------------------------------------------------------------------
    def _go(self, new: str) -> None:
        if new not in TRANSITIONS[self.state]:
            raise RuntimeError(f"onboard calibration cannot go from {self.state} to {new}")
        self.state = new
        self.history.append(new)

    @property
    def indices(self) -> list[int]:
        return sorted(i for i, t in self.session.tracks.items() if not getattr(t, "silent", False))

    def _mask(self) -> int:
        return mask_of(self.indices, [s.stream_index for s in self.session.firmware.compass_slots(self.session.params)])

    def _command(self, command: int, params: tuple[float, ...]) -> int | None:
        return self.link.command_long(command, params, timeout_s=self.timeout_s)

    def start(self) -> None:
        """Start the onboard calibrator for the session's compasses (LinkError when refused)."""
        if self.autopilot == "px4":
            self.before = {k: float(v) for k, v in self.session.params.items() if k.startswith("CAL_MAG")}
            result = self._command(MAV_CMD_PREFLIGHT_CALIBRATION, (0, 1, 0, 0, 0, 0, 0))
            what = "PREFLIGHT_CALIBRATION (magnetometer)"
        else:
            self._command(MAV_CMD_DO_CANCEL_MAG_CAL, (0,))  # drop any earlier run's repeating reports
            result = self._command(MAV_CMD_DO_START_MAG_CAL, (self._mask(), 0, 0, 0, 0))
            what = "DO_START_MAG_CAL"
        if result != MAV_RESULT_ACCEPTED:
            self._go("refused")
            said = "no answer" if result is None else MAV_RESULT_NAMES.get(result, str(result))
            raise LinkError(f"the autopilot did not start its onboard calibration ({what}: {said})",
                            hint="disarm, check the compasses are enabled and healthy, or run without --onboard")
        self._go("running")  # the session hears of it from the vehicle (the ACK / "[cal] calibration started")
        self.say(self._fit_limit_text())

    def _fit_limit_text(self) -> str:
        if self.autopilot == "px4":
            return ("onboard calibration started: PX4 asks for its six sides in turn (it reports no "
                    "fitness of its own)")
        fit = self.session.params.get("COMPASS_CAL_FIT")
        limit = "not read" if fit is None else f"{fit:g} mG"
        return (f"onboard calibration started; the autopilot's fitness limit COMPASS_CAL_FIT is {limit} "
                f"(twice that for internal or non-first compasses)")

    def update(self) -> None:
        """Follow the session's view of the run (call after each batch of events)."""
        if self.state == "running" and self.session.onboard.finished(self.autopilot, self.indices):
            self._go("finished")

    def overdue(self) -> bool:
        """Our coach is satisfied but the onboard calibrator still runs after ``wait_s`` vehicle seconds."""
        covered, now = self.session.covered_at_us, self.session.last_time_us
        return self.state == "running" and covered is not None and now is not None and \
            now - covered > self.wait_s * 1e6

    def status_line(self) -> str:
        return status_line(self.session.onboard, self.autopilot, self.indices)

    # -- the coach and the views, from the autopilot's progress --------------------------------
    def advices(self) -> dict[int, Advice]:
        """Per compass, while the onboard calibrator runs (empty otherwise), the coach's advice from
        the autopilot's own progress: ArduPilot toward the sections its completion mask lacks once
        its calibrator is in step two (``Coach.advise_onboard``; done once the compass reported;
        before, toward the emptiest place of ours); PX4 its side prompt
        (:func:`px4_advice`, one for every compass: the protocol names none). Our coach's
        warnings (turning too fast, a disturbance …) still apply."""
        session = self.session
        if self.state != "running":
            return {}
        log, q = session.onboard, session.attitude_q
        if self.autopilot == "px4":
            lead = session.lead_advice()
            advice = px4_advice(log, q, () if lead is None else lead.warnings)
            return {i: advice for i in self.indices}
        out: dict[int, Advice] = {}
        for i in self.indices:
            track = session.tracks[i]
            if track.coach is None:
                continue
            mask = onboard_mask(log, i)
            event = log.progress.get(i)
            pct = 0.0 if event is None else float(event.data.get("completion_pct", 0))
            # In step one its fit has not run yet (offset 0, M = I): its mask is of the raw field, not
            # of the directions ours are counted on, and any turning fills its 300 samples 22 mG
            # apart. The mask guides from step two on (a fitted, corrected field, 6.3° apart).
            step_two = event is not None and int(event.data.get("cal_status", 0)) == MAG_CAL_RUNNING_STEP_TWO
            aim = mask if mask is not None and step_two else np.ones(NUM_SECTIONS, dtype=bool)
            out[i] = track.coach.advise_onboard(track.coverage, aim, q, session.field_ned_ut, progress=pct / 100.0,
                                                done=i in log.results, now_us=track.last_time_us)
        return out

    def lead_advice(self) -> Advice | None:
        """The advice to show the pilot from :meth:`advices` (``coach.most_needed``), None when the
        onboard calibrator is not running (our own coach's advice then applies)."""
        advices = self.advices()
        return most_needed(list(advices.values())) if advices else None

    def masks(self) -> dict[int, NDArray[np.bool_]]:
        """ArduPilot, while its calibrator runs: its completion mask per compass heard from (the views)."""
        if self.autopilot == "px4" or self.state != "running":
            return {}
        return {i: m for i in self.indices if (m := onboard_mask(self.session.onboard, i)) is not None}

    def overlay(self, status: Any) -> Any:
        """The live snapshot (``session.status.LiveStatus``) as the autopilot sees the run, while its
        calibrator runs: the advice from :meth:`advices`; per compass its progress, done, and on
        ArduPilot its coverage map replaced by the autopilot's mask (our samples drawn solid only
        inside sections the autopilot has lit, so what it still lacks shows empty)."""
        advices = self.advices()
        if not advices:
            return status
        masks = self.masks()
        compasses = []
        for c in status.compasses:
            advice = advices.get(c.instance)
            if advice is None:
                compasses.append(c)
                continue
            target = None if advice.target_direction is None else tuple(float(v) for v in advice.target_direction)
            name = c.label or f"compass {c.instance}"
            changes: dict[str, Any] = {"progress": advice.progress, "done": advice.done, "target_direction": target,
                                       "label": f"{name} · PX4 sides" if self.autopilot == "px4" else
                                       f"{name} · onboard"}
            if self.autopilot != "px4":
                mask = masks.get(c.instance, np.zeros(NUM_SECTIONS, dtype=bool))
                changes["mask"] = changes["onboard_mask"] = tuple(bool(m) for m in mask)
                changes["own_mask"] = c.mask
                changes["display_mask"] = tuple(bool(d and mask[k // 4]) for k, d in enumerate(c.display_mask))
            compasses.append(replace(c, **changes))
        return replace(status, compasses=tuple(compasses), advice=most_needed(list(advices.values())))

    # -- the end -------------------------------------------------------------------------------
    def accept(self) -> bool:
        """Keep the onboard result: ArduPilot DO_ACCEPT_MAG_CAL and a read-back of what it saved;
        PX4 saved it already when it finished."""
        self.update()
        if self.state != "finished":
            return False
        if self.autopilot == "px4":
            if self.session.onboard.state != "done":
                return False
            self._go("accepted")
            self.say("PX4 saved its own result when it finished; nothing more is written")
            return True
        result = self._command(MAV_CMD_DO_ACCEPT_MAG_CAL, (self._mask(),))
        if result != MAV_RESULT_ACCEPTED:
            self.say(f"the autopilot refused DO_ACCEPT_MAG_CAL ({MAV_RESULT_NAMES.get(result, result)})")
            return False
        self._go("accepted")
        self.session.handle(ev.OnboardEvent(self.session.last_time_us, "accepted", None, "onboard result accepted",
                                            {"compasses": self.indices}))
        self.say(self._read_back())
        return True

    def _read_back(self) -> str:
        """Compare what the autopilot now holds with the onboard result it reported."""
        want: dict[str, float] = {}
        for index in self.indices:
            summary = self.session.onboard.summary(self.session.firmware, self.session.params, index)
            want.update((summary or {}).get("params") or {})
        got = self.link.params.read(list(want), timeout_s=self.timeout_s)
        wrong = [n for n, v in want.items() if got.get(n) is None or abs(float(got[n]) - v) > 1e-4 * max(1.0, abs(v))]
        if wrong:
            return f"the autopilot accepted, but {', '.join(wrong)} did not read back as reported"
        return f"the autopilot saved its result: {len(want)} parameters read back as reported"

    def cancel(self, why: str, *, restore: bool = True) -> None:
        """Stop the run (ArduPilot DO_CANCEL_MAG_CAL; PX4 the all-zero PREFLIGHT_CALIBRATION while it
        runs, or, with ``restore``, the values from before the run written back once it saved its own)."""
        self.update()
        if self.state not in ("running", "finished"):
            return
        if self.autopilot == "px4":
            if self.state == "running":
                self._command(MAV_CMD_PREFLIGHT_CALIBRATION, (0, 0, 0, 0, 0, 0, 0))
            elif self.session.onboard.state == "done" and restore:
                self._restore_px4()
        else:
            self._command(MAV_CMD_DO_CANCEL_MAG_CAL, (self._mask(),))
        self._go("cancelled")
        self.session.handle(ev.OnboardEvent(self.session.last_time_us, "cancelled", None, why, {}))
        self.say(f"onboard calibration cancelled ({why})")

    def _restore_px4(self) -> None:
        from gcs_magcal.upload.writer import restore_values

        changed = {k: v for k, v in self.before.items() if self.session.params.get(k) != v}
        if changed:
            report = restore_values(self.link, changed, progress=self.say)
            self.say("the calibration from before the onboard run is back" if report.ok
                     else "the values from before the onboard run could not all be written back: " + report.summary())

    def close(self, why: str) -> None:
        """Whatever happened, leave no run going (Ctrl-C, an error, the end)."""
        if self.state in ("running", "finished") and self.choice != "onboard":
            self.cancel(why)

    def to_dict(self) -> dict[str, Any]:
        limit = self.session.params.get("COMPASS_CAL_FIT") if self.autopilot != "px4" else None
        return {"state": self.state, "history": list(self.history), "choice": self.choice,
                "why": None if self.decision is None else self.decision.to_dict(),
                "fitness_limit_mg": None if limit is None else float(limit),
                "reboot_required": reboot_needed(self.session.onboard, self.autopilot, started=self.started),
                "rebooted": self.rebooted}

    @property
    def started(self) -> bool:
        """The autopilot accepted our start (whatever happened since)."""
        return "running" in self.history


def ask_choice(question: str, choices: Sequence[str], default: str, stream_in: Any = None,
               stream_out: Any = None) -> str | None:
    """Ask on the terminal for one of ``choices`` (Enter = ``default``); None when there is no terminal."""
    import sys

    stream_in = stream_in or sys.stdin
    stream_out = stream_out or sys.stderr
    if not stream_in.isatty():
        return None
    keys = "/".join(c.upper() if c == default else c for c in choices)
    while True:
        print(f"{question} [{keys}] ", end="", file=stream_out, flush=True)
        answer = stream_in.readline().strip().lower()
        if not answer:
            return default
        matches = [c for c in choices if c.startswith(answer)]
        if len(matches) == 1:
            return matches[0]


def offer_reboot(link: Any, log: OnboardLog, *, say: Callable[[str], None],
                 prompt: Callable[[str], bool | None], started: bool = False) -> bool:
    """Say whether the autopilot needs a reboot before it will arm, and reboot it after a yes
    (only when disarmed). Returns True when the reboot was sent and acknowledged."""
    if not reboot_needed(log, link.firmware.name, started=started):
        if log.seen or started:
            say("no reboot is needed: PX4 uses the new calibration at once")
        return False
    say("the autopilot will not arm until it is rebooted (any onboard calibration attempt sets this)")
    armed = vehicle_armed(link)
    if armed is not False:
        say("not offering the reboot: the vehicle is armed" if armed else
            "not offering the reboot: no heartbeat from the vehicle")
        return False
    answer = prompt("Reboot the autopilot now?")
    if not answer:
        say("reboot it before flying (power-cycle, or the ground station's reboot command)")
        return False
    result = link.command_long(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, (1, 0, 0, 0, 0, 0, 0))
    ok = result == MAV_RESULT_ACCEPTED
    say("reboot sent; the autopilot is restarting" if ok else
        f"the autopilot did not accept the reboot ({'no answer' if result is None else MAV_RESULT_NAMES.get(result)})")
    return ok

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

The pure parts (what to show, which result is the default, whether a reboot is needed) are
functions of the session's :class:`~gcs_magcal.firmware.onboard.OnboardLog` and the report.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from gcs_magcal.errors import LinkError
from gcs_magcal.firmware.onboard import (
    MAV_CMD_DO_ACCEPT_MAG_CAL,
    MAV_CMD_DO_CANCEL_MAG_CAL,
    MAV_CMD_DO_START_MAG_CAL,
    MAV_CMD_PREFLIGHT_CALIBRATION,
    MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_NAMES,
    PX4_SIDE_WORDS,
    OnboardLog,
)
from gcs_magcal.session import events as ev

CHOICES = ("onboard", "ours", "cancel")
#: vehicle time the onboard calibrator may take after our coach is satisfied
DEFAULT_WAIT_S = 60.0
_MAV_MODE_FLAG_SAFETY_ARMED = 128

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
    if log.state in ("done", "failed", "cancelled", "refused"):
        return f"onboard {log.state}" + (f": {log.reason}" if log.reason else "")
    pending: list[str] = []
    last: ev.OnboardEvent | None = None
    for event in log.events:
        if event.kind == "started":
            pending, last = [], None
        data = event.data or {}
        if "pending" in data:
            pending = list(data["pending"])
        if event.kind == "status" and "side done" in event.text:
            pending = [s for s in pending if s != data.get("side")]
        if event.kind in ("status", "progress"):
            last = event
    progress = log.progress.get(None)
    pct = f" ({progress.data['completion_pct']}%)" if progress is not None else ""
    if last is not None and "orientation detected" in last.text:
        return f"onboard: {last.data.get('side')} side found: turn the vehicle slowly, that side down{pct}"
    if pending:
        return f"onboard: hold {PX4_SIDE_WORDS.get(pending[0], pending[0])}, still ({len(pending)} sides left){pct}"
    return "onboard: " + (last.text.removeprefix("[cal] ") if last is not None else "starting")


def default_choice(compasses: Sequence[Mapping[str, Any]]) -> str:
    """Which result the prompt offers first: the one that passes the gate with the lower predicted
    level-heading error. Ours: the gate's verdict and the fit's own predicted error. The onboard
    one: status success, and its heading error taken as its distance from ours
    (``report.level_heading_error_deg``). Ties go to ours (it carries an uncertainty); neither
    passing: cancel."""
    ours_ok = bool(compasses) and all(c.get("accepted") for c in compasses)
    onboard = [c.get("onboard") or {} for c in compasses]
    onboard_ok = bool(compasses) and all(o.get("status") == "success" and o.get("calibration_known", True)
                                         and o.get("offset_ut") is not None for o in onboard)
    if ours_ok and onboard_ok:
        ours = max(float(c.get("heading_error_deg") or 0.0) for c in compasses)
        theirs = max(float(o.get("heading_error_deg") or 0.0) for o in onboard)
        return "onboard" if theirs < ours else "ours"
    return "ours" if ours_ok else "onboard" if onboard_ok else "cancel"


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


def vehicle_armed(link: Any, timeout_s: float = 3.0) -> bool | None:
    """The vehicle's armed flag from its next HEARTBEAT (None: none heard)."""
    with link.subscribe({"HEARTBEAT"}) as sub:
        msg = sub.get(timeout_s)
    return None if msg is None else bool(msg.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)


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

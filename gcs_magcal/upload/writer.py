"""The verified write: backup, journal, PARAM_SET with echo check and back-off, rollback.

Protocol (ardupilot.md §6, px4-gcs-peers.md last section):

0. Refuse while the vehicle is armed (``armed.py``): its HEARTBEAT must say disarmed.
1. Read every parameter the plan touches, fresh from the vehicle (not a cached list). If any
   cannot be read, stop: nothing has been written.
2. Save those values to a timestamped backup (``backup.py``) and open the journal
   (``journal.py``): from here on an interruption is detectable by the next run.
3. Write in plan order (matrix, then offsets). Each write goes through ``link.params.set``, which
   waits for the PARAM_VALUE echo matching name *and* value (float32 tolerance). When no echo
   comes, the parameter is read back (the echo may be what was lost) and, if still not confirmed,
   re-sent after an exponential back-off — all within one total time limit.
4. The first write that is refused, comes back with another value, or stays unconfirmed stops the
   upload: every parameter already written — and the failed one, whose state is unknown — is
   rolled back to the backup value with the same protocol (reverse order, its own time limit),
   then everything is read back once more so the report gives the vehicle's state per parameter:
   ``old`` (backup value), ``new`` (planned value) or ``unknown`` (no answer, or a third value).
5. On success the plan's commands run (ArduPilot's dev-id save), and every parameter is read back.

The journal is removed only when the vehicle is known to hold the complete new set or the
complete old set; otherwise it stays, the report says so loudly, and :func:`journal.find_interrupted`
finds it on the next run.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs_magcal.errors import UploadError
from gcs_magcal.upload.armed import refuse_if_armed
from gcs_magcal.upload.backup import write_backup
from gcs_magcal.upload.journal import Journal
from gcs_magcal.upload.plan import ParamChange, UploadPlan, plan_from_values, same_value

MAV_RESULT_ACCEPTED = 0
MAV_PARAM_TYPE_REAL32 = 9  # how ArduPilot carries every value; the default for a name never seen


@dataclass(frozen=True)
class ParamState:
    """Where one parameter stands: ``state`` is "old", "new" or "unknown"; ``value`` as last seen."""

    name: str
    old: float | None
    new: float
    state: str
    value: float | None


@dataclass
class WriteReport:
    """The outcome of :func:`write_plan`."""

    ok: bool  # every parameter confirmed at its new value and read back
    rolled_back: bool  # the upload failed and the vehicle is back at the backup values
    states: list[ParamState]
    backup_path: Path
    journal_path: Path | None  # still on disk: the vehicle's state is not clean
    failure: str | None = None
    commands: list[tuple[str, int | None]] = field(default_factory=list)  # (description, MAV_RESULT)
    warnings: list[str] = field(default_factory=list)
    interrupted: bool = False

    @property
    def half_applied(self) -> bool:
        """Neither the complete old nor the complete new calibration is known to be in force."""
        return not self.ok and not self.rolled_back

    def state_table(self) -> str:
        """One line per parameter: name, state, backup value, planned value, value last seen."""
        width = max([len(s.name) for s in self.states] + [9])
        lines = [f"{'parameter':<{width}}  {'state':<8} {'backup':>12} {'planned':>12} {'on vehicle':>12}"]
        for s in self.states:
            seen = "no answer" if s.value is None else f"{s.value:.6g}"
            old = "?" if s.old is None else f"{s.old:.6g}"
            lines.append(f"{s.name:<{width}}  {s.state.upper():<8} {old:>12} {s.new:>12.6g} {seen:>12}")
        return "\n".join(lines)

    def summary(self) -> str:
        """The sentence the pilot must read."""
        if self.ok:  # the backup's path was said when it was saved
            return f"all {len(self.states)} parameters written and read back"
        if self.rolled_back:
            return (f"upload failed ({self.failure}); every parameter was put back to its previous value "
                    f"and read back — the vehicle is exactly as before")
        return (f"WARNING: UPLOAD INCOMPLETE ({self.failure}) and the rollback could not be confirmed — the "
                f"vehicle may hold a HALF-APPLIED CALIBRATION. Do not fly. Reconnect and run: "
                f"gcs-magcal restore URL {self.backup_path}")

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "rolled_back": self.rolled_back, "half_applied": self.half_applied,
                "failure": self.failure, "backup": str(self.backup_path),
                "states": {s.name: {"state": s.state, "old": s.old, "new": s.new, "value": s.value}
                           for s in self.states},
                "commands": [{"description": d, "result": r} for d, r in self.commands],
                "warnings": list(self.warnings)}

    def raise_for_failure(self) -> None:
        """Raise :class:`UploadFailedError` unless the upload succeeded."""
        if not self.ok:
            raise UploadFailedError(self)


class UploadFailedError(UploadError):
    """A write did not complete; ``report`` holds the exact per-parameter state."""

    def __init__(self, report: WriteReport) -> None:
        hint = None if report.rolled_back else f"gcs-magcal restore URL {report.backup_path}"
        super().__init__(report.summary(), hint=hint)
        self.report = report


@dataclass(frozen=True)
class WriteTiming:
    """Time budget of a write (wall-clock seconds)."""

    total_s: float | None = None  # all writes of the plan; None: 30 s + per_param_s for each parameter
    per_param_s: float = 3.0  # a 30 %-loss link needs ~1.6 s per parameter (benchmarks/upload_faults.py)
    rollback_s: float = 30.0  # all rollback writes
    echo_s: float = 1.5  # one PARAM_SET → PARAM_VALUE wait
    read_s: float = 1.0  # one PARAM_REQUEST_READ wait
    backoff_s: float = 0.2  # first back-off; doubles up to backoff_max_s
    backoff_max_s: float = 2.0
    command_s: float = 3.0


def classify(value: float | None, old: float | None, new: float, param_type: int = 9) -> str:
    """"new" if ``value`` is the planned value, "old" if it is the backup value, else "unknown"."""
    if same_value(value, new, param_type):
        return "new"
    if same_value(value, old, param_type):
        return "old"
    return "unknown"


def _read_one(link: Any, name: str, timeout_s: float) -> float | None:
    return link.params.read([name], timeout_s=timeout_s).get(name)


def set_confirmed(link: Any, name: str, value: float, param_type: int, deadline: float,
                  timing: WriteTiming) -> tuple[str, float | None, int]:
    """Write ``name`` = ``value`` until confirmed, refused or out of time.

    Returns (outcome, value last seen, attempts) with outcome "confirmed", "refused" (the vehicle
    answered with an error or kept another value: retrying cannot help) or "unknown".
    """
    attempts = 0
    backoff = timing.backoff_s
    seen: float | None = None
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return "unknown", seen, attempts
        attempts += 1
        result = link.params.set(name, value, timeout_s=max(0.05, min(timing.echo_s, remaining)), retries=1)
        if result.value is not None:
            seen = result.value
        if result.state == "confirmed":
            return "confirmed", result.value, attempts
        if result.state == "refused":
            return "refused", seen, attempts
        if result.state == "mismatch" and attempts >= 2:
            return "refused", seen, attempts  # echoed twice with another value: the vehicle keeps it
        if result.state == "unknown":  # the echo may be what was lost: look before sending again
            read = _read_one(link, name, max(0.05, min(timing.read_s, deadline - time.monotonic())))
            if read is not None:
                seen = read
                if same_value(read, value, param_type):
                    return "confirmed", read, attempts
        pause = min(backoff, deadline - time.monotonic())
        if pause > 0:
            time.sleep(pause)
        backoff = min(backoff * 2.0, timing.backoff_max_s)


def read_all(link: Any, names: Iterable[str], deadline: float, timing: WriteTiming) -> dict[str, float | None]:
    """Read ``names`` by name until all answered or ``deadline``: short rounds of the link's
    ``read`` for the ones still missing, so a lossy link is not met with ever longer waits."""
    values: dict[str, float | None] = dict.fromkeys(names)
    while (missing := [n for n, v in values.items() if v is None]) and (left := deadline - time.monotonic()) > 0:
        got = link.params.read(missing, timeout_s=min(timing.read_s, left))
        values.update({n: v for n, v in got.items() if n in values and v is not None})
    return values


def write_plan(link: Any, plan: UploadPlan, *, backup_dir: Path | None = None, url: str | None = None,
               timing: WriteTiming | None = None, run_commands: bool = True,
               progress: Callable[[str], None] | None = None) -> WriteReport:
    """Back up, write, confirm and (on any failure) roll back ``plan`` over ``link``.

    Raises :class:`~gcs_magcal.errors.UploadError` only before anything was written (the vehicle
    is armed or its arming state unheard — :class:`~gcs_magcal.upload.armed.VehicleArmedError` —,
    or the current values could not be read, so no backup could be made); every later outcome is a
    :class:`WriteReport` — call ``raise_for_failure()`` to turn a failure into an error, and
    say its ``summary()`` (``progress`` hears each step, not the outcome).
    """
    timing = timing or WriteTiming()
    say = progress or (lambda _text: None)
    refuse_if_armed(link)
    names = plan.names
    start = time.monotonic()
    total_s = timing.total_s if timing.total_s is not None else 30.0 + timing.per_param_s * len(names)
    current = read_all(link, names, start + min(total_s, 10.0 + timing.read_s * len(names)), timing)
    missing = [n for n, v in current.items() if v is None]
    if missing:
        raise UploadError(f"could not read {', '.join(missing)} from the vehicle, so no backup could be made; "
                          f"nothing was written", hint="check the link (and that the parameter exists) and try again")
    plan = plan.with_old(current)
    types = {c.name: c.param_type for c in plan.changes}
    try:
        backup = write_backup({n: float(v) for n, v in current.items() if v is not None},
                              autopilot=link.autopilot, target_system=link.target_system,
                              url=url or getattr(link, "url", None), directory=backup_dir, param_types=types)
        journal = Journal(backup, url=url or getattr(link, "url", None), autopilot=link.autopilot,
                          target_system=link.target_system, old=plan.old_values, new=plan.new_values)
    except OSError as err:
        raise UploadError(f"could not save the parameter backup ({err}); nothing was written",
                          hint="free some disk space or set GCS_MAGCAL_BACKUP_DIR to a writable folder") from err
    say(f"backup of the current values: {backup}")
    states = {c.name: ParamState(c.name, c.old, c.new, classify(c.old, c.old, c.new, c.param_type), c.old)
              for c in plan.changes}
    report = WriteReport(False, False, [], backup, journal.path)
    deadline = start + total_s
    try:
        failure = _write_changes(link, plan.changes, states, journal, deadline, timing, say)
        if failure is None:
            report.commands = _run_commands(link, plan, timing, report.warnings) if run_commands else []
            read_deadline = max(deadline, time.monotonic()) + timing.read_s * 4
            failure = _read_back(link, plan.changes, states, read_deadline, timing)
    except KeyboardInterrupt:
        failure, report.interrupted = "interrupted by the user", True
    report.failure = failure
    if failure is not None:
        say("rolling back the parameters already written …")  # why: in the summary, said once
        journal.update({n: s.state for n, s in states.items()}, phase="rolling back")
        _roll_back(link, plan.changes, states, journal, timing, say)
        report.rolled_back = all(states[c.name].state == "old" for c in plan.changes if c.changed)
    else:
        report.ok = True
    report.states = [states[c.name] for c in plan.changes]
    if report.ok or report.rolled_back:
        journal.finish()
        report.journal_path = None
    else:
        journal.update({n: s.state for n, s in states.items()}, phase="rollback incomplete")
    return report


def _write_changes(link: Any, changes: Iterable[ParamChange], states: dict[str, ParamState], journal: Journal,
                   deadline: float, timing: WriteTiming, say: Callable[[str], None]) -> str | None:
    for change in changes:
        if not change.changed:
            continue
        journal.update({change.name: "unknown"})  # from the first byte sent, its state is not known
        outcome, seen, attempts = set_confirmed(link, change.name, change.new, change.param_type, deadline, timing)
        state = "new" if outcome == "confirmed" else classify(seen, change.old, change.new, change.param_type)
        if outcome != "confirmed" and state == "new":
            state = "unknown"  # seen once at the new value but never confirmed
        states[change.name] = ParamState(change.name, change.old, change.new, state, seen)
        journal.update({change.name: state})
        if outcome == "confirmed":
            say(f"{change.name} = {change.new:.6g} confirmed" + (f" after {attempts} tries" if attempts > 1 else ""))
            continue
        if outcome == "refused":
            return f"the vehicle refused {change.name} = {change.new:.6g}" + (
                f" (it kept {seen:.6g})" if seen is not None else "")
        return f"{change.name} was not confirmed within the time limit ({attempts} tries)"
    return None


def _run_commands(link: Any, plan: UploadPlan, timing: WriteTiming,
                  warnings: list[str]) -> list[tuple[str, int | None]]:
    done: list[tuple[str, int | None]] = []
    for step in plan.commands:
        current = step
        while current is not None:
            result = link.command_long(current.command, current.params, timeout_s=timing.command_s)
            done.append((current.description, result))
            if result == MAV_RESULT_ACCEPTED:
                break
            current = current.fallback
        if done[-1][1] != MAV_RESULT_ACCEPTED:
            warnings.append(f"could not {step.description} (no acceptance from the vehicle): it may report "
                            f"'Compass not calibrated' until the compass is calibrated onboard once")
    return done


def _read_back(link: Any, changes: Iterable[ParamChange], states: dict[str, ParamState], deadline: float,
               timing: WriteTiming) -> str | None:
    changes = list(changes)
    values = read_all(link, [c.name for c in changes], deadline, timing)
    wrong = []
    for change in changes:
        value = values[change.name]
        if value is None:
            continue  # confirmed by its echo; a lost read-back reply is not a contradiction
        state = classify(value, change.old, change.new, change.param_type)
        states[change.name] = ParamState(change.name, change.old, change.new, state, value)
        if state != "new":
            wrong.append(f"{change.name} reads back {value:.6g}")
    return f"read-back differs: {', '.join(wrong)}" if wrong else None


def _roll_back(link: Any, changes: Iterable[ParamChange], states: dict[str, ParamState], journal: Journal,
               timing: WriteTiming, say: Callable[[str], None]) -> None:
    deadline = time.monotonic() + timing.rollback_s
    touched = [c for c in changes if c.changed and states[c.name].state != "old" and c.old is not None]
    for change in reversed(touched):
        outcome, seen, _ = set_confirmed(link, change.name, change.old, change.param_type, deadline, timing)
        state = "old" if outcome == "confirmed" else classify(seen, change.old, change.new, change.param_type)
        if outcome != "confirmed" and state == "old":
            state = "unknown"
        states[change.name] = ParamState(change.name, change.old, change.new, state, seen)
        journal.update({change.name: state})
        say(f"{change.name} back to {change.old:.6g}" if state == "old" else f"{change.name}: rollback not confirmed")
    # One last look at everything touched, after a pause: a delayed copy of an earlier PARAM_SET
    # still in flight could land after its rollback. The report then says what the vehicle holds.
    if touched:
        time.sleep(timing.echo_s)
        values = read_all(link, [c.name for c in touched], time.monotonic() + timing.read_s * 3, timing)
        for change in touched:
            value = values[change.name]
            if value is not None:
                states[change.name] = ParamState(change.name, change.old, change.new,
                                                 classify(value, change.old, change.new, change.param_type), value)


def restore_values(link: Any, targets: Mapping[str, float], *, backup_dir: Path | None = None,
                   url: str | None = None, timing: WriteTiming | None = None,
                   progress: Callable[[str], None] | None = None) -> WriteReport:
    """Write ``targets`` (e.g. a backup file's values) with the same verified protocol, after
    backing up what the vehicle holds now."""
    types = {name: link.params.param_type(name) or MAV_PARAM_TYPE_REAL32 for name in targets}
    plan = plan_from_values(link.autopilot, targets, {}, types)
    return write_plan(link, plan, backup_dir=backup_dir, url=url, timing=timing, run_commands=False,
                      progress=progress)


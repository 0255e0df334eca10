"""The live driver of a calibration session: performs what each state asks for, over a link.

:class:`SessionRunner` connects (``open_link`` with the session tlog, so every frame is on disk
as it arrives), reads the parameters, asks the vehicle for the magnetometer, attitude and
position streams, feeds the :class:`~gcs_magcal.session.machine.CalibrationSession` from one
ordered subscription, publishes a :class:`~gcs_magcal.session.status.LiveStatus` to the views and the
coach's advice to advice observers (a pilot's screen; in ``demo`` also the simulated pilot's
hands), shows the report, asks yes/no, uploads through the upload module and verifies.

Ctrl-C: before the upload nothing has been written to the vehicle (only message rates, which are
restored); during the write the upload module rolls back; during verification the backup is
written back. The samples stay in the tlog either way, and ``--resume TLOG`` continues.
"""

from __future__ import annotations

import select
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from gcs_magcal import events as ev
from gcs_magcal.errors import ExitCode, GcsMagcalError, LinkError
from gcs_magcal.firmware.messages import AUX_MESSAGE_IDS, MessageEvents, message_types
from gcs_magcal.report import build_report, fit_width, format_report
from gcs_magcal.session.machine import CalibrationSession, SessionConfig, State
from gcs_magcal.session.onboard_driver import CHOICES, OnboardDriver, ask_choice, choose_default, offer_reboot
from gcs_magcal.session.status import LiveStatus, compass_result, compass_status
from gcs_magcal.session.store import (
    TLOG_NAME,
    ExportError,
    export_plan,
    new_session_dir,
    resume_chain,
    write_chain,
    write_report,
)

_MAV_CMD_REQUEST_MESSAGE = 512


@dataclass
class LiveOptions:
    """Everything ``calibrate`` (and ``demo``) decide before connecting."""

    url: str
    baud: int | None = None
    sysid: int | None = None
    config: SessionConfig = field(default_factory=SessionConfig)
    yes: bool = False  # upload without asking
    resume: Path | None = None  # a previous session's tlog whose samples are re-read first
    sessions_dir: Path | None = None
    rate_hz: float = 50.0  # requested magnetometer rate
    heartbeat_timeout_s: float = 10.0
    param_timeout_s: float = 60.0
    link_lost_timeout_s: float = 10.0  # wall time without messages before the session gives up
    verify_s: float = 3.0  # vehicle time of streaming after the upload
    backend: str = "pymavlink"
    coach: bool = True
    signing_key: bytes | Path | None = None  # MAVLink 2 signing (32 bytes, or a key file)
    export_param: Path | None = None  # write the accepted plan as a Mission Planner .param file
    export_qgc: Path | None = None  # … and/or as a QGroundControl .params file
    onboard: bool = False  # --onboard: run the autopilot's own calibrator beside our fit
    flight: bool = False  # --flight: collect during a flight, fit with the motor term, write once disarmed


@dataclass
class SessionResult:
    session: CalibrationSession
    report: dict[str, Any]
    folder: Path
    tlog: Path
    exit_code: int


def _say_to(stream: IO[str]) -> Callable[[str], None]:
    def say(text: str) -> None:
        print(fit_width(text), file=stream, flush=True)
    return say


def ask_yes_no(question: str, stream_in: IO[str] | None = None, stream_out: IO[str] | None = None) -> bool | None:
    """Ask on the terminal; None when there is no terminal to ask (stdin is not a TTY)."""
    stream_in = stream_in or sys.stdin
    stream_out = stream_out or sys.stderr
    if not stream_in.isatty():
        return None
    print(f"{question} [y/N] ", end="", file=stream_out, flush=True)
    answer = stream_in.readline()
    return answer.strip().lower() in ("y", "yes")


class Ticker:
    """Says how a slow step is going, at most once a second and only when that changed, from a
    helper thread (the step itself keeps the main thread, so Ctrl-C still reaches it). Silent
    for steps shorter than a second."""

    def __init__(self, stream: IO[str], text: Callable[[], str], every_s: float = 1.0) -> None:
        self._stream, self._text, self._every_s = stream, text, every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="progress", daemon=True)

    def _run(self) -> None:
        said = ""
        while not self._stop.wait(self._every_s):
            text = self._text()
            if text != said:  # a stalled step says nothing new: no line a second repeating it
                print(fit_width(text), file=self._stream, flush=True)
                said = text

    def __enter__(self) -> Ticker:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


class SessionRunner:
    """Runs one live session (see the module docstring)."""

    def __init__(self, options: LiveOptions, *, out: IO[str] | None = None, views: list[Any] | None = None,
                 advice_observers: list[Callable[[Any], None]] | None = None,
                 prompt: Callable[[str], bool | None] = ask_yes_no, stdin: IO[str] | None = None,
                 truth: Callable[[CalibrationSession], dict[int, dict[str, Any]]] | None = None,
                 choose: Callable[[str, tuple[str, ...], str], str | None] = ask_choice,
                 session_views: list[Any] | None = None, stop_request: threading.Event | None = None) -> None:
        self.options = options
        # views that follow the whole session (the web page: fitting … verified), not only the
        # collection; their owner starts and stops them. stop_request: set = stop collecting now.
        self.session_views = list(session_views or [])
        self.stop_request = stop_request
        self.choose = choose  # --onboard: which result to keep (onboard / ours / cancel)
        self.onboard: OnboardDriver | None = None
        self.out = out or sys.stderr
        self.say = _say_to(self.out)
        self.views = list(views or [])
        self.advice_observers = list(advice_observers or [])
        self.prompt = prompt
        self.stdin = stdin if stdin is not None else sys.stdin
        self.truth = truth
        self.link: Any = None
        self.session: CalibrationSession | None = None
        self.folder: Path | None = None
        self.tlog: Path | None = None
        self._write_report: Any = None
        self._verify_checks: list[Any] = []
        self._last_advice: Any = None
        self._interrupted = False
        self._link_silent = False  # the vehicle went quiet: nothing more is sent on close
        self._hint = ""  # the screen's key help (terminal only)
        self._live_start_us: int | None = None  # vehicle time of the first live sample
        self._message = ""  # the screen's status line
        self._chain: list[Path] = []  # --resume: every earlier session's tlog, oldest first
        self._resumed: list[Path] = []  # those of them re-read (all, unless the coach was satisfied early)
        self._exported: dict[str, str] = {}  # export kind → file written
        self.flight: Any = None  # --flight: session.flight_live.FlightWatch while collecting
        self._flight_entry: dict[str, Any] | None = None  # --flight: the report's "flight" entry

    # -- the whole run -----------------------------------------------------------------------
    def run(self) -> SessionResult:
        # a broken resume chain is found before anything else happens (InputError, nothing done)
        self._chain = resume_chain(self.options.resume) if self.options.resume is not None else []
        self.folder = new_session_dir(self.options.sessions_dir)
        self.tlog = self.folder / TLOG_NAME
        self._warn_interrupted_uploads()
        try:
            self._connect()
        except (GcsMagcalError, KeyboardInterrupt):
            self._close()
            self._discard_empty_folder()
            raise  # no vehicle, nothing done: the command line says so in one sentence
        session = self.session
        assert session is not None
        return self._run_stages(session, self._read_params)

    def _run_stages(self, session: CalibrationSession, start: Callable[[], None]) -> SessionResult:
        """``start``, then every stage from the session's state on (collect → review → upload →
        verify). Ctrl-C leaves the vehicle as it was (``_on_interrupt``), an error fails the
        session with its sentence, and the link is always closed."""
        stages = ((State.COLLECT, self._collect), (State.REVIEW, self._review),
                  (State.UPLOAD, self._upload), (State.VERIFY, self._verify))
        try:
            start()
            for state, stage in stages:
                if session.state is state:
                    stage()
        except KeyboardInterrupt:
            self._on_interrupt()
        except GcsMagcalError as err:
            session.fail(str(err), err.hint, int(err.exit_code))
        finally:
            self._finish_onboard()
            self._close()
        return self._result()

    def _discard_empty_folder(self) -> None:
        if self.folder is None:
            return
        for path in sorted(self.folder.iterdir()) if self.folder.exists() else []:
            if path.stat().st_size:
                return
            path.unlink()
        self.folder.rmdir()

    def upload_reviewed(self, session: CalibrationSession) -> SessionResult:
        """Send a session already in REVIEW (replay --upload) to the vehicle at ``options.url``:
        its parameters replace the recording's, the gate and the plan are redone for it, then
        review, upload and verify run exactly as in a live session."""
        from gcs_magcal.link import open_link

        o = self.options
        self.folder = new_session_dir(o.sessions_dir, "upload")
        self.tlog = self.folder / TLOG_NAME
        self.session = session
        session.observers.append(self._on_transition)
        self._warn_interrupted_uploads()

        def connect_and_retarget() -> None:
            self.say(f"connecting to {o.url} …")
            self.link = open_link(o.url, o.baud, sysid=o.sysid, signing_key=o.signing_key,
                                  heartbeat_timeout_s=o.heartbeat_timeout_s, tlog_path=self.tlog, backend=o.backend)
            if self.link.autopilot != session.firmware.name:
                raise LinkError(f"the vehicle at {o.url} runs {self.link.autopilot}, but the recording is from "
                                f"{session.firmware.name}", hint="upload to the vehicle the recording was made on")
            self.say("reading parameters …")
            params = self.link.params.fetch_all(timeout_s=o.param_timeout_s)
            session.retarget(params, complete=bool(getattr(self.link.params, "complete", False)))

        return self._run_stages(session, connect_and_retarget)

    # -- connect and parameters --------------------------------------------------------------
    def _connect(self) -> None:
        from gcs_magcal.link import open_link

        o = self.options
        self.say(f"connecting to {o.url} …")
        self.link = open_link(o.url, o.baud, sysid=o.sysid, signing_key=o.signing_key,
                              heartbeat_timeout_s=o.heartbeat_timeout_s, tlog_path=self.tlog, backend=o.backend)
        firmware = self.link.firmware
        coach_factory = None
        if o.coach and not o.flight:  # a flight has its own coach (coach_flight), on the runner
            coach_factory = coach_factory_for(o.config)
        self.session = CalibrationSession(firmware, config=o.config, coach_factory=coach_factory)
        self.session.observers.append(self._on_transition)
        self.say(f"connected: {self.link.autopilot} system {self.link.target_system}; session tlog {self.tlog}")
        self.session.handle(ev.Connected(self.link.autopilot, self.link.target_system))

    def _read_params(self) -> None:
        assert self.session is not None
        self.say("reading parameters …")
        start = time.monotonic()
        cache = self.link.params.cache
        with Ticker(self.out, lambda: f"reading parameters … {len(cache)} so far"):
            params = self.link.params.fetch_all(timeout_s=self.options.param_timeout_s)
        self.say(f"read {len(params)} parameters in {time.monotonic() - start:.1f} s")
        # fetch_all raises unless every index arrived; MAVSDK cannot tell (its ``complete`` is False)
        self.session.handle(ev.ParamsRead(params, complete=bool(getattr(self.link.params, "complete", False))))
        if self._chain and self.session.state is State.COLLECT:
            self._resume()

    def _resume(self) -> None:
        """Re-read the samples of every earlier session of the chain, oldest first, and record the
        chain in this session's folder (so resuming this session later re-reads them all)."""
        session = self.session
        assert session is not None and self.folder is not None
        write_chain(self.folder, self._chain)

        def count() -> int:
            return sum(t.n_samples for t in session.tracks.values())

        n_before = count()
        for tlog in self._chain:
            if session.state is not State.COLLECT:
                break  # the coach is satisfied already: the fit follows
            self._resume_one(tlog, count)
            self._resumed.append(tlog)
        names = ", ".join(str(t) for t in self._resumed)
        of = f" of {len(self._chain)}" if len(self._resumed) < len(self._chain) else ""
        self.say(f"resumed {count() - n_before} samples from {len(self._resumed)}{of} "
                 f"tlog{'s' if len(self._chain) != 1 else ''}: {names}")

    def _resume_one(self, tlog: Path, count: Callable[[], int]) -> None:
        """Re-read one earlier tlog's samples (un-applied with the calibration in force then)."""
        from gcs_magcal.logs.recording import scan, single_events

        session = self.session
        assert session is not None
        recording = scan(tlog)
        if recording.autopilot != session.firmware.name:
            raise LinkError(f"{tlog} is from a {recording.autopilot} vehicle, but this one runs "
                            f"{session.firmware.name}", hint="resume with the tlog of this vehicle's session")
        then = {s.stream_index: s.device_id for s in session.firmware.compass_slots(recording.params)}
        for index, track in session.tracks.items():
            if index in then and then[index] and track.device_id and then[index] != track.device_id:
                raise LinkError(f"compass {index} of {tlog} had device id {then[index]}, this vehicle's has "
                                f"{track.device_id}: the samples are from another compass",
                                hint="resume only on the vehicle the tlog was recorded with")
        n_before = count()
        with Ticker(self.out, lambda: f"re-reading {tlog} … {count() - n_before} samples"):
            for event in single_events(recording):
                if isinstance(event, ev.SampleEvent | ev.AttitudeEvent | ev.PositionEvent):
                    session.handle(event)
                if session.state is not State.COLLECT:
                    break

    # -- collect -----------------------------------------------------------------------------
    def _request_streams(self) -> None:
        firmware = self.link.firmware
        rates = {msg_id: self.options.rate_hz for msg_id in firmware.mag_message_ids.values()}
        rates[AUX_MESSAGE_IDS["ATTITUDE_QUATERNION"]] = 10.0
        rates[AUX_MESSAGE_IDS["GLOBAL_POSITION_INT"]] = 1.0
        if self.options.flight:  # current, throttle, height and roll/pitch for the flight fit
            from gcs_magcal.session.flight_live import FLIGHT_STREAM_RATES_HZ

            rates.update(dict(FLIGHT_STREAM_RATES_HZ.values()))
        if firmware.name == "px4":
            rates[AUX_MESSAGE_IDS["MAG_CAL_REPORT"]] = 1.0  # says which sensor sits in which CAL_MAG slot
        elif self.options.onboard:  # ArduPilot's calibrator speaks only through these
            rates[AUX_MESSAGE_IDS["MAG_CAL_PROGRESS"]] = 10.0
            rates[AUX_MESSAGE_IDS["MAG_CAL_REPORT"]] = 2.0
        for msg_id, rate in rates.items():
            self.link.set_message_rate(msg_id, rate)
        # the firmware's version for the report (AUTOPILOT_VERSION, id 148): asked once, not waited for
        self.link.send(self.link.mav.command_long_encode(self.link.target_system, self.link.target_component,
                                                         _MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))

    def _collect(self) -> None:
        from gcs_magcal.firmware import MagDecoder

        session = self.session
        assert session is not None
        source = MessageEvents(session.firmware, MagDecoder(session.firmware, session.params),
                               target_system=self.link.target_system)
        types = message_types(session.firmware)
        if self.options.flight:
            from gcs_magcal.session.flight_live import FLIGHT_TYPES, FlightWatch

            self.flight = FlightWatch(session.firmware.name, session.params)
            types |= FLIGHT_TYPES
            session.final_judge = self._judge_flight
        with self.link.subscribe(types, maxsize=50_000, any_system=True) as sub:
            self._request_streams()
            if self.options.onboard:
                self.onboard = OnboardDriver(self.link, session, say=self.say)
                self.onboard.start()
            if self._stdin_is_tty():
                self._hint = "Enter: stop and fit now · Ctrl-C: abort (nothing is written)"
                self.say("turn the vehicle as the screen says; press Enter to stop early, Ctrl-C to abort")
            for view in self.views:
                view.start()
            try:
                self._collect_loop(sub, source)
            finally:
                for view in self.views:
                    view.stop()

    def _collect_loop(self, sub: Any, source: MessageEvents) -> None:
        session = self.session
        assert session is not None
        last_status = 0.0
        last_message = time.monotonic()
        while session.state is State.COLLECT:
            batch = sub.get_all(timeout_s=0.05)  # what arrived since the last wake-up, in order
            now = time.monotonic()
            if batch:
                last_message = now
            for msg in batch:
                if session.state is not State.COLLECT:
                    break  # as one by one: what follows the end of collection is not read
                for event in source.events(msg):
                    if self._live_start_us is None and isinstance(event, ev.SampleEvent):
                        self._live_start_us = int(event.sample.time_us)
                    session.handle(event)
                if self.flight is not None and msg.get_srcSystem() == self.link.target_system:
                    self.flight.observe(msg, source.time_us)
                if self.onboard is not None:
                    self.onboard.update()
                    if self.onboard.overdue() and session.state is State.COLLECT:
                        session.handle(ev.StopCollect(f"the onboard calibrator did not finish within "
                                                      f"{self.onboard.wait_s:g} s of full coverage"))
            if not batch and now - last_message > self.options.link_lost_timeout_s:
                self._link_silent = True
                session.handle(ev.LinkLostEvent(f"nothing heard for {self.options.link_lost_timeout_s:g} s"))
                break
            if now - last_status >= 0.1:
                last_status = now
                quiet_s = now - last_message
                self._message = (f"no data from the vehicle for {quiet_s:.0f} s — check the link"
                                 if quiet_s > 2.0 else self.onboard.status_line() if self.onboard is not None
                                 else self._hint)
                self._publish()
                if self.flight is not None and (why := self.flight.stop_reason(session.field_ned_ut)) is not None:
                    session.handle(ev.StopCollect(why))  # flown what the fit needs, or landed
                if self._enter_pressed():
                    session.handle(ev.StopCollect("the pilot pressed Enter"))
                elif self.stop_request is not None and self.stop_request.is_set():
                    session.handle(ev.StopCollect("stopped from the web page"))
        self._publish()

    def _judge_flight(self, session: CalibrationSession) -> None:
        """--flight: the flight fit (motor term included) and its gate, on the state followed live."""
        from gcs_magcal.session.flight import calibrate_from_state

        assert self.flight is not None
        self._flight_entry = calibrate_from_state(session, self.flight.state())

    def _stdin_is_tty(self) -> bool:
        try:
            return bool(self.stdin.isatty())
        except (AttributeError, ValueError):
            return False

    def _enter_pressed(self) -> bool:
        if not self._stdin_is_tty():
            return False
        try:
            ready, _, _ = select.select([self.stdin], [], [], 0)
        except (OSError, ValueError):
            return False
        if ready:
            self.stdin.readline()
            return True
        return False

    # -- observation -------------------------------------------------------------------------
    def status(self) -> Any:
        """The LiveStatus snapshot of the session right now."""
        session = self.session
        assert session is not None
        compasses = []
        flight_advice = None if self.flight is None else self.flight.coach.advice(session.field_ned_ut)
        for index, track in sorted(session.tracks.items()):
            field_ut = None
            if track.raw and track.fit is not None:
                field_ut = float(np.linalg.norm(track.fit.calibration.correct(track.raw[-1])))
            advice = track.advice if flight_advice is None else flight_advice
            status = compass_status(index, track.coverage, track.fit, advice, device_id=track.device_id,
                                    label=f"compass {index}", rate_hz=track.rate_hz(), field_ut=field_ut,
                                    silent=track.silent)
            compasses.append(status)
        start, now = self._live_start_us, session.last_time_us
        elapsed = 0.0 if start is None or now is None else max(0.0, (now - start) * 1e-6)  # vehicle time
        q = None if session.attitude_q is None else tuple(float(v) for v in session.attitude_q)
        advice = session.lead_advice() if flight_advice is None else flight_advice
        verified = None if session.verify_result is None else bool(session.verify_result.ok)
        status = LiveStatus(state=session.state.value, compasses=tuple(compasses), advice=advice,
                            attitude_q=q, elapsed_s=elapsed, autopilot=session.firmware.name, message=self._message,
                            results=tuple(compass_result(o) for o in session.outcomes), verified=verified)
        # --onboard: the coach and the maps follow the autopilot's own progress while it runs
        return status if self.onboard is None else self.onboard.overlay(status)

    def _publish(self) -> None:
        session = self.session
        assert session is not None
        status = self.status()
        for view in (*self.views, *self.session_views):
            view.update(status)
        advice = status.advice
        if advice is not None and advice is not self._last_advice:
            self._last_advice = advice
            for observer in self.advice_observers:
                observer(advice)

    def _on_transition(self, transition: ev.Transition) -> None:
        # a failure's reason is the "error:" line the command ends with: said there, once
        reason = "" if transition.new == State.FAILED.value else f" {transition.reason}"
        self.say(f"[{transition.old} → {transition.new}]{reason}")
        if self.session_views:
            status = self.status()
            for view in self.session_views:
                view.update(status)

    # -- review, upload, verify ----------------------------------------------------------------
    def _review(self) -> None:
        session = self.session
        assert session is not None
        if self.onboard is not None:
            self._review_onboard()
            return
        print(format_report(self._report(final=False)), file=self.out, flush=True)
        self._export()
        if session.plan is None:
            self.say("no compass passed the gate: nothing will be written to the vehicle "
                     "(--force overrides the gate, at your own risk)")
            session.handle(ev.ReviewDecision(False))
            return
        if self.options.yes:
            session.handle(ev.ReviewDecision(True))
            return
        if not self.options.flight and self._armed_now():
            # said before the question, so a yes is not met by a refusal
            self.say("the vehicle is ARMED: land and disarm it before answering yes; nothing is written "
                     "while it is armed")
        answer = self.prompt("Write these parameters to the vehicle?")
        if answer is None:
            self.say("not asking: no terminal. Re-run with --yes to upload unattended; nothing was written.")
            answer = False
        session.handle(ev.ReviewDecision(bool(answer)))

    def _armed_now(self) -> bool:
        """Whether the vehicle's next heartbeat (within 2 s) says armed; the write itself checks
        again (``upload.armed.refuse_if_armed``), this only warns before the question."""
        from gcs_magcal.upload.armed import vehicle_armed

        return self.link is not None and bool(vehicle_armed(self.link, timeout_s=2.0))

    def _review_onboard(self) -> None:
        """--onboard: keep the autopilot's result, upload ours (the normal gate / backup / verified
        write), or neither; the default is the one with the lower predicted heading error
        (``onboard_driver.choose_default``, its reason in the report); ``--yes`` takes it, no terminal means
        neither."""
        session, driver = self.session, self.onboard
        assert session is not None and driver is not None
        driver.update()
        report = self._report(final=False)
        print(format_report(report), file=self.out, flush=True)
        self._export()
        onboard_ok = driver.state == "finished" and all(
            (c.get("onboard") or {}).get("status") == "success" for c in report["compasses"])
        choices = tuple(c for c in CHOICES if (c != "onboard" or onboard_ok) and (c != "ours" or session.plan))
        driver.decision = choose_default(report["compasses"])
        default = driver.decision.choice if driver.decision.choice in choices else "cancel"
        if self.options.yes:
            choice: str | None = default
        else:
            choice = self.choose("Keep which calibration (onboard: the autopilot's, ours: upload our fit)?",
                                 choices, default)
            if choice is None:
                self.say("not asking: no terminal. Re-run with --yes to take the default; nothing was written.")
                choice = "cancel"
        driver.choice = choice
        self.say(f"keeping: {choice} (default {default}): {driver.decision.why}")
        if choice == "onboard":
            if not driver.accept():
                session.fail("the autopilot did not keep its own result", exit_code=int(ExitCode.UPLOAD))
                return
            session.handle(ev.ReviewDecision(False, "the pilot kept the autopilot's own result"))
        elif choice == "ours":
            driver.cancel("our fit is uploaded instead", restore=False)
            session.handle(ev.ReviewDecision(True))
        else:
            driver.cancel("the pilot kept neither result")
            session.handle(ev.ReviewDecision(False, "the pilot kept neither result; nothing was written"))

    def _finish_onboard(self) -> None:
        """Leave no onboard run going (Ctrl-C, an error, the end), then say whether the autopilot
        needs a reboot before it will arm and offer it (after a yes, only when disarmed)."""
        session = self.session
        if session is None or self.link is None or self._link_silent or getattr(self.link, "lost", False):
            return
        try:
            if self.onboard is not None:
                self.onboard.close("interrupted" if self._interrupted else "the session ended")
            started = self.onboard is not None and self.onboard.started
            if offer_reboot(self.link, session.onboard, say=self.say, prompt=self.prompt, started=started) \
                    and self.onboard is not None:
                self.onboard.rebooted = True
        except (GcsMagcalError, OSError) as err:
            self.say(f"WARNING: could not finish the onboard calibration cleanly ({err})")
        except KeyboardInterrupt:
            self._interrupted = True

    def _export(self) -> None:
        """Write the accepted plan to the export files asked for (before the yes/no, so declining
        the upload still leaves the files); a file that cannot be written is said, not fatal."""
        o = self.options
        if o.export_param is None and o.export_qgc is None:
            return
        session = self.session
        assert session is not None
        if session.plan is None:
            self.say("nothing exported: no compass passed the gate")
            return
        try:
            self._exported = export_plan(session.plan, param_path=o.export_param, qgc_path=o.export_qgc,
                                         target_system=self.link.target_system,
                                         target_component=self.link.target_component)
        except ExportError as err:
            self.say(f"WARNING: {err}; the session goes on without it")
            return
        say_exported(self.say, self._exported)

    def _upload(self) -> None:
        from gcs_magcal.upload.armed import VehicleArmedError
        from gcs_magcal.upload.writer import write_plan

        session = self.session
        assert session is not None
        if self.options.flight:
            from gcs_magcal.session.flight_live import FLIGHT_STREAM_RATES_HZ, wait_for_disarm

            # the check after the write un-applies COMPASS_MOT with the current (or the throttle);
            # replay --flight --upload has asked for no stream yet
            for name in ("SYS_STATUS", "VFR_HUD"):
                self.link.set_message_rate(*FLIGHT_STREAM_RATES_HZ[name])
        # the session's mapping may since have been bound to this vehicle's device ids (PX4 slots)
        self.link.firmware = session.firmware
        while True:
            if self.options.flight:
                wait_for_disarm(self.link, self.say)
            self.say("writing parameters …")
            try:
                report = write_plan(self.link, session.plan, url=self.options.url, progress=self.say)
                break
            except VehicleArmedError as err:
                if self.options.flight and err.armed:
                    # armed again between the disarm seen and the write's own check: nothing was
                    # written; --flight writes once the vehicle is disarmed, so it waits again
                    self.say("the vehicle is armed again: nothing was written")
                    continue
                if self._live_start_us is None:  # replay --upload: running it again is the way
                    raise
                # the samples are in the session tlog: no need to collect them again
                session.fail(str(err), f"land and disarm, then upload this session's result: gcs-magcal replay "
                                       f"{self.tlog} --upload {self.options.url}", int(err.exit_code))
                return
        self._write_report = report
        if report.interrupted:
            self._interrupted = True
        if not report.ok:
            session.fail(report.summary(), None, int(ExitCode.INTERRUPTED if report.interrupted else ExitCode.UPLOAD))
            if not report.rolled_back:
                self.say(report.state_table())
            return
        session.handle(ev.UploadFinished(True, report.summary(), report))

    def _verify(self) -> None:
        from gcs_magcal.upload.verify import expected_after, notices, still_note, verify_field

        session = self.session
        assert session is not None
        params = dict(session.params) | dict(session.plan.new_values)
        # what the firmware will hold (offsets only on old builds), not the fit as such
        expected, bounds = expected_after(session.firmware, params, session.outcomes)
        self.say(f"verifying: streaming the compasses for {self.options.verify_s:g} s …")
        try:
            checks = verify_field(self.link, params, expected, duration_s=self.options.verify_s,
                                  bounds=bounds)
        except KeyboardInterrupt:
            self._roll_back_after_write("interrupted during verification")
            return
        self._verify_checks = checks
        for check in checks:
            self.say(check.message)
        if (still := still_note(checks)) is not None:
            self.say(still)
        for note in notices(session.plan, session.firmware):
            self.say(f"note: {note}")
        ok = bool(checks) and all(c.ok for c in checks)
        backup = self._write_report.backup_path
        session.handle(ev.VerifyFinished(
            ok, "the corrected field is steady at the expected strength" if ok else
            "the new calibration is written but the corrected field did not verify (see above)", checks,
            hint=f"turn the vehicle away from metal and check again, or put the old values back: "
                 f"gcs-magcal restore {self.options.url} {backup}"))

    def _roll_back_after_write(self, why: str) -> None:
        """Put the backup back (Ctrl-C after a completed write: leave the vehicle as it was)."""
        from gcs_magcal.logs.param_file import read_param_file
        from gcs_magcal.upload.writer import restore_values

        session = self.session
        assert session is not None
        self._interrupted = True
        backup = self._write_report.backup_path
        self.say(f"{why}: writing the previous values back from {backup} …")
        report = restore_values(self.link, read_param_file(backup), url=self.options.url, progress=self.say)
        state = "the vehicle is as before" if report.ok else "the restore did not complete: " + report.summary()
        session.fail(f"{why}; {state}", None if report.ok else f"gcs-magcal restore URL {backup}",
                     int(ExitCode.INTERRUPTED))

    def _on_interrupt(self) -> None:
        session = self.session
        self._interrupted = True
        if session is None:
            return
        if session.state is State.VERIFY and self._write_report is not None:
            self._roll_back_after_write("interrupted")
            return
        session.fail("interrupted by Ctrl-C; nothing was written to the vehicle",
                     f"the samples are kept: gcs-magcal calibrate URL --resume {self.tlog}", int(ExitCode.INTERRUPTED))

    # -- the end -----------------------------------------------------------------------------
    def _close(self) -> None:
        if self.link is not None:
            try:
                if getattr(self.link, "lost", False) or self._link_silent:
                    self.say("the vehicle went silent, so the message rates asked for may stay raised "
                             "until it reboots")
                else:
                    self.link.restore_rates()
            except (GcsMagcalError, OSError):
                pass  # a vehicle we cannot reach keeps whatever rates it has; nothing else changed
            except KeyboardInterrupt:
                self._interrupted = True
            self.link.close()

    def _report(self, final: bool = True) -> dict[str, Any]:
        session = self.session
        assert session is not None
        truth = self.truth(session) if self.truth is not None else {}
        for outcome in session.outcomes:
            outcome.truth = truth.get(outcome.instance)
            if session.onboard.seen:  # --onboard: accepted or cancelled since the fit
                outcome.onboard = session.onboard.summary(session.firmware, session.params, outcome.instance)
        extra: dict[str, Any] = {"state": session.state.value, "source": self.options.url,
                                 "session_dir": str(self.folder), "tlog": str(self.tlog)}
        if self.options.resume is not None:
            extra["resumed_from"] = str(self.options.resume)
            extra["resumed_chain"] = [str(t) for t in self._chain]
        if self._exported:
            extra["exported"] = dict(self._exported)
        if self._write_report is not None:
            extra["upload"] = self._write_report.to_dict()
            extra["backup"] = str(self._write_report.backup_path)
        if self._verify_checks:
            extra["verify"] = [c.to_dict() for c in self._verify_checks]
        if session.failure is not None:
            extra["error"] = session.failure.reason
        if self.onboard is not None:
            extra["onboard_run"] = self.onboard.to_dict()
        if self._flight_entry is not None:
            extra["flight"] = self._flight_entry
        uploaded = self._write_report is not None and self._write_report.ok and not (
            session.state is State.FAILED and self._interrupted)
        verified = session.verify_result is not None and session.verify_result.ok
        return build_report(session.firmware.name, session.outcomes, field_ned_ut=session.field_ned_ut,
                            uploaded=uploaded if final else None, verified=verified if final else None,
                            extra=extra, firmware=session.firmware_info())

    def _result(self) -> SessionResult:
        session = self.session
        assert session is not None and self.folder is not None and self.tlog is not None
        report = self._report()
        write_report(self.folder, report)
        return SessionResult(session, report, self.folder, self.tlog, exit_code_for(session, report))

    def _warn_interrupted_uploads(self) -> None:
        from gcs_magcal.upload.journal import find_interrupted

        for upload in find_interrupted():
            self.say(f"WARNING: {upload.message}")


def say_exported(say: Callable[[str], None], exported: dict[str, str]) -> None:
    """Tell where the export files went."""
    kinds = {"param": "Mission Planner / MAVProxy .param", "qgc": "QGroundControl .params"}
    for kind, path in exported.items():
        say(f"exported the calibration as a {kinds[kind]} file: {path}")


def coach_factory_for(config: SessionConfig) -> Callable[[], Any]:
    """One Coach per compass; it asks for the coverage the gate needs (gcs_magcal.coach.coverage_need)."""
    from gcs_magcal.coach.tumble import Coach

    if config.heavy:
        return lambda: Coach("tilt", max_tilt_deg=config.max_tilt_deg)
    return lambda: Coach("full")


def exit_code_for(session: CalibrationSession, report: dict[str, Any]) -> int:
    """The command's exit code for a finished session (gcs_magcal.errors.ExitCode)."""
    if session.state is State.FAILED:
        failure = session.failure
        if failure is not None and failure.exit_code is not None:
            return int(failure.exit_code)
        if session.upload_result is not None or session.verify_result is not None:
            return int(ExitCode.REFUSED)  # verification failed
        return int(ExitCode.LINK)
    kept_onboard = (report.get("onboard_run") or {}).get("state") == "accepted"
    if report["compasses"] and not kept_onboard and not any(c["accepted"] for c in report["compasses"]):
        return int(ExitCode.REFUSED)
    return int(ExitCode.OK)

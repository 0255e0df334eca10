"""The calibration state machine: connect → read parameters → collect → fit → review → upload → verify.

Modelled on ArduPilot's CompassCalibrator: :meth:`CalibrationSession._go` is the one place that
changes state (and it refuses a transition the table :data:`TRANSITIONS` does not allow), and
:meth:`CalibrationSession.accept_sample` is the one place that decides whether a sample enters
the session. The machine is pure: it never touches a socket, a file or a screen. Events come in
through :meth:`CalibrationSession.handle` — from a live link, a replayed tlog or a DataFlash log
alike — and observers see every transition; the runner performs the slow actions a state asks
for (connect, read parameters, ask the pilot, upload, verify) and reports back with an event.

Every compass is tracked in parallel (:class:`CompassTrack`): its accepted raw samples, its
coverage map (which also thins the samples the fitter sees, for even weight over the sphere,
ArduPilot's ``accept_sample`` rule), a live fit refreshed once a second of *vehicle* time, and
the coach's advice. Collection ends when the coach says every selected compass is done, when
the pilot stops it, or when the recording ends; the final fit, the gate and the parameter plan
are then computed on entering FIT.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.errors import ExitCode
from gcs_magcal.report import CompassOutcome
from gcs_magcal.session import events as ev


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

#: int16 milligauss, the widest field any streamed magnetometer message can carry
_SATURATION_UT = 3276.7


@dataclass(frozen=True)
class SessionConfig:
    """Tunables of one session (defaults suit a hand-held vehicle)."""

    compasses: frozenset[int] | None = None  # stream indices to calibrate; None = every one present
    refit_interval_s: float = 1.0  # live fit for the coach, in vehicle time
    min_fit_samples: int = 40  # before this many kept samples a live fit is not tried
    live_fit: bool = True  # False for offline replay: fit once at the end
    force: bool = False  # gate refusals become warnings
    heavy: bool = False  # yaw and tilt only: fit relative to the current calibration (fit_from_current)
    max_tilt_deg: float = 30.0  # heavy: the most the vehicle can be tilted from level
    max_collect_s: float | None = None  # give up collecting after this much vehicle time
    sensor_noise_ut: float | None = None  # σ from a still period, when known (gate's residual check)
    compasses_seen: bool = False  # replay: ``compasses`` were seen streaming, so they exist whatever
    #                               the parameters say (a log without COMPASS_DEV_ID, say)


@dataclass
class CompassTrack:
    """One compass being calibrated."""

    instance: int
    device_id: int | None
    coverage: Any  # gcs_magcal.coverage.CoverageMap
    raw: list[NDArray[np.float64]] = field(default_factory=list)  # every accepted raw sample
    first_time_us: int | None = None
    last_time_us: int | None = None
    last_fit_time_us: int | None = None
    fit: Any = None  # latest FitResult (live or final)
    fit_error: str | None = None
    coach: Any = None  # gcs_magcal.coach.Coach of this compass (None: not coached)
    advice: Any = None  # latest coach Advice
    rejected: Counter = field(default_factory=Counter)

    @property
    def n_samples(self) -> int:
        return len(self.raw)

    @property
    def done(self) -> bool:
        return bool(self.advice is not None and self.advice.done)

    def rate_hz(self) -> float:
        if self.first_time_us is None or self.last_time_us is None or self.last_time_us <= self.first_time_us:
            return 0.0
        return (len(self.raw) - 1) / ((self.last_time_us - self.first_time_us) * 1e-6)


class CalibrationSession:
    """The state machine of one calibration (see module docstring)."""

    def __init__(self, firmware: Any, *, config: SessionConfig | None = None,
                 coach_factory: Callable[[], Any] | None = None,
                 field_ned_ut: NDArray[np.float64] | None = None) -> None:
        self.firmware = firmware
        self.config = config or SessionConfig()
        self.coach_factory = coach_factory  # one gcs_magcal.coach.Coach per compass; None = no coaching
        self.state = State.CONNECT
        self.params: dict[str, float] = {}
        self.tracks: dict[int, CompassTrack] = {}
        self.transitions: list[ev.Transition] = []
        self.observers: list[Callable[[ev.Transition], None]] = []
        self.attitude_q: NDArray[np.float64] | None = None
        self.position: tuple[float, float, float] | None = None
        self.field_ned_ut = field_ned_ut
        self.outcomes: list[CompassOutcome] = []
        self.plan: Any = None  # gcs_magcal.upload.plan.UploadPlan of the accepted compasses
        self.fits: dict[int, Any] = {}  # final FitResult per compass
        self.fit_errors: dict[int, str] = {}
        self.slot_warnings: dict[int, str] = {}  # compasses whose parameter slot is only assumed
        self.reported_device_ids: dict[int, int] = {}  # stream index → device id, as the vehicle said
        self.failure: ev.Failed | None = None
        self.upload_result: ev.UploadFinished | None = None
        self.verify_result: ev.VerifyFinished | None = None
        self.rejected: Counter = Counter()  # samples refused before reaching a track
        self.last_time_us: int | None = None
        self._collect_start_us: int | None = None

    # -- transitions (the one place) ---------------------------------------------------------
    def _go(self, new: State, reason: str) -> None:
        if new is not State.FAILED and new not in TRANSITIONS[self.state]:
            raise RuntimeError(f"session cannot go from {self.state.value} to {new.value}")
        if self.state in TERMINAL:
            raise RuntimeError(f"session already ended ({self.state.value})")
        transition = ev.Transition(self.state.value, new.value, reason)
        self.state = new
        self.transitions.append(transition)
        for observer in list(self.observers):
            observer(transition)
        if new is State.FIT:
            self._final_fit()

    def fail(self, reason: str, hint: str | None = None, exit_code: int | None = None) -> None:
        """Go to FAILED from any live state (Ctrl-C, a lost link, an error in an action)."""
        if self.state not in TERMINAL:
            self.failure = ev.Failed(reason, hint, exit_code)
            self._go(State.FAILED, reason)

    @property
    def ended(self) -> bool:
        return self.state in TERMINAL

    # -- events ------------------------------------------------------------------------------
    def handle(self, event: Any) -> None:
        """Feed one event; an event that means nothing in the current state is ignored."""
        if self.ended:
            return
        handler = self._HANDLERS.get(type(event))
        if handler is not None:
            handler(self, event)

    def _on_failed(self, event: ev.Failed) -> None:
        self.fail(event.reason, event.hint, event.exit_code)

    def _on_connected(self, event: ev.Connected) -> None:
        if self.state is State.CONNECT:
            self._go(State.READ_PARAMS, f"heard {event.autopilot} system {event.target_system}")

    def _on_params_read(self, event: ev.ParamsRead) -> None:
        if self.state is State.READ_PARAMS:
            self.params = dict(event.params)
            self._open_tracks()

    def _on_param(self, event: ev.ParamEvent) -> None:
        self.params[event.name] = float(event.value)

    def _on_sample_event(self, event: ev.SampleEvent) -> None:
        if self.state is State.COLLECT:
            self._on_sample(event.sample)

    def _on_attitude(self, event: ev.AttitudeEvent) -> None:
        self.attitude_q = np.asarray(event.q_wxyz, dtype=float)
        for track in self.tracks.values():
            if track.coach is not None:
                track.coach.observe_attitude(event.time_us, self.attitude_q)

    def _on_device_ids(self, event: ev.DeviceIdsEvent) -> None:
        self.reported_device_ids.update({int(k): int(v) for k, v in event.device_ids.items()})

    def _on_stop(self, event: ev.StopCollect) -> None:
        if self.state is State.COLLECT:
            self._go(State.FIT, event.reason)

    def _on_link_lost(self, event: ev.LinkLostEvent) -> None:
        if self.state is State.COLLECT:
            self.fail(f"the link to the vehicle was lost during collection ({event.reason})",
                      exit_code=ExitCode.LINK)

    def _on_review(self, event: ev.ReviewDecision) -> None:
        if self.state is not State.REVIEW:
            return
        if event.upload and self.plan is not None:
            self._go(State.UPLOAD, "the pilot said yes")
        else:
            self._go(State.DONE, "nothing to upload" if event.upload else "the pilot said no")

    def _on_upload(self, event: ev.UploadFinished) -> None:
        if self.state is not State.UPLOAD:
            return
        self.upload_result = event
        if event.ok:
            self._go(State.VERIFY, event.message or "parameters written and confirmed")
        else:
            self.fail(event.message or "the upload did not complete")

    def _on_verify(self, event: ev.VerifyFinished) -> None:
        if self.state is not State.VERIFY:
            return
        self.verify_result = event
        if event.ok:
            self._go(State.DONE, event.message or "verified")
        else:
            self.fail(event.message or "verification failed", event.hint, ExitCode.REFUSED)

    def feed(self, events: Iterable[Any]) -> None:
        for event in events:
            self.handle(event)
            if self.ended:
                break

    # -- parameters and compasses ------------------------------------------------------------
    def _open_tracks(self) -> None:
        from gcs_magcal.coverage import CoverageMap

        slots = {slot.stream_index: slot for slot in self.firmware.compass_slots(self.params)
                 if slot.present or self.config.compasses_seen}
        wanted = self.config.compasses
        if wanted is None:
            indices = list(slots)
        else:
            missing = sorted(set(wanted) - set(slots))
            if missing:
                self.fail(f"the vehicle has no compass {', '.join(map(str, missing))} "
                          f"(it reports {', '.join(map(str, sorted(slots))) or 'none'})",
                          hint="use --compass all, or one of the compasses listed", exit_code=ExitCode.USAGE)
                return
            indices = sorted(wanted)
        if not indices:
            self.fail("the vehicle reports no compass", hint="check COMPASS_ENABLE / the compass wiring, then reboot",
                      exit_code=ExitCode.INPUT)
            return
        for index in sorted(indices):
            slot = slots.get(index)
            coach = self.coach_factory() if self.coach_factory is not None else None
            self.tracks[index] = CompassTrack(index, getattr(slot, "device_id", None), CoverageMap(), coach=coach)
        self._go(State.COLLECT, f"calibrating compass {', '.join(map(str, sorted(self.tracks)))}")

    def _on_position(self, event: ev.PositionEvent) -> None:
        if self.position is None and np.isfinite([event.lat_deg, event.lon_deg]).all() \
                and (event.lat_deg, event.lon_deg) != (0.0, 0.0):
            from gcs_magcal.geomag import earth_field

            self.position = (event.lat_deg, event.lon_deg, event.alt_m)
            if self.field_ned_ut is None:
                self.field_ned_ut = earth_field(event.lat_deg, event.lon_deg, event.alt_m).ned_ut

    @property
    def expected_strength_ut(self) -> float | None:
        return None if self.field_ned_ut is None else float(np.linalg.norm(self.field_ned_ut))

    @property
    def inclination_deg(self) -> float:
        """Dip of the field below the horizon (IGRF at the vehicle; the fit's default when unknown)."""
        from gcs_magcal.fit import DEFAULT_INCLINATION_DEG

        if self.field_ned_ut is None:
            return DEFAULT_INCLINATION_DEG
        f = np.asarray(self.field_ned_ut, dtype=float)
        return float(np.degrees(np.arctan2(f[2], np.hypot(f[0], f[1]))))

    def coverage_need(self) -> Any:
        """The coverage the gate asks for (gcs_magcal.coverage_need): every orientation, or in
        heavy mode the sections a vehicle tilted at most ``max_tilt_deg`` can reach here — the
        same rule the coach's tilt mode follows."""
        from gcs_magcal.coverage_need import full_sphere, yaw_and_tilt

        if not self.config.heavy:
            return full_sphere()
        return yaw_and_tilt(self.field_ned_ut, self.config.max_tilt_deg)

    # -- samples (the one place that decides) ------------------------------------------------
    def accept_sample(self, sample: Any) -> bool:
        """Decide whether ``sample`` enters the session; count the reason when it does not.

        Refused: compasses not being calibrated; samples whose calibration in force is unknown
        (a replay before the first PARAM_VALUE — un-applying a guess would bias the fit); non-
        finite values; a reading at the int16 limit of the message (a saturated axis); and a
        repeat of the previous timestamp (a duplicated frame).
        """
        track = self.tracks.get(int(sample.instance))
        if track is None:
            self.rejected["not selected"] += 1
            return False
        raw = np.asarray(sample.raw_ut, dtype=float).reshape(3)
        reason = None
        if not sample.calibration_known:
            reason = "calibration in force unknown"
        elif not np.all(np.isfinite(raw)):
            reason = "not finite"
        elif np.any(np.abs(np.asarray(sample.streamed_ut, dtype=float)) >= _SATURATION_UT):
            reason = "saturated"
        elif track.last_time_us is not None and int(sample.time_us) == track.last_time_us:
            reason = "duplicate"
        if reason is not None:
            track.rejected[reason] += 1
            return False
        track.raw.append(raw)
        if track.first_time_us is None:
            track.first_time_us = int(sample.time_us)
        track.last_time_us = int(sample.time_us)
        track.coverage.add(raw)
        if track.coach is not None:
            track.coach.observe_sample(int(sample.time_us), raw, track.coverage, streamed_ut=sample.streamed_ut)
        return True

    def _on_sample(self, sample: Any) -> None:
        if not self.accept_sample(sample):
            return
        now = int(sample.time_us)
        self.last_time_us = now
        if self._collect_start_us is None:
            self._collect_start_us = now
        track = self.tracks[int(sample.instance)]
        since_fit_us = None if track.last_fit_time_us is None else now - track.last_fit_time_us
        # a negative interval: the vehicle rebooted, or a resumed session's clock started again
        if self.config.live_fit and (since_fit_us is None or since_fit_us < 0
                                     or since_fit_us >= self.config.refit_interval_s * 1e6):
            track.last_fit_time_us = now
            self._live_fit(track)
            if self.coach_factory is not None and all(t.done for t in self.tracks.values()):
                self._go(State.FIT, "the coach says every compass is covered")
                return
        limit = self.config.max_collect_s
        if limit is not None and now - self._collect_start_us > limit * 1e6:
            self._go(State.FIT, f"collection time limit of {limit:g} s reached")

    # -- fitting -----------------------------------------------------------------------------
    def _fit(self, track: CompassTrack) -> Any:
        """Fit one compass on its coverage-thinned samples (raises the fit's FitError).

        The field strength and inclination are IGRF's at the vehicle when its position is known
        (the inclination sets the predicted heading error the coach's completion waits on).

        Heavy (yaw and tilt): the fit's own model selection decides what the samples determine,
        relative to the calibration in force, which keeps the rest (``fit_from_current``).
        """
        from gcs_magcal.firmware import FirmwareError
        from gcs_magcal.fit import fit, fit_from_current

        samples = track.coverage.kept_ut
        if not self.config.heavy:
            return fit(samples, field_strength=self.expected_strength_ut, model="auto",
                       inclination_deg=self.inclination_deg)
        try:
            current = self.current_calibration(track.instance)
        except (KeyError, ValueError, FirmwareError):  # nothing known in force: keep the identity
            current = Calibration(np.zeros(3), np.eye(3), self.expected_strength_ut or 1.0)
        return fit_from_current(samples, current, self.expected_strength_ut, model="auto",
                                inclination_deg=self.inclination_deg)

    def _live_fit(self, track: CompassTrack) -> None:
        from gcs_magcal.fit import FitError

        if track.coverage.n_kept >= self.config.min_fit_samples:
            try:
                track.fit = self._fit(track)
                track.fit_error = None
                track.coverage.recentre(track.fit.calibration)
            except FitError as err:
                track.fit_error = str(err)
            except (ValueError, np.linalg.LinAlgError) as err:  # an early, degenerate sample set
                track.fit_error = f"fit not possible yet ({err})"
        if track.coach is not None:
            track.advice = track.coach.advise(track.coverage, track.fit, self.attitude_q, self.field_ned_ut,
                                              now_us=track.last_time_us)

    def current_calibration(self, instance: int) -> Calibration:
        return self.firmware.current_calibration(self.params, instance)

    def _bind_slots(self) -> None:
        """Tie each compass to its parameter slot by device id, learnt from the samples if need be.

        PX4 keeps a sensor's calibration in the CAL_MAGk whose CAL_MAGk_ID is its device id, and
        SCALED_IMU* carry no device id, so until bound the slot is only assumed from the stream
        index. The vehicle may have said (MAG_CAL_REPORT, :class:`~.events.DeviceIdsEvent`);
        otherwise, with every compass's samples in hand, the firmware can tell which slot's
        calibration in force makes which sensor's readings a sphere (``match_slots``). The bound
        mapping is then used for the gate, the plan and the upload. Firmwares whose slots are known
        need nothing.
        """
        match = getattr(self.firmware, "match_slots", None)
        slots = {s.stream_index: s for s in self.firmware.compass_slots(self.params)}
        assumed = [i for i in self.tracks if i in slots and slots[i].slot_assumed]
        if match is None or not assumed:
            return
        ids = {i: d for i, d in self.reported_device_ids.items() if i in self.tracks}
        if not set(assumed) <= set(ids):
            ids = match({i: np.asarray(t.raw).reshape(-1, 3) for i, t in self.tracks.items()}, self.params) | ids
        if ids:
            self.firmware = self.firmware.with_device_ids(ids)
            for index, device_id in ids.items():
                if index in self.tracks:
                    self.tracks[index].device_id = int(device_id)
            self.slot_warnings = {}
        else:
            self.slot_warnings = {i: f"the parameter slot of compass {i} is assumed from its stream index: the "
                                     f"vehicle does not say which sensor it is and the data could not tell"
                                  for i in assumed}

    def _final_fit(self) -> None:
        from gcs_magcal.fit import FitError

        self._bind_slots()
        self.fits, self.fit_errors = {}, {}
        for index, track in sorted(self.tracks.items()):
            try:
                result = self._fit(track)
            except FitError as err:
                self.fit_errors[index] = str(err)
                continue
            except (ValueError, np.linalg.LinAlgError) as err:
                self.fit_errors[index] = f"the samples cannot be fitted ({err})"
                continue
            track.fit = result
            track.coverage.recentre(result.calibration)  # coverage is judged on the corrected sphere
            self.fits[index] = result
        self._judge()
        n_ok = sum(o.accepted for o in self.outcomes)
        self._go(State.REVIEW, f"{n_ok} of {len(self.outcomes)} compasses passed the gate")

    def _judge(self, device_ids: Mapping[int, int | None] | None = None) -> None:
        """Gate every fit against ``self.params`` and make the plan of the accepted ones.

        ``device_ids`` (stream index → id) are the compasses of the vehicle the plan is for, when
        it is not the one the samples came from (replay --upload): a different id refuses.
        """
        from gcs_magcal.gate import evaluate
        from gcs_magcal.upload.plan import make_plan

        outcomes = []
        accepted: dict[int, Calibration] = {}
        need = self.coverage_need()
        for index, track in sorted(self.tracks.items()):
            outcome = CompassOutcome(index, track.device_id, track.coverage.kept_ut, track.coverage.fraction,
                                     received=track.n_samples)
            outcomes.append(outcome)
            try:
                outcome.current = self.current_calibration(index)
            except (KeyError, ValueError):
                outcome.current = None
            result = self.fits.get(index)
            if result is None:
                outcome.fit_error = self.fit_errors.get(index, "no fit")
                outcome.reasons = [outcome.fit_error]
                continue
            outcome.fit = result
            decision = evaluate(result, outcome.raw_ut, firmware=self.firmware, params=self.params,
                                stream_index=index, coverage_fraction=outcome.coverage,
                                coverage_need=need, coverage_mask=track.coverage.mask,
                                expected_strength_ut=self.expected_strength_ut,
                                sensor_noise_ut=self.config.sensor_noise_ut, current=outcome.current,
                                force=self.config.force)
            outcome.accepted = decision.accepted
            outcome.reasons = list(decision.reasons)
            outcome.warnings = list(decision.warnings) + ([self.slot_warnings[index]]
                                                          if index in self.slot_warnings else [])
            if self.config.heavy:
                outcome.warnings.append(_kept_note(result))
            target_id = None if device_ids is None else device_ids.get(index)
            if device_ids is not None and (target_id is None or (track.device_id and target_id != track.device_id)):
                outcome.accepted = False
                outcome.reasons.append(f"the vehicle's compass {index} is device {target_id}, but the samples are "
                                       f"from device {track.device_id}: this calibration belongs to another compass")
            single = make_plan(self.firmware, self.params, {index: result.calibration})
            outcome.params = dict(single.new_values)
            outcome.old_params = {k: v for k, v in single.old_values.items() if v is not None}
            if outcome.accepted:
                accepted[index] = result.calibration
        self.outcomes = outcomes
        self.plan = make_plan(self.firmware, self.params, accepted) if accepted else None

    def retarget(self, params: Mapping[str, float]) -> None:
        """In REVIEW: judge and plan the fits again for another vehicle's parameters (replay --upload)."""
        if self.state is not State.REVIEW:
            raise RuntimeError("only a reviewed session can be retargeted")
        self.params = dict(params)
        ids = {slot.stream_index: slot.device_id for slot in self.firmware.compass_slots(self.params)}
        self._judge(device_ids=ids)

    # -- observation ---------------------------------------------------------------------------
    def lead_advice(self) -> Any:
        """The advice to show the pilot: the least advanced compass not yet done (coach.most_needed)."""
        from gcs_magcal.coach import most_needed

        advices = [t.advice for t in self.tracks.values() if t.advice is not None]
        return most_needed(advices) if advices else None

    _HANDLERS: ClassVar[dict[type, Callable[[CalibrationSession, Any], None]]] = {
        ev.Failed: _on_failed, ev.Connected: _on_connected, ev.ParamsRead: _on_params_read,
        ev.ParamEvent: _on_param, ev.SampleEvent: _on_sample_event, ev.AttitudeEvent: _on_attitude,
        ev.PositionEvent: _on_position, ev.StopCollect: _on_stop,
        ev.LinkLostEvent: _on_link_lost, ev.ReviewDecision: _on_review, ev.UploadFinished: _on_upload,
        ev.VerifyFinished: _on_verify, ev.DeviceIdsEvent: _on_device_ids,
    }


def _kept_note(result: Any) -> str:
    """Heavy mode: which parameters the samples determined and which the current calibration keeps."""
    kept = tuple(getattr(result, "kept_parameters", ()))
    held = " with the field strength held at IGRF's" if getattr(result, "radius_held", False) else ""
    if not kept:
        return f"yaw-and-tilt: the samples determined every parameter (model {result.model}{held}); nothing kept"
    return (f"yaw-and-tilt: the samples determined model {result.model}{held}; kept from the current "
            f"calibration: {', '.join(kept)}")

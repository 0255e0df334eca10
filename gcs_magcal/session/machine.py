"""The calibration state machine: connect → read parameters → collect → fit → review → upload → verify.

Modelled on ArduPilot's CompassCalibrator: :meth:`CalibrationSession._go` is the one place that
changes state (and it refuses a transition the table :data:`TRANSITIONS` does not allow), and
:meth:`CalibrationSession.accept_readings` is the one place that decides whether a sample enters
the session (a live reading is a batch of one, a recording's stretch a batch of thousands).
The machine is pure: it never touches a socket, a file or a screen. Events come in
through :meth:`CalibrationSession.handle` — from a live link, a replayed tlog or a DataFlash log
alike — and observers see every transition; the runner performs the slow actions a state asks
for (connect, read parameters, ask the pilot, upload, verify) and reports back with an event.

Every compass is tracked in parallel (:class:`CompassTrack`): its accepted raw samples, its
coverage map (which also thins the samples the fitter sees, for even weight over the sphere,
ArduPilot's ``accept_sample`` rule), a live fit refreshed when the samples bring something new
(at most once a second of *vehicle* time: :meth:`CalibrationSession._fit_due`), and the coach's
advice, every second. Collection ends when the coach says every selected compass is done, when
the pilot stops it, or when the recording ends; the final fit, the gate and the parameter plan
are then computed on entering FIT.

The states and their table are in :mod:`.states`, what is kept per compass in :mod:`.tracks`;
the rules of the modes live beside the machine, which calls them: :mod:`.heavy` (yaw and tilt
only), :mod:`.onboard` (the autopilot's own calibrator alongside), :mod:`.flight` (the flight
fit, through ``final_judge``) and :mod:`.mounts` (the mount in force and its check).
"""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from gcs_magcal import events as ev
from gcs_magcal.calibration import Calibration
from gcs_magcal.errors import ExitCode
from gcs_magcal.logs.summary import is_simulator_param
from gcs_magcal.report import CompassOutcome
from gcs_magcal.session import onboard as onboard_mode
from gcs_magcal.session.heavy import aided_fit, kept_note
from gcs_magcal.session.mounts import apply_rotation_check, check_rotations, follow_mounts
from gcs_magcal.session.states import TERMINAL, TRANSITIONS, State
from gcs_magcal.session.tracks import AttitudeLog, CompassTrack

#: int16 milligauss, the widest field any streamed magnetometer message can carry
_SATURATION_UT = 3276.7
#: sections lit before the live fit tries the soft iron (a third of the sphere; the coach judges the
#: field strength from the same point on)
_ELLIPSOID_MIN_SECTIONS = 24
#: a new estimate moving the samples' directions less than this keeps the live fit's earlier sections
_REBIN_DEG = 2.0


def _moved_deg(coverage: Any, before: Calibration, after: Calibration) -> float:
    """Largest angle (°) between the directions of the coverage's kept samples under two estimates."""
    kept = coverage.kept_ut
    if not len(kept):
        return 0.0
    a, b = before.correct(kept), after.correct(kept)
    cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return float(np.degrees(np.arccos(np.clip(np.nanmin(cos), -1.0, 1.0))))


@dataclass(frozen=True)
class SessionConfig:
    """Tunables of one session (defaults suit a hand-held vehicle)."""

    compasses: frozenset[int] | None = None  # stream indices to calibrate; None = every one present
    refit_interval_s: float = 1.0  # live fit for the coach, in vehicle time
    min_fit_samples: int = 40  # before this many kept samples a live fit is not tried
    live_fit_max_samples: int = 3000  # the live fit's share of the accepted samples (CPU)
    final_fit_max_samples: int = 10_000  # the final fit's: every sample of a tumble; of a 2-hour log an evenly
    #                                      spread subset (its model error, not the sample count, bounds it)
    live_fit: bool = True  # False for offline replay: fit once at the end
    force: bool = False  # gate refusals become warnings
    heavy: bool = False  # yaw and tilt only: fit relative to the current calibration (fit_from_current)
    max_tilt_deg: float = 30.0  # heavy: the most the vehicle can be tilted from level
    max_collect_s: float | None = None  # give up collecting after this much vehicle time
    sensor_noise_ut: float | None = None  # σ from a still period, when known (gate's residual check)
    onboard: bool = False  # calibrate --onboard: collecting also waits for the autopilot's calibrator
    compasses_seen: bool = False  # replay: ``compasses`` were seen streaming, so they exist whatever
    #                               the parameters say (a log without COMPASS_DEV_ID, say)
    silent_after_s: float = 5.0  # vehicle time with readings from others before a compass that sent
    #                              none is called silent (left out, never holds the session open)


class CalibrationSession:
    """The state machine of one calibration (see module docstring)."""

    def __init__(self, firmware: Any, *, config: SessionConfig | None = None,
                 coach_factory: Callable[[], Any] | None = None,
                 field_ned_ut: NDArray[np.float64] | None = None) -> None:
        self.firmware = firmware
        self.config = config or SessionConfig()
        self.coach_factory = coach_factory  # one gcs_magcal.coach.tumble.Coach per compass; None = no coaching
        self.state = State.CONNECT
        self.params: dict[str, float] = {}
        self.tracks: dict[int, CompassTrack] = {}
        self.transitions: list[ev.Transition] = []
        self.observers: list[Callable[[ev.Transition], None]] = []
        self.attitude_q: NDArray[np.float64] | None = None
        self.attitude_log = AttitudeLog()  # (vehicle µs, q) for the rotation check
        self.rotation_checks: dict[int, Any] = {}  # gcs_magcal.checks.rotation.RotationCheck per compass
        self.position: tuple[float, float, float] | None = None
        self.altitude_range_m: tuple[float, float] | None = None  # lowest, highest position seen
        self.field_ned_ut = field_ned_ut
        self.outcomes: list[CompassOutcome] = []
        self.plan: Any = None  # gcs_magcal.upload.plan.UploadPlan of the accepted compasses
        self.fits: dict[int, Any] = {}  # final FitResult per compass
        self.fit_errors: dict[int, str] = {}
        self.slot_warnings: dict[int, str] = {}  # compasses whose parameter slot is only assumed
        self.reported_device_ids: dict[int, int] = {}  # stream index → device id, as the vehicle said
        self.params_complete = False  # the vehicle's whole parameter list was received (ParamsRead)
        self.firmware_version = {"name": "", "version": ""}  # as the vehicle said (FirmwareVersionEvent)
        from gcs_magcal.firmware.mounts import MountLog
        from gcs_magcal.firmware.onboard import OnboardLog  # (firmware.onboard makes session events)

        self.onboard = OnboardLog()  # the autopilot's own calibrator, as seen on the link
        self.mounts = MountLog(onboard=self.onboard)  # mount changes mid-log, evidence on external compasses
        self.covered_at_us: int | None = None  # --onboard: when the coach was satisfied, still waiting
        #: replaces the final fit, rotation check and gate on entering FIT (calibrate --flight:
        #: session.flight.calibrate_from_state); it fills ``outcomes`` and ``plan``
        self.final_judge: Callable[[CalibrationSession], None] | None = None
        #: replay --flight: re-judges the flight fits for another vehicle in :meth:`retarget`
        self.rejudge: Callable[[CalibrationSession, Mapping[int, int | None]], None] | None = None
        self.failure: ev.Failed | None = None
        self.upload_result: ev.UploadFinished | None = None
        self.verify_result: ev.VerifyFinished | None = None
        self.rejected: Counter = Counter()  # samples refused before reaching a track
        self.last_time_us: int | None = None
        self._collect_start_us: int | None = None
        self._first_reading_us: int | None = None  # vehicle time of the first reading of any compass
        self._silence_decided = False
        self._param_changes = 0  # ParamEvents seen (heavy mode's live fit depends on the calibration in force)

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
            # a SITL vehicle also lists its simulator's truth (SIM_*): never the session's to read
            self.params = {k: v for k, v in event.params.items() if not is_simulator_param(k)}
            self.params_complete = bool(event.complete)
            # a complete list tells which calibration parameters this firmware generation has:
            # one it lacks takes its identity default (for the decoder too, which gets this firmware)
            self.firmware = self.firmware.for_vehicle(self.params, complete=self.params_complete)
            self._open_tracks()
            follow_mounts(self)

    def _on_param(self, event: ev.ParamEvent) -> None:
        if is_simulator_param(event.name):
            return
        self.mounts.observe_param(self.firmware, self.params, event.name, float(event.value), self.last_time_us)
        self.params[event.name] = float(event.value)
        self._param_changes += 1
        if self.tracks and ("ORIENT" in event.name or event.name.endswith("_ROT") or "EXTERN" in event.name):
            follow_mounts(self)

    def _on_sample_event(self, event: ev.SampleEvent) -> None:
        if self.state is State.COLLECT:
            self._on_sample(event.sample)

    def _on_attitude(self, event: ev.AttitudeEvent) -> None:
        self.attitude_q = np.asarray(event.q_wxyz, dtype=float)
        self.attitude_log.append(int(event.time_us), self.attitude_q)
        for track in self.tracks.values():
            if track.coach is not None:
                track.coach.observe_attitude(event.time_us, self.attitude_q)

    def _on_device_ids(self, event: ev.DeviceIdsEvent) -> None:
        self.reported_device_ids.update({int(k): int(v) for k, v in event.device_ids.items()})

    def _on_firmware_version(self, event: ev.FirmwareVersionEvent) -> None:
        for key in ("name", "version"):
            if getattr(event, key):
                self.firmware_version[key] = getattr(event, key)

    def _on_onboard(self, event: ev.OnboardEvent) -> None:
        self.onboard.handle(event)
        if self.state is State.COLLECT and (reason := onboard_mode.end_of_collection(self)) is not None:
            self._go(State.FIT, reason)

    def firmware_info(self) -> dict[str, Any]:
        """The report's top-level ``firmware``: the name and version the vehicle said (the
        autopilot family when it said none) and whether its whole parameter list was read."""
        return {"name": self.firmware_version["name"] or self.firmware.name,
                "version": self.firmware_version["version"] or None, "complete_param_list": self.params_complete}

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
            self._go(State.DONE, event.reason or ("nothing to upload" if event.upload else "the pilot said no"))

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
        from gcs_magcal.coach.coverage import CoverageMap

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
            label = slot.label() if slot is not None else f"compass {index}"
            self.tracks[index] = CompassTrack(index, getattr(slot, "device_id", None), CoverageMap(), coach=coach,
                                              label=label)
        self._go(State.COLLECT, f"calibrating compass {', '.join(map(str, sorted(self.tracks)))}")

    def _note_altitudes(self, alt_m: Any) -> None:
        """Widen :attr:`altitude_range_m` (a flight climbs: replay points to ``--flight``)."""
        alt = np.asarray(alt_m, dtype=float)
        alt = alt[np.isfinite(alt)]
        if len(alt):
            low, high = self.altitude_range_m or (float(alt[0]), float(alt[0]))
            self.altitude_range_m = (min(low, float(alt.min())), max(high, float(alt.max())))

    def _on_position(self, event: ev.PositionEvent, noted: bool = False) -> None:
        if not noted and (event.lat_deg, event.lon_deg) != (0.0, 0.0):
            self._note_altitudes([event.alt_m])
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
        """The coverage the gate asks for (gcs_magcal.coach.coverage_need): every orientation, or in
        heavy mode the sections a vehicle tilted at most ``max_tilt_deg`` can reach here — the
        same rule the coach's tilt mode follows. PX4 ``--onboard``: the six sides its calibrator has
        the pilot hold, each turned about the vertical (``coverage_need.six_sides``), unless that
        run failed and our coach took over: then what our coach asks for, the whole sphere (the
        six sides' sections are not a part of it the coach aims at)."""
        from gcs_magcal.coach.coverage_need import full_sphere, six_sides, yaw_and_tilt

        if self.config.heavy:
            return yaw_and_tilt(self.field_ned_ut, self.config.max_tilt_deg)
        ours_took_over = self.coach_factory is not None and onboard_mode.failed(self)
        if self.config.onboard and self.firmware.name == "px4" and not ours_took_over:
            return six_sides(self.field_ned_ut)
        return full_sphere()

    # -- samples (the one place that decides) ------------------------------------------------
    def accept_sample(self, sample: Any) -> bool:
        """Whether one reading (a ``Sample``) enters the session: :meth:`accept_readings` with one row."""
        return self.accept_readings(np.array([int(sample.instance)]), np.array([int(sample.time_us)]),
                                    np.asarray(sample.raw_ut, dtype=float).reshape(1, 3),
                                    np.asarray(sample.streamed_ut, dtype=float).reshape(1, 3),
                                    np.array([bool(sample.calibration_known)])) == 1

    def accept_samples(self, batch: ev.SampleBatch, rows: NDArray[np.int64]) -> int:
        """:meth:`accept_readings` for the samples ``rows`` of a recording's batch."""
        return self.accept_readings(batch.instance[rows], batch.time_us[rows], batch.raw_ut[rows],
                                    batch.streamed_ut[rows], batch.known[rows])

    def accept_readings(self, instance: NDArray[np.int64], time_us: NDArray[np.int64], raw_ut: NDArray[np.float64],
                        streamed_ut: NDArray[np.float64], known: NDArray[np.bool_]) -> int:
        """Decide which readings, in arrival order, enter the session; count the reason of each
        one that does not (the one place that decides: a live reading is a batch of one).

        Refused, each under the first rule that applies: compasses not being calibrated; samples
        whose calibration in force is unknown (a replay before the first PARAM_VALUE — un-applying
        a guess would bias the fit); non-finite values; a reading at the int16 limit of the
        message (a saturated axis); and a repeat of the previous candidate's timestamp (a
        duplicated frame: within a run of equal stamps the first is taken and becomes the track's
        last time, so the rule reduces to comparing neighbours). Returns how many were taken.
        """
        n_accepted = 0
        first_row = last_row = None  # of the earliest and latest reading taken
        # the rules that look at one reading, for all at once (a sum is finite only if every
        # component is; a non-finite reading is never counted as saturated)
        finite_all = np.isfinite(raw_ut.sum(axis=1))
        saturated_all = (np.abs(streamed_ut) >= _SATURATION_UT).any(axis=1)
        rows = np.arange(len(instance))
        first = int(instance[0]) if len(instance) else 0
        if len(instance) == 1 or (len(instance) and (instance == first).all()):
            groups: list[tuple[int, Any]] = [(first, slice(None))]  # one compass (every live reading): no split
        else:
            groups = [(int(i), rows[instance == i]) for i in np.unique(instance).tolist()]
        for index, sel in groups:
            track = self.tracks.get(index)
            if track is None:
                self.rejected["not selected"] += len(rows[sel])
                continue
            track.silent = False  # it speaks after all (a late start)
            known_m, finite, saturated = known[sel], finite_all[sel], saturated_all[sel]
            ok = known_m & finite & ~saturated
            times = time_us[sel][ok]
            previous = np.empty_like(times)
            if len(times):
                previous[0] = times[0] - 1 if track.last_time_us is None else track.last_time_us
                previous[1:] = times[:-1]
            duplicate = times == previous
            if len(ok) - int(np.count_nonzero(ok)) or duplicate.any():
                for reason, count in (("calibration in force unknown", len(known_m) - np.count_nonzero(known_m)),
                                      ("not finite", np.count_nonzero(known_m & ~finite)),
                                      ("saturated", np.count_nonzero(known_m & finite & saturated)),
                                      ("duplicate", np.count_nonzero(duplicate))):
                    if count:
                        track.rejected[reason] += int(count)
            taken = rows[sel][ok][~duplicate]
            if not len(taken):
                continue
            accepted, stamps = raw_ut[taken], times[~duplicate]
            track.raw.extend(accepted)
            track.times_us.extend(stamps)
            if track.first_time_us is None:
                track.first_time_us = int(stamps[0])
            track.last_time_us = int(stamps[-1])
            if len(accepted) == 1:  # live: judged now, as the coach reads the map right after
                track.coverage.add(accepted[0])
            else:  # a recording: queued, judged in big blocks before anything reads the map
                track.coverage.offer(accepted)
            if track.coach is not None:
                for row, stamp in zip(taken.tolist(), stamps.tolist(), strict=True):
                    track.coach.observe_sample(stamp, raw_ut[row], track.coverage, streamed_ut=streamed_ut[row])
            n_accepted += len(accepted)
            first_row = int(taken[0]) if first_row is None else min(first_row, int(taken[0]))
            last_row = int(taken[-1]) if last_row is None else max(last_row, int(taken[-1]))
        if last_row is not None:  # the session's clock follows the accepted samples
            self.last_time_us = int(time_us[last_row])
            if self._collect_start_us is None:
                self._collect_start_us = int(time_us[first_row])
        return n_accepted

    def _watch_silence(self, time_us: int) -> None:
        """Call a compass silent once the others have streamed ``silent_after_s`` of vehicle time
        and it has sent nothing (PX4 SITL: CAL_MAG1 holds an id, but SIH has one magnetometer).
        Decided once; a compass that speaks later is taken back (:meth:`accept_sample`)."""
        if self._silence_decided:
            return
        if self._first_reading_us is None or time_us < self._first_reading_us:  # first, or the clock restarted
            self._first_reading_us = time_us
        elif time_us - self._first_reading_us >= self.config.silent_after_s * 1e6:
            self._silence_decided = True
            for track in self.tracks.values():
                track.silent = track.n_readings == 0

    def silent_compasses(self) -> list[CompassTrack]:
        """The compasses called silent so far (no reading arrived), in stream order."""
        return [t for _, t in sorted(self.tracks.items()) if t.silent]

    def _on_sample(self, sample: Any) -> None:
        if not self._silence_decided:  # readings of any compass count as the vehicle's time passing
            self._watch_silence(int(sample.time_us))
            if self._silence_decided and all(t.silent for t in self.tracks.values()):
                self._go(State.FIT, "no compass being calibrated sends readings")
                return
        if not self.accept_sample(sample):
            return
        now = int(sample.time_us)
        track = self.tracks[int(sample.instance)]
        since_fit_us = None if track.last_fit_time_us is None else now - track.last_fit_time_us
        # a negative interval: the vehicle rebooted, or a resumed session's clock started again
        if self.config.live_fit and (since_fit_us is None or since_fit_us < 0
                                     or since_fit_us >= self.config.refit_interval_s * 1e6):
            track.last_fit_time_us = now
            self._live_fit(track)
            speaking = [t for t in self.tracks.values() if not t.silent]
            if self.coach_factory is not None and speaking and all(t.done for t in speaking):
                if onboard_mode.pending(self):
                    self.covered_at_us = self.covered_at_us or now  # wait for the autopilot's own result
                else:
                    self._go(State.FIT, "the coach says every compass is covered")
                    return
        limit = self.config.max_collect_s
        if limit is not None and now - self._collect_start_us > limit * 1e6:
            self._go(State.FIT, f"collection time limit of {limit:g} s reached")

    def _on_batch(self, batch: ev.SampleBatch) -> None:
        """A recording's stretch in bulk (:class:`~.events.SampleBatch`): the same as its events
        one by one. Offline (no live fit, no coach, no time limit) the samples are judged in bulk
        by :meth:`accept_samples`; otherwise they go one by one through :meth:`_on_sample`."""
        if (self.state is not State.COLLECT or self.config.live_fit or self.config.max_collect_s is not None
                or any(t.coach is not None for t in self.tracks.values())):
            for event in batch.events():
                self.handle(event)
            return
        done = done_attitudes = 0  # samples and attitudes already handled one by one
        if not self._silence_decided:  # the first seconds only: one by one until silence is decided
            for event in batch.events():
                self.handle(event)
                done += isinstance(event, ev.SampleEvent)
                done_attitudes += isinstance(event, ev.AttitudeEvent)
                if self._silence_decided or self.state is not State.COLLECT:
                    break
            if self.state is not State.COLLECT:
                return
        self.accept_samples(batch, np.arange(done, len(batch.time_us)))
        if len(batch.attitude_q) > done_attitudes:
            self.attitude_log.extend(batch.attitude_time_us[done_attitudes:], batch.attitude_q[done_attitudes:])
            self.attitude_q = np.asarray(batch.attitude_q[-1], dtype=float)
        fixed = batch.position[np.any(batch.position[:, :2] != 0.0, axis=1)] if len(batch.position) else []
        if len(fixed):
            self._note_altitudes(fixed[:, 2])
        if self.position is None:  # the first fix sets the field; the others only widen the altitudes
            for lat, lon, alt in batch.position.tolist():
                self._on_position(ev.PositionEvent(lat, lon, alt), noted=True)
                if self.position is not None:
                    break

    # -- fitting -----------------------------------------------------------------------------
    def fit_samples(self, track: CompassTrack, max_rows: int | None = None, *,
                    live: bool = False) -> NDArray[np.float64]:
        """The samples a fit of ``track`` is made on: every accepted sample, de-duplicated, evenly
        spread (:func:`~gcs_magcal.coach.coverage.even_rows`, at most ``max_rows``; ``live``: the
        sections as :meth:`_sections` keeps them between live fits).

        Not the coverage-thinned set: thinning at the onboard spacing keeps a few hundred of
        thousands, and the fit's variance falls as 1/N. A reading equal to the one before is the
        same measurement sent again (ArduPilot's RAW_IMU at 20 Hz repeats its 10 Hz compass read,
        ardupilot-sitl README "Duplicate samples"): counted twice, it would claim a certainty the
        data do not hold.
        """
        from gcs_magcal.coach.coverage import even_rows
        from gcs_magcal.fit import FitError, fit
        from gcs_magcal.fit.averaging import undo_averaging_shrink
        from gcs_magcal.session.flight import averages_readings

        raw = track.raw[:]
        if track.coverage.calibration is None and not self.config.heavy:
            # no live fit placed the sphere (an offline replay): raw directions are skewed by the
            # hard iron, so judge evenness on the thinned set's fit (it is small and cheap)
            with contextlib.suppress(FitError, ValueError, np.linalg.LinAlgError):  # the real fit says why
                track.coverage.recentre(fit(track.coverage.kept_ut, field_strength=self.expected_strength_ut)
                                        .calibration)
        sections = self._sections(track, raw, exact=not live)
        times = track.times_us[:] if len(track.times_us) == len(raw) else None
        if len(raw) > 1:
            new = np.r_[True, np.any(raw[1:] != raw[:-1], axis=1)]
            raw, sections = raw[new], sections[new]
            times = None if times is None else times[new]
        if times is not None and track.coverage.calibration is not None and averages_readings(self.firmware.name):
            # a turning vehicle's averaged values are short (fit.averaging): lengthened back
            raw = undo_averaging_shrink(raw, times * 1e-6, track.coverage.calibration.offset)
        return raw[even_rows(sections, max_rows=max_rows)]

    @staticmethod
    def _sections(track: CompassTrack, raw: NDArray[np.float64], *, exact: bool) -> NDArray[np.int64]:
        """The section of every accepted sample ``raw`` with the coverage's estimate. A live fit
        bins only the samples that arrived since the one before while the estimate has moved by
        less than :data:`_REBIN_DEG` (on the thinned samples' directions) from the one the
        earlier samples were binned with: sections are ~25° wide and only spread the live fit's
        weight, so re-binning thousands of samples each time would change a handful. ``exact``
        (the final fit) bins every sample with the estimate in force."""
        from gcs_magcal.coach.coverage import sections_of

        coverage = track.coverage
        estimate = coverage.calibration
        cached, binned_with = track.section_cache or (np.empty(0, dtype=np.int64), None)
        start = len(cached) if len(cached) <= len(raw) else 0
        if estimate is not binned_with and (exact or binned_with is None or estimate is None
                                            or _moved_deg(coverage, binned_with, estimate) >= _REBIN_DEG):
            start, binned_with = 0, estimate
        fresh = raw[start:]
        # a reading equal to the one before is in its section (half of ArduPilot's RAW_IMU): bin each once
        distinct = np.r_[True, np.any(fresh[1:] != fresh[:-1], axis=1)] if len(fresh) > 1 else np.ones(len(fresh), bool)
        binned = sections_of(coverage.directions(fresh[distinct]))[np.cumsum(distinct) - 1]
        sections = np.concatenate([cached[:start], binned])
        track.section_cache = (sections, binned_with)
        return sections

    def _fit(self, track: CompassTrack, max_rows: int | None = None, model: str = "auto", *,
             live: bool = False) -> Any:
        """Fit one compass on :meth:`fit_samples` (raises the fit's FitError); ``model`` narrows
        what the vehicle's parameters can hold (the live fit's sphere-first stage).

        The field strength and inclination are IGRF's at the vehicle when its position is known
        (the inclination sets the predicted heading error the coach's completion waits on).

        Heavy (yaw and tilt): the fit's own model selection decides what the samples determine,
        relative to the calibration in force, which keeps the rest (``fit_from_current``). With
        the attitude streamed and the position known, the gravity-referenced fit
        (``fit.aided``: |c| = H and c·ĝ = B_down, roll and pitch only) determines what yaw and a
        little tilt cannot; it is used when it is sure of every parameter.
        """
        from gcs_magcal.firmware import FirmwareError
        from gcs_magcal.fit import fit, fit_from_current

        # what the vehicle's parameters can hold (no DIA/ODI: offsets only; no ODIAG: a diagonal)
        capacity = self.firmware.model_capacity(self.params, track.instance)
        if model == "auto" or capacity == "offset":
            model = "auto" if capacity == "full" else capacity
        track.fit_samples_ut = None
        if self.config.heavy:
            aided = aided_fit(self, track, model, jackknife=not live)  # σ checked by refits: final fit only
            if aided is not None:
                return aided
        samples = self.fit_samples(track, max_rows, live=live)
        track.fit_samples_ut = samples
        if not self.config.heavy:
            return fit(samples, field_strength=self.expected_strength_ut, model=model,
                       inclination_deg=self.inclination_deg)
        try:
            current = self.current_calibration(track.instance)
        except (KeyError, ValueError, FirmwareError):  # nothing known in force: keep the identity
            current = Calibration(np.zeros(3), np.eye(3), self.expected_strength_ut or 1.0)
        return fit_from_current(samples, current, self.expected_strength_ut, model=model,
                                inclination_deg=self.inclination_deg)

    def _fit_basis(self, track: CompassTrack) -> tuple:
        """What a live fit of ``track`` would know: its coverage map, the thinned (new-direction)
        and accepted sample counts, the sections lit, the expected field, and (heavy mode, which
        fits relative to the calibration in force) the parameter changes seen."""
        return (id(track.coverage), track.coverage.n_kept, track.n_samples, track.coverage.n_lit,
                None if self.field_ned_ut is None else tuple(self.field_ned_ut),
                self._param_changes if self.config.heavy else 0)

    @staticmethod
    def _fit_due(track: CompassTrack, basis: tuple) -> bool:
        """A live fit is worth its CPU only when the samples say something the last one did not
        know: more sections lit than at any fit before, a tenth more thinned samples (new
        directions), a quarter more samples in all (the variance falls as 1/N), a new coverage
        map (a mount change), expected field, or calibration in force (heavy mode). Samples
        piling up in directions already seen move the fit by less than its own uncertainty:
        refitting on them every second was most of a live session's CPU. Once the coach waits on
        the fit alone (the coverage is there; its predicted heading error or its residual has not
        settled), every new sample counts again."""
        last = track.fit_basis
        if last is None or basis[0] != last[0] or basis[4:] != last[4:]:
            return True
        if basis[2] != last[2] and track.advice is not None and not track.advice.done and all(
                r.startswith(("heading", "residual")) for r in track.advice.reasons_not_done):
            return True  # the coach waits on the fit alone (its uncertainty, its residual settling)
        return basis[1] >= 1.1 * last[1] or basis[2] >= 1.25 * last[2] or basis[3] > track.fit_lit_high

    def _live_fit(self, track: CompassTrack) -> None:
        from gcs_magcal.fit import FitError

        basis = self._fit_basis(track)
        if track.coverage.n_kept >= self.config.min_fit_samples and self._fit_due(track, basis):
            track.fit_basis = basis
            track.fit_lit_high = max(track.fit_lit_high, basis[3])
            # sphere first, as ArduPilot's CompassCalibrator (its step one fits the sphere, step two
            # the ellipsoid): on a few sections the soft iron is not determined, and the model
            # selection tried and refused every richer model first, at many times the cost
            early = not self.config.heavy and track.coverage.n_lit < _ELLIPSOID_MIN_SECTIONS
            try:
                track.fit = self._fit(track, self.config.live_fit_max_samples, "offset" if early else "auto",
                                      live=True)
                track.fit_error = None
                track.coverage.recentre(track.fit.calibration)
            except FitError as err:
                track.fit_error = str(err)
            except (ValueError, np.linalg.LinAlgError) as err:  # an early, degenerate sample set
                track.fit_error = f"fit not possible yet ({err})"
        if track.coach is not None:
            track.advice = track.coach.advise(track.coverage, track.fit, self.attitude_q, self.field_ned_ut,
                                              now_us=track.last_time_us, need=self.coverage_need())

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
        assumed = [i for i, t in self.tracks.items() if i in slots and slots[i].slot_assumed and not t.silent]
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

        for track in self.tracks.values():
            if track.n_readings == 0:  # the collection ended before silent_after_s: silent all the same
                track.silent = True
        self._bind_slots()
        self.fits, self.fit_errors = {}, {}
        if self.final_judge is not None:  # calibrate --flight: the flight fit and its gate instead
            self.final_judge(self)
            self._go(State.REVIEW, self._gate_summary())
            return
        for index, track in sorted(self.tracks.items()):
            if track.silent:
                continue
            try:
                result = self._fit(track, self.config.final_fit_max_samples)
            except FitError as err:
                self.fit_errors[index] = str(err)
                continue
            except (ValueError, np.linalg.LinAlgError) as err:
                self.fit_errors[index] = f"the samples cannot be fitted ({err})"
                continue
            track.fit = result
            track.coverage.recentre(result.calibration)  # coverage is judged on the corrected sphere
            self.fits[index] = result
        check_rotations(self)
        self._judge()
        self._go(State.REVIEW, self._gate_summary())

    def _gate_summary(self) -> str:
        return f"{sum(o.accepted for o in self.outcomes)} of {len(self.outcomes)} compasses passed the gate"

    def _judge(self, device_ids: Mapping[int, int | None] | None = None) -> None:
        """Gate every fit against ``self.params`` and make the plan of the accepted ones.

        ``device_ids`` (stream index → id) are the compasses of the vehicle the plan is for, when
        it is not the one the samples came from (replay --upload): a different id refuses.
        """
        from gcs_magcal.checks.gate import evaluate
        from gcs_magcal.firmware import FirmwareError
        from gcs_magcal.upload.plan import make_plan

        outcomes = []
        accepted: dict[int, Calibration] = {}
        rotation_writes: dict[int, tuple[str, int]] = {}
        need = self.coverage_need()
        for index, track in sorted(self.tracks.items()):
            fitted = track.fit_samples_ut if track.fit_samples_ut is not None else track.coverage.kept_ut
            outcome = CompassOutcome(index, track.device_id, fitted, track.coverage.fraction,
                                     received=track.n_samples)
            outcomes.append(outcome)
            if track.silent:  # in the report as silent; never fitted, judged or planned
                outcome.silent = True
                outcome.reasons = [f"{track.label} sends no readings: left out"]
                continue
            try:
                outcome.current = self.current_calibration(index)
            except (KeyError, ValueError):
                outcome.current = None
            outcome.onboard = self.onboard.summary(self.firmware, self.params, index)
            outcome.mount = self.mounts.summary(self.firmware, self.params, index)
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
            capacity_note = self.firmware.capacity_note(self.params, index)
            if capacity_note is not None:
                outcome.warnings.append(capacity_note)
            if self.config.heavy:
                outcome.warnings.append(kept_note(result))
            target_id = None if device_ids is None else device_ids.get(index)
            if device_ids is not None and (target_id is None or (track.device_id and target_id != track.device_id)):
                outcome.accepted = False
                outcome.reasons.append(f"the vehicle's compass {index} is device {target_id}, but the samples are "
                                       f"from device {track.device_id}: this calibration belongs to another compass")
            calibration, rotation_write = apply_rotation_check(self, index, outcome, result.calibration)
            try:
                single = make_plan(self.firmware, self.params, {index: calibration}, rotations=rotation_write)
            except FirmwareError as err:  # cannot be stored on this vehicle (not even with --force)
                outcome.accepted = False
                if not any(str(err) in r for r in outcome.reasons):
                    outcome.reasons.append(str(err))
                continue
            outcome.params = dict(single.new_values)
            outcome.old_params = {k: v for k, v in single.old_values.items() if v is not None}
            if outcome.accepted:
                accepted[index] = calibration
                rotation_writes.update(rotation_write)
        self.outcomes = outcomes
        self.plan = make_plan(self.firmware, self.params, accepted, rotations=rotation_writes) if accepted else None

    def retarget(self, params: Mapping[str, float], complete: bool = False) -> None:
        """In REVIEW: judge and plan the fits again for another vehicle's parameters (replay --upload);
        ``complete`` as in :class:`~.events.ParamsRead` (that vehicle's whole list was read)."""
        if self.state is not State.REVIEW:
            raise RuntimeError("only a reviewed session can be retargeted")
        self.params = dict(params)
        self.params_complete = bool(complete)
        self.firmware = self.firmware.for_vehicle(self.params, complete=self.params_complete)
        ids = {slot.stream_index: slot.device_id for slot in self.firmware.compass_slots(self.params)}
        if self.rejudge is not None:
            self.rejudge(self, ids)
            return
        self._judge(device_ids=ids)

    # -- observation ---------------------------------------------------------------------------
    def lead_advice(self) -> Any:
        """The advice to show the pilot: the least advanced compass not yet done (coach.most_needed)."""
        from gcs_magcal.coach.tumble import most_needed

        advices = [t.advice for t in self.tracks.values() if t.advice is not None]
        return most_needed(advices) if advices else None

    _HANDLERS: ClassVar[dict[type, Callable[[CalibrationSession, Any], None]]] = {
        ev.Failed: _on_failed, ev.Connected: _on_connected, ev.ParamsRead: _on_params_read,
        ev.ParamEvent: _on_param, ev.SampleEvent: _on_sample_event, ev.AttitudeEvent: _on_attitude,
        ev.PositionEvent: _on_position, ev.StopCollect: _on_stop,
        ev.LinkLostEvent: _on_link_lost, ev.ReviewDecision: _on_review, ev.UploadFinished: _on_upload,
        ev.VerifyFinished: _on_verify, ev.DeviceIdsEvent: _on_device_ids,
        ev.FirmwareVersionEvent: _on_firmware_version, ev.OnboardEvent: _on_onboard,
        ev.SampleBatch: _on_batch,
    }

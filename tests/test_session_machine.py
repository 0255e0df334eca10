"""The session state machine on its own: transitions, sample acceptance, fit/gate/plan, review."""

import numpy as np
import pytest

from gcs_magcal import events as ev
from gcs_magcal.calibration import Calibration
from gcs_magcal.firmware import Sample, get_firmware
from gcs_magcal.session.machine import TRANSITIONS, CalibrationSession, SessionConfig, State

FIELD_NED_UT = np.array([21.5, 1.4, 43.3])
# ArduPilot, one compass with a calibration in force (OFS added, mG): the streamed field is
# M·s·(raw + OFS) with M = I, s = 1 → streamed_ut = raw_ut + OFS/10.
PARAMS = {"COMPASS_DEV_ID": 97539.0, "COMPASS_USE": 1.0, "COMPASS_MOTCT": 0.0, "COMPASS_SCALE": 0.0,
          "COMPASS_OFS_X": -100.0, "COMPASS_OFS_Y": 50.0, "COMPASS_OFS_Z": 20.0,
          **{f"COMPASS_DIA_{a}": 1.0 for a in "XYZ"}, **{f"COMPASS_ODI_{a}": 0.0 for a in "XYZ"}}
TRUE = Calibration(np.array([12.0, -7.0, 30.0]), np.array([[1.05, 0.02, 0.0], [0.02, 0.96, 0.01],
                                                           [0.0, 0.01, 1.01]]), float(np.linalg.norm(FIELD_NED_UT)))


def raw_samples(n: int, seed: int = 1) -> np.ndarray:
    """Raw readings of a vehicle tumbled through every direction (truth TRUE, noise 0.2 µT)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    field = directions * TRUE.field_strength + rng.normal(0.0, 0.2, (n, 3))
    return TRUE.uncorrect(field)


def sample(time_us: int, raw: np.ndarray, *, known: bool = True, instance: int = 0) -> ev.SampleEvent:
    streamed = raw + np.array([PARAMS[f"COMPASS_OFS_{a}"] for a in "XYZ"]) / 10.0
    return ev.SampleEvent(Sample(time_us, instance, raw, streamed, known))


def collecting(config: SessionConfig | None = None) -> CalibrationSession:
    session = CalibrationSession(get_firmware("ardupilot"), config=config or SessionConfig(live_fit=False),
                                 field_ned_ut=FIELD_NED_UT)
    seen = []
    session.observers.append(seen.append)
    session.handle(ev.Connected("ardupilot", 1))
    session.handle(ev.ParamsRead(PARAMS))
    assert session.state is State.COLLECT
    assert [t.new for t in seen] == ["read_parameters", "collect"]
    return session


def test_transition_table_is_a_chain_to_done():
    path, state = [State.CONNECT], State.CONNECT
    order = [State.READ_PARAMS, State.COLLECT, State.FIT, State.REVIEW, State.UPLOAD, State.VERIFY, State.DONE]
    for nxt in order:
        assert nxt in TRANSITIONS[state]
        path.append(nxt)
        state = nxt
    assert TRANSITIONS[State.DONE] == TRANSITIONS[State.FAILED] == frozenset()


def test_events_out_of_order_are_ignored_and_illegal_jumps_refused():
    session = CalibrationSession(get_firmware("ardupilot"))
    session.handle(ev.StopCollect("too early"))
    session.handle(ev.ReviewDecision(True))
    assert session.state is State.CONNECT
    with pytest.raises(RuntimeError):
        session._go(State.UPLOAD, "skipping the gate")


def test_accept_sample_is_the_one_gate_for_samples():
    session = collecting()
    raw = raw_samples(5)
    assert session.accept_sample(sample(1000, raw[0]).sample)
    assert not session.accept_sample(sample(1000, raw[1]).sample)  # same timestamp: a duplicated frame
    assert not session.accept_sample(sample(2000, raw[1], known=False).sample)
    assert not session.accept_sample(sample(3000, np.array([np.nan, 1.0, 2.0])).sample)
    assert not session.accept_sample(sample(4000, np.array([3300.0, 0.0, 0.0])).sample)  # int16 mG limit
    assert not session.accept_sample(sample(5000, raw[2], instance=2).sample)  # not a compass being calibrated
    track = session.tracks[0]
    assert track.n_samples == 1
    assert dict(track.rejected) == {"duplicate": 1, "calibration in force unknown": 1, "not finite": 1,
                                    "saturated": 1}
    assert session.rejected["not selected"] == 1


def test_collect_fit_review_gives_truth_and_a_plan_in_firmware_units():
    session = collecting()
    for k, raw in enumerate(raw_samples(1500)):
        session.handle(sample(1_000_000 + 20_000 * k, raw))
    session.handle(ev.StopCollect("enough"))
    assert session.state is State.REVIEW
    (outcome,) = session.outcomes
    assert outcome.accepted, outcome.reasons
    np.testing.assert_allclose(outcome.fit.calibration.offset, TRUE.offset, atol=0.15)
    np.testing.assert_allclose(outcome.fit.calibration.matrix, TRUE.matrix, atol=0.01)
    # ArduPilot adds OFS in mG: OFS = −10·b (a sign flip here would send the vehicle the wrong way)
    ofs = np.array([session.plan.new_values[f"COMPASS_OFS_{a}"] for a in "XYZ"])
    np.testing.assert_allclose(ofs, -10.0 * TRUE.offset, atol=1.5)
    assert outcome.old_params["COMPASS_OFS_X"] == PARAMS["COMPASS_OFS_X"]


def test_review_no_ends_done_without_upload_and_failed_upload_fails():
    session = collecting()
    for k, raw in enumerate(raw_samples(800)):
        session.handle(sample(20_000 * (k + 1), raw))
    session.handle(ev.StopCollect("enough"))
    session.handle(ev.ReviewDecision(False))
    assert session.state is State.DONE and session.transitions[-1].reason == "the pilot said no"

    other = collecting()
    for k, raw in enumerate(raw_samples(800)):
        other.handle(sample(20_000 * (k + 1), raw))
    other.handle(ev.StopCollect("enough"))
    other.handle(ev.ReviewDecision(True))
    assert other.state is State.UPLOAD
    other.handle(ev.UploadFinished(False, "echo never came"))
    assert other.state is State.FAILED and other.failure.reason == "echo never came"


def test_too_few_samples_is_refused_with_the_fits_reason():
    session = collecting()
    for k, raw in enumerate(raw_samples(6)):
        session.handle(sample(20_000 * (k + 1), raw))
    session.handle(ev.StopCollect("stopped early"))
    (outcome,) = session.outcomes
    assert not outcome.accepted and outcome.fit is None and outcome.reasons
    assert session.plan is None


def test_link_lost_during_collect_fails_and_keeps_samples():
    session = collecting()
    for k, raw in enumerate(raw_samples(50)):
        session.handle(sample(20_000 * (k + 1), raw))
    session.handle(ev.LinkLostEvent("cable pulled"))
    assert session.state is State.FAILED and "cable pulled" in session.failure.reason
    assert session.tracks[0].n_samples == 50


def test_missing_compass_requested_fails_clearly():
    session = CalibrationSession(get_firmware("ardupilot"), config=SessionConfig(compasses=frozenset({2})))
    session.handle(ev.Connected("ardupilot", 1))
    session.handle(ev.ParamsRead(PARAMS))
    assert session.state is State.FAILED and "no compass 2" in session.failure.reason


def test_coach_completion_ends_collect_on_its_own():
    from gcs_magcal.session.runner import coach_factory_for

    config = SessionConfig()
    session = CalibrationSession(get_firmware("ardupilot"), config=config, coach_factory=coach_factory_for(config),
                                 field_ned_ut=FIELD_NED_UT)
    session.handle(ev.Connected("ardupilot", 1))
    session.handle(ev.ParamsRead(PARAMS))
    for k, raw in enumerate(raw_samples(4000)):
        session.handle(sample(20_000 * (k + 1), raw))
        if session.state is not State.COLLECT:
            break
    assert session.state is State.REVIEW
    assert session.transitions[2].reason == "the coach says every compass is covered"
    assert session.outcomes[0].accepted  # "done" on the screen means the gate accepts the coverage


def px4_params(slot_of_stream0: int) -> dict:
    """Two PX4 slots; the sensor streamed first (device 589834) sits in CAL_MAG<slot_of_stream0>."""
    params = {}
    ids = {slot_of_stream0: 589834, 1 - slot_of_stream0: 396809}
    for k in (0, 1):
        near_truth = ids[k] == 589834  # its calibration in force is close to this sensor's truth
        params[f"CAL_MAG{k}_ID"] = float(ids[k])
        params[f"CAL_MAG{k}_PRIO"] = 50.0
        params[f"CAL_MAG{k}_ROT"] = -1.0
        for i, a in enumerate("XYZ"):
            params[f"CAL_MAG{k}_{a}OFF"] = TRUE.offset[i] / 100.0 + 0.01 if near_truth else 0.0
            params[f"CAL_MAG{k}_{a}SCALE"] = TRUE.matrix[i, i] if near_truth else 1.0
        for a, (r, c) in zip("XYZ", [(0, 1), (0, 2), (1, 2)], strict=True):
            params[f"CAL_MAG{k}_{a}ODIAG"] = TRUE.matrix[r, c] if near_truth else 0.0
    return params


@pytest.mark.parametrize("told", [True, False])
def test_px4_compass_is_written_to_the_slot_holding_its_device_id(told):
    """SCALED_IMU carries no device id; writing CAL_MAG0 for stream 0 here would corrupt two compasses."""
    session = CalibrationSession(get_firmware("px4"), config=SessionConfig(live_fit=False, compasses=frozenset({0})),
                                 field_ned_ut=FIELD_NED_UT)
    session.handle(ev.Connected("px4", 1))
    session.handle(ev.ParamsRead(px4_params(slot_of_stream0=1)))
    if told:  # the vehicle's MAG_CAL_REPORT said so
        session.handle(ev.DeviceIdsEvent({0: 589834}))
    for k, raw in enumerate(raw_samples(1500)):
        session.handle(ev.SampleEvent(Sample(20_000 * (k + 1), 0, raw, raw, True)))
    session.handle(ev.StopCollect("enough"))
    (outcome,) = session.outcomes
    assert outcome.device_id == 589834
    assert sorted(outcome.params) == sorted(f"CAL_MAG1_{a}{r}" for a in "XYZ" for r in ("OFF", "SCALE", "ODIAG"))
    # PX4 subtracts the offset, in gauss: XOFF = b / 100
    assert outcome.params["CAL_MAG1_XOFF"] == pytest.approx(TRUE.offset[0] / 100.0, abs=0.002)


def test_a_sitl_vehicles_simulator_parameters_never_reach_the_session():
    """A SITL vehicle lists its simulator's truth (SIM_MAG_OFS_X …) among its parameters; the
    session must never hold it, from the download or from a later PARAM_VALUE."""
    session = CalibrationSession(get_firmware("ardupilot"), config=SessionConfig(live_fit=False))
    session.handle(ev.Connected("ardupilot", 1))
    session.handle(ev.ParamsRead({**PARAMS, "SIM_MAG1_OFS_X": 5.0, "SIM_MAG_RND": 2.0}))
    session.handle(ev.ParamEvent("SIM_MAG1_OFS_Y", 13.0))
    session.handle(ev.ParamEvent("COMPASS_OFS_Y", 42.0))
    assert not [name for name in session.params if name.startswith("SIM_")]
    assert session.params["COMPASS_OFS_Y"] == 42.0

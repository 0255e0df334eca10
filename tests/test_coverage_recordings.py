"""Coverage, completion and warnings on the recorded tumbles in recordings/ (simulated vehicles
over real MAVLink, with JSON sidecars): full tumbles complete, a yaw-only heavy vehicle does
not, a disturbance is flagged while it lasts."""

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal import events as ev
from gcs_magcal import fit
from gcs_magcal.coach.coverage import CoverageMap
from gcs_magcal.coach.tumble import Coach
from gcs_magcal.fit import FitError
from gcs_magcal.logs.recording import scan, single_events

RECORDINGS = Path(__file__).resolve().parent.parent / "recordings"


def replay_compass(name: str, instance: int, coach: Coach):
    """Feed one compass of a recording through CoverageMap + Coach as the session does: the fit
    re-run every 50 samples on the kept ones. Returns the map, the last fit and a trace of
    (time_s, advice) after each fit."""
    recording = scan(RECORDINGS / f"{name}.tlog")
    sidecar = json.loads((RECORDINGS / f"{name}.json").read_text())
    field_ned, strength = np.array(sidecar["field_ned_ut"]), sidecar["field_strength_ut"]
    cov, fr, q, n, trace = CoverageMap(), None, None, 0, []
    for event in single_events(recording):
        if isinstance(event, ev.AttitudeEvent):
            q = event.q_wxyz
            coach.observe_attitude(event.time_us, q)
        elif isinstance(event, ev.SampleEvent) and event.sample.instance == instance:
            s = event.sample
            cov.add(s.raw_ut)
            coach.observe_sample(s.time_us, s.raw_ut, cov, streamed_ut=s.streamed_ut)
            n += 1
            if n % 50 == 0 and cov.n_kept >= 30:
                try:
                    fr = fit(cov.kept_ut, field_strength=strength)
                    cov.recentre(fr.calibration)
                except FitError:
                    pass
                trace.append((s.time_us * 1e-6, coach.advise(cov, fr, q, field_ned, now_us=s.time_us)))
    return cov, fr, trace, sidecar


@pytest.mark.parametrize("name, instance", [("ardupilot_3compass_tumble", 0), ("px4_2compass_tumble", 1)])
def test_recorded_full_tumbles_cover_the_sphere_and_complete(name, instance):
    cov, fr, trace, sidecar = replay_compass(name, instance, Coach())
    truth = next(c for c in sidecar["compasses"] if c["instance"] == instance)["calibration"]
    assert cov.fraction >= 0.85
    assert any(advice.done for _, advice in trace)
    assert np.linalg.norm(fr.calibration.offset - truth["offset_ut"]) < 1.0
    assert not any(advice.warnings for _, advice in trace[2:])  # a clean tumble raises nothing


def test_recorded_yaw_only_vehicle_is_not_done_and_says_why():
    cov, _fr, trace, _ = replay_compass("ardupilot_yaw_heavy", 0, Coach())
    assert cov.fraction < 0.3
    last = trace[-1][1]
    assert not last.done and not any(a.done for _, a in trace)
    assert any("more sections to cover" in r for r in last.reasons_not_done)
    assert "the top half of the sphere is thin" in last.reasons_not_done  # never upside down


def test_recorded_disturbance_is_flagged_while_it_lasts():
    _cov, _fr, trace, sidecar = replay_compass("ardupilot_disturbance", 0, Coach())
    event = sidecar["events"][0]
    start, end = event["at_time_boot_ms"] * 1e-3, event["at_time_boot_ms"] * 1e-3 + event["duration_s"]

    def flagged(t0, t1):
        return [any("magnetic disturbance" in w for w in a.warnings) for t, a in trace if t0 <= t <= t1]

    assert any(flagged(start, end))
    assert not any(flagged(0.0, start - 1.0))
    assert not any(flagged(end + 2.0, 1e9))

"""A flight fit's σ grows by the current's timing: the lag it pairs the current at is known only
to the current's sample interval (fit.timing, applied by fit.pairing.fit_with_lag)."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np

from gcs_magcal.fit import synthetic_log as sl
from gcs_magcal.fit import timing
from gcs_magcal.fit.aided import down_in_body, fit_aided
from gcs_magcal.fit.pairing import Series, fit_with_lag
from gcs_magcal.geomag import earth_field

NED = np.asarray(earth_field(-35.36, 149.17, 584.0, dt.date(2026, 1, 1)).ned_ut)


def test_the_lag_is_known_to_its_sample_interval():
    assert math.isclose(timing.lag_std_s(np.arange(0, 10, 0.2), 0.025), 0.2 / math.sqrt(12))
    assert math.isclose(timing.lag_std_s(np.arange(0, 10, 0.01), 0.025), 0.025 / math.sqrt(12))


def test_a_tlog_flights_sigma_grows_by_the_currents_timing():
    rng = np.random.default_rng(4)
    eff = sl.ARDUPILOT_TLOG  # the current at 2 Hz on the ground station's clock
    motion = sl.smooth_flight(rng, duration_s=120.0)
    truth = sl.random_truth(rng)
    s = sl.log_session(rng, eff, motion["time_s"], motion["roll"], motion["pitch"], motion["yaw"],
                       motion["current_a"], NED, truth, 0.3)
    t = s.mag_t - eff.averaging_delay_s
    keep = (t > s.att_t[0]) & (t < s.att_t[-1]) & (t > s.cur_t[0] + 1.0)
    t, raw = t[keep], s.raw_ut[keep]
    down = down_in_body(np.interp(t, s.att_t, s.roll), np.interp(t, s.att_t, s.pitch))
    motor = Series.of(s.cur_t, s.current_a)

    def fit_at(idx, motor_input):
        res = fit_aided(raw[idx], down[idx], NED, motor_input)
        return res.noise_std, res

    lag, res = fit_with_lag(t, motor, fit_at)
    at_lag = fit_aided(raw, down, NED, motor.at(t - lag))  # the same fit without the timing term
    assert np.all(res.motor_std >= at_lag.motor_std - 1e-12)
    assert np.all(res.offset_std >= at_lag.offset_std - 1e-12)
    assert np.all(np.linalg.eigvalsh(res.covariance_all - at_lag.covariance_all) >= -1e-15)
    assert np.max(res.motor_std / at_lag.motor_std) > 1.1  # 2 Hz: ±144 ms of lag matters
    assert any("current's timing" in n for n in res.sigma_notes)
    assert res.heading_error_deg >= at_lag.heading_error_deg

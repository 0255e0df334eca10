"""The stated σ grows, never shrinks, where the model cannot explain the data, and says why;
the simulated logs carry what real logs do to a fit (fit.synthetic_log)."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np

from gcs_magcal.fit import synthetic_log as sl
from gcs_magcal.fit.aided import _sandwich, correlation_time, covariance_at_least, down_in_body, fit_aided
from gcs_magcal.fit.pairing import Series
from gcs_magcal.geomag import earth_field

NED = np.asarray(earth_field(-35.36, 149.17, 584.0, dt.date(2026, 1, 1)).ned_ut)


def test_sandwich_only_grows_sigma():
    rng = np.random.default_rng(3)
    j = rng.normal(size=(4, 400))
    cov = np.linalg.inv(j @ j.T)
    small, f = _sandwich(cov, 0.25 * (j @ j.T))  # a meat smaller than the information: σ kept
    assert np.allclose(small, cov) and np.allclose(f, 1.0)
    big, f = _sandwich(cov, 4.0 * (j @ j.T))  # errors twice the model's: σ doubled
    assert np.allclose(np.sqrt(np.diag(big)), 2 * np.sqrt(np.diag(cov))) and np.allclose(f, 2.0)


def test_grown_covariance_keeps_what_is_well_known():
    # b and k strongly anticorrelated: b + k is known far better than either
    cov = np.array([[1.0, -0.99], [-0.99, 1.0]])
    other = np.diag([4.0, 1.0])  # a second estimate: b twice as uncertain, no correlation said
    grown, f = covariance_at_least(cov, other)
    assert np.all(np.linalg.eigvalsh(grown - cov) >= -1e-12)  # never below C
    assert np.all(np.linalg.eigvalsh(grown - other) >= -1e-12)  # nor below the other
    assert f[0] >= 2.0 - 1e-9
    s = np.array([1.0, 1.0])
    # the sum's variance is what the other says (5), not the 4.02 of scaling each σ alone and far
    # below a scaled C's: D C D with D = diag(2, 1) would claim 1.04, smaller than the other's 5
    assert abs(s @ grown @ s - 5.0) < 0.2


def test_gauss_markov_has_its_std_and_correlation_time():
    rng = np.random.default_rng(1)
    x = sl.gauss_markov(rng, 200_000, 0.01, 2.0, 0.5)
    assert abs(np.std(x) - 2.0) < 0.1
    # integrated autocorrelation time of an AR(1) series: (1 + φ) / (1 − φ) samples
    phi = np.exp(-0.01 / 0.5)
    expected = (1 + phi**5) / (1 - phi**5)
    assert abs(correlation_time(x[:20_000:5]) / expected - 1) < 0.35


def test_logged_flight_has_the_real_logs_effects():
    rng = np.random.default_rng(2)
    motion = sl.smooth_flight(rng, duration_s=60.0)
    truth = sl.random_truth(rng, quadratic=0.05)
    eff = sl.ARDUPILOT_DATAFLASH
    s = sl.log_session(rng, eff, motion["time_s"], motion["roll"], motion["pitch"], motion["yaw"],
                       motion["current_a"], NED, truth, 0.3)
    assert abs(np.median(np.diff(s.mag_t)) - 0.1) < 1e-9  # the compass at 10 Hz
    assert np.allclose(s.raw_ut / 0.1, np.round(s.raw_ut / 0.1))  # int16 mG
    # the attitude is stamped late against the compass by the skew
    assert np.all(s.att_t - eff.clock_skew_s >= motion["time_s"][0]) and eff.clock_skew_s > 0
    # the logged tilt is off by a slowly wandering error (correlated over seconds)
    err = s.roll - np.interp(s.att_t - eff.clock_skew_s, motion["time_s"], motion["roll"])
    assert 0.1 < np.degrees(np.std(err)) < 0.6 and correlation_time(err) > 5
    # the current lags the truth
    true_at = np.interp(s.cur_t, motion["time_s"], motion["current_a"])
    assert np.corrcoef(np.diff(s.current_a), np.diff(true_at))[0, 1] < 0.99


def test_flight_sigma_says_why_it_is_larger_than_the_noise():
    rng = np.random.default_rng(5)
    motion = sl.smooth_flight(rng)
    eff = dataclasses.replace(sl.ARDUPILOT_DATAFLASH, tilt_error_deg=0.6)
    truth = sl.random_truth(rng)
    s = sl.log_session(rng, eff, motion["time_s"], motion["roll"], motion["pitch"], motion["yaw"],
                       motion["current_a"], NED, truth, 0.3)
    t = s.mag_t - eff.averaging_delay_s
    keep = (t > s.att_t[0]) & (t < s.att_t[-1]) & (t > s.cur_t[0])
    t = t[keep]
    down = down_in_body(np.interp(t, s.att_t, s.roll), np.interp(t, s.att_t, s.pitch))
    res = fit_aided(s.raw_ut[keep], down, NED, Series.of(s.cur_t, s.current_a).at(t))
    assert res.sigma_notes and any("correlated" in n for n in res.sigma_notes)
    assert "sigma_notes" in res.to_dict() and res.to_dict()["matrix_std"][0][0] > 0


def _flights(eff: sl.LogEffects, seed: int, trials: int, jackknife: int, quadratic: float = 0.0):
    """(fit, truth) of simulated flights logged with ``eff``, the current paired at its lag."""
    rng = np.random.default_rng(seed)
    for _ in range(trials):
        motion = sl.smooth_flight(rng)
        truth = sl.random_truth(rng, quadratic=quadratic)
        s = sl.log_session(rng, eff, motion["time_s"], motion["roll"], motion["pitch"], motion["yaw"],
                           motion["current_a"], NED, truth, 0.3)
        t = s.mag_t - eff.averaging_delay_s
        keep = (t > s.att_t[0] + 1) & (t < s.att_t[-1] - 1)
        t = t[keep]
        down = down_in_body(np.interp(t, s.att_t, s.roll), np.interp(t, s.att_t, s.pitch))
        current = np.interp(t - eff.current_lag_s, s.cur_t, s.current_a)
        yield fit_aided(s.raw_ut[keep], down, NED, current, heading_rad=np.interp(t, s.heading_t, s.gyro_heading),
                        time_s=t, jackknife_blocks=jackknife), truth


def _flight_z(seed: int, trials: int, jackknife: int) -> np.ndarray:
    """error/σ of the offsets and the motor vector over simulated DataFlash flights whose EKF
    tilt error (0.5°) is correlated over 1.5 s."""
    eff = dataclasses.replace(sl.ARDUPILOT_DATAFLASH, tilt_error_deg=0.5, tilt_corr_s=1.5, quadratic=0.0)
    z = []
    for res, truth in _flights(eff, seed, trials, jackknife):
        z += list((res.calibration.offset - truth.offset_ut) / res.offset_std)
        z += list((res.motor_vector - truth.motor_ut_per_a) / res.motor_std)
    return np.array(z)


def test_flight_sigma_covers_the_truth_when_the_tilt_error_is_correlated():
    # the flight's final fit (session.flight) refits without each tenth of the samples: its σ
    # then covers what an EKF's wandering tilt does to the fit (σ from (JᵀJ)⁻¹ and τ alone did not:
    # error/σ had an RMS of ~1.6 on these flights)
    from gcs_magcal.fit.aided import JACKKNIFE_BLOCKS

    z = _flight_z(11, 6, JACKKNIFE_BLOCKS)
    assert np.sqrt(np.mean(z**2)) < 1.25 and np.mean(np.abs(z) <= 2) >= 0.9


def test_flight_sigma_covers_the_matrix_when_the_interference_is_not_linear_in_current():
    # 3 % of the motor term quadratic in the current: the linear fit trades it for the matrix's
    # off-diagonal entries, the same in every stretch (the jackknife cannot see it). Without the
    # quadratic refit's shift in σ, error/σ of A_xy, A_xz, A_yz had an RMS of 1.8 here (max 3.8).
    eff = dataclasses.replace(sl.ARDUPILOT_DATAFLASH.ideal(), quadratic=0.03)
    z, noted = [], 0
    for res, truth in _flights(eff, 3, 20, 0, quadratic=0.03):
        a, sd = res.calibration.matrix, np.sqrt(np.diag(res.covariance)[6:9])
        err = np.array([a[0, 1], a[0, 2], a[1, 2]]) - truth.matrix[[0, 0, 1], [1, 2, 2]]
        z += list(err / sd)
        noted += any("interference not linear in current" in n for n in res.sigma_notes)
    z = np.array(z)
    assert np.sqrt(np.mean(z**2)) <= 1.15 and np.max(np.abs(z)) <= 3.0
    assert noted >= 10

"""The gravity-referenced fit (fit/aided.py): b, A, the motor term and the inclination from a
flight's roll, pitch, current and the IGRF field, never from the compass-derived yaw."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_magcal import Calibration, fit
from gcs_magcal.attitude import q_from_euler, q_to_matrices
from gcs_magcal.fit import FitError, InsufficientCoverageError, quality
from gcs_magcal.fit import synthetic as syn
from gcs_magcal.fit.aided import AidedFitResult, down_in_body, fit_aided, flight_mask
from gcs_magcal.fit.pairing import LAGS_S, Series, angle_at, fit_with_lag

# IGRF at the ArduPilot SITL home (CMAC), µT: inclination −66°
NED_UT = np.array([23.6, 5.4, -52.9])


def _flight(seed: int = 1, noise_ut: float = 0.3, motor_ut_per_a=(0.6, -1.0, 0.4), current_scale: float = 1.0,
            ned=NED_UT, duration_s: float = 180.0):
    rng = np.random.default_rng(seed)
    f = syn.flight_history(rng, duration_s, 10.0)
    a_true = np.array([[1.03, 0.01, -0.005], [0.01, 0.98, 0.0], [-0.005, 0.0, 1.0]])
    b_true = np.array([-12.0, 14.0, -6.0])
    truth = Calibration(b_true, a_true, float(np.linalg.norm(NED_UT)))
    interference = np.asarray(motor_ut_per_a, dtype=float)  # corrected frame, µT/A
    k_true = np.linalg.solve(a_true, interference)
    current = 28.0 + current_scale * (f["current_a"] - 28.0)
    body = np.einsum("nji,j->ni", q_to_matrices(q_from_euler(f["roll"], f["pitch"], f["yaw"])), np.asarray(ned))
    raw = truth.uncorrect(body) + np.outer(current, k_true) + rng.normal(scale=noise_ut, size=body.shape)
    down = down_in_body(f["roll"], f["pitch"])
    return raw, down, current, truth, k_true, interference, f


def test_recovers_offset_matrix_and_motor_vector_from_a_flight():
    raw, down, current, truth, k_true, _interference, _ = _flight()
    res = fit_aided(raw, down, NED_UT, current)
    assert isinstance(res, AidedFitResult)
    assert res.model == "full" and res.method == "aided"
    np.testing.assert_allclose(res.calibration.offset, truth.offset, atol=0.5)
    np.testing.assert_allclose(res.calibration.matrix, truth.matrix, atol=0.01)
    np.testing.assert_allclose(res.motor_vector, k_true, atol=0.02)
    assert np.all(res.motor_std > 0) and np.all(res.motor_std < 0.02)
    # the errors are within a few of the fit's own predicted σ
    assert np.all(np.abs(res.calibration.offset - truth.offset) < 5 * res.offset_std + 0.05)
    assert res.heading_error_deg < 1.0
    assert res.noise_std == pytest.approx(0.3, rel=0.15)


def test_compensation_is_what_ardupilot_adds_after_the_correction():
    """corrected = A (raw − b) + MOT·I must give back the true field: MOT = −A k (a sign flip
    here would double the interference instead of removing it)."""
    raw, down, current, truth, _k, interference, _f = _flight(noise_ut=0.0)
    res = fit_aided(raw, down, NED_UT, current)
    np.testing.assert_allclose(res.compensation, -interference, atol=0.01)
    corrected = res.calibration.correct(raw) + np.outer(current, res.compensation)
    body = truth.correct(raw - np.outer(current, _k))
    assert np.max(np.abs(corrected - body)) < 0.1
    assert res.to_dict()["motor"]["type"] == "current"


def test_the_yaw_never_enters_so_a_wrong_heading_reference_cannot_bias_it():
    """Same samples, two different down vectors that differ only in yaw: identical fits."""
    raw, _down, current, *_rest, f = _flight()
    down_a = q_to_matrices(q_from_euler(f["roll"], f["pitch"], f["yaw"]))[:, 2, :]
    down_b = q_to_matrices(q_from_euler(f["roll"], f["pitch"], f["yaw"] + np.radians(40)))[:, 2, :]
    a = fit_aided(raw, down_a, NED_UT, current)
    b = fit_aided(raw, down_b, NED_UT, current)
    np.testing.assert_allclose(a.calibration.offset, b.calibration.offset, atol=1e-9)
    np.testing.assert_allclose(down_a, down_in_body(f["roll"], f["pitch"]), atol=1e-12)


def test_inclination_is_measured_when_the_prior_is_off():
    """IGRF is a prior: 1.5° off it, tilt in the flight pulls the inclination back."""
    raw, down, current, truth, *_ = _flight()
    true_inc = np.degrees(np.arctan2(NED_UT[2], np.hypot(*NED_UT[:2])))
    inc, dec = np.radians(true_inc - 1.5), np.arctan2(NED_UT[1], NED_UT[0])
    h = np.linalg.norm(NED_UT)
    wrong_prior = h * np.array([np.cos(inc) * np.cos(dec), np.cos(inc) * np.sin(dec), np.sin(inc)])
    res = fit_aided(raw, down, wrong_prior, current)
    assert res.inclination_prior_deg == pytest.approx(true_inc - 1.5, abs=0.05)
    assert res.inclination_deg == pytest.approx(true_inc, abs=0.2)
    assert res.field_measured
    np.testing.assert_allclose(res.calibration.offset, truth.offset, atol=0.6)


def test_constant_current_leaves_the_motor_term_undetermined():
    raw, down, _current, *_ = _flight(motor_ut_per_a=(0.0, 0.0, 0.0))
    res = fit_aided(raw, down, NED_UT, np.full(len(raw), 28.0))
    assert res.motor_vector is None and res.compensation is None
    assert "never varied" in res.motor_note
    assert res.to_dict()["motor"]["vector"] is None


def test_current_that_barely_varies_is_not_fitted_as_noise():
    """±0.05 A of variation cannot separate k from b: say so rather than return a wild k."""
    raw, down, current, truth, k_true, *_ = _flight(current_scale=0.002, noise_ut=0.5)
    res = fit_aided(raw, down, NED_UT, current)
    assert res.motor_vector is None
    assert "varied too little" in res.motor_note
    # b then holds k·t̄: the effective calibration at the mean current is right
    np.testing.assert_allclose(res.effective_calibration().offset, truth.offset + k_true * np.mean(current),
                               atol=0.5)


def test_no_current_logged():
    raw, down, _current, *_ = _flight(motor_ut_per_a=(0.0, 0.0, 0.0))
    res = fit_aided(raw, down, NED_UT, None)
    assert res.motor_vector is None and "no current" in res.motor_note


def test_outliers_are_left_out():
    raw, down, current, truth, *_ = _flight()
    raw = raw.copy()
    raw[::97] += 40.0
    res = fit_aided(raw, down, NED_UT, current)
    assert not res.inliers[::97].any()
    np.testing.assert_allclose(res.calibration.offset, truth.offset, atol=0.5)


def test_bad_input_is_refused_with_a_named_error():
    raw, down, current, *_ = _flight()
    with pytest.raises(FitError, match="shape"):
        fit_aided(raw[:, :2], down, NED_UT, current)
    with pytest.raises(FitError, match="motor inputs"):
        fit_aided(raw, down, NED_UT, current[:-1])
    with pytest.raises(FitError, match="earth field"):
        fit_aided(raw, down, np.zeros(3), current)
    with pytest.raises(FitError, match="unknown model"):
        fit_aided(raw, down, NED_UT, current, model="sphere")


def test_a_vehicle_that_never_turns_is_refused():
    raw, down, _current, *_ = _flight()
    still = np.repeat(raw[:1], 200, axis=0) + np.random.default_rng(0).normal(scale=0.3, size=(200, 3))
    with pytest.raises(InsufficientCoverageError):
        fit_aided(still, np.repeat(down[:1], 200, axis=0), NED_UT, None)


def test_heavy_vehicle_with_attitude_beats_the_attitude_free_fit():
    """Yaw + tilt ≤ 20°: the vertical reference pins what the attitude-free fit cannot."""
    rng = np.random.default_rng(5)
    inc = 64.0
    ned = 50.0 * syn.field_direction_ned(inc)
    d, b = syn.random_distortion(rng)
    d = d * 50.0 / np.linalg.det(d) ** (1 / 3)
    n = 600
    yaw = rng.uniform(0, 2 * np.pi, n)
    tilt = np.arccos(rng.uniform(np.cos(np.radians(20)), 1.0, n))
    az = rng.uniform(0, 2 * np.pi, n)
    roll, pitch = tilt * np.cos(az), tilt * np.sin(az)
    u = np.einsum("nji,j->ni", q_to_matrices(q_from_euler(roll, pitch, yaw)), ned) / 50.0
    raw = syn.samples(rng, u, d, b, 0.5)
    truth = Calibration(b, 50.0 * np.linalg.inv(d), 50.0)
    turn = syn.level_turn_directions(syn.level_turn_headings(), inc) * 50.0

    def worst_heading(cal: Calibration) -> float:
        err = syn.heading_rad(cal.correct(truth.uncorrect(turn))) - syn.heading_rad(turn)
        return float(np.degrees(np.max(np.abs(np.angle(np.exp(1j * err))))))

    aided = worst_heading(fit_aided(raw, down_in_body(roll, pitch), ned).calibration)
    free = worst_heading(fit(raw, field_strength=50.0, inclination_deg=inc).calibration)
    assert aided < 0.6 < free


def test_flight_mask_counts_each_reason_once():
    rate = np.array([5.0, 50.0, 5.0, 5.0, 5.0, 50.0])
    height = np.array([10.0, 10.0, 1.0, 10.0, 10.0, 1.0])
    gps = np.array([True, True, True, False, True, True])
    age = np.array([0.01, 0.01, 0.01, 0.01, 0.5, 0.01])
    keep, counts = flight_mask(6, rate_dps=rate, height_m=height, gps_ok=gps, attitude_age_s=age)
    assert keep.tolist() == [True, False, False, False, False, False]
    assert counts == {"angular rate": 2, "near the ground": 1, "GPS glitch": 1, "stale attitude": 1}


def test_heading_error_grows_with_the_motor_terms_uncertainty():
    cal = Calibration(np.zeros(3), np.eye(3), 50.0)
    cov = np.zeros((12, 12))
    cov[9:, 9:] = np.eye(3) * 0.01**2
    assert quality.heading_error_deg(cal, cov, 60.0, motor_input=0.0) == 0.0
    at_30 = quality.heading_error_deg(cal, cov, 60.0, motor_input=30.0)
    # 0.3 µT of horizontal error on 25 µT of horizontal field, one sinusoid in the heading: its
    # worst heading's 95 % bound is the Rayleigh quantile √(−2 ln 0.05) = 2.45 times 0.69°
    assert at_30 == pytest.approx(np.sqrt(-2 * np.log(0.05)) * np.degrees(0.3 / 25.0), rel=0.05)


def test_the_current_delay_is_found_from_the_data():
    """Current logged 100 ms late: the lag search undoes it (a wrong lag costs accuracy)."""
    raw, down, current, _truth, k_true, _i, f = _flight(seed=2, noise_ut=0.1)
    t = f["time_s"]
    series = Series.of(t + 0.1, current)  # the log says each current is 0.1 s later than it was

    def fit_at(idx, cur):
        res = fit_aided(raw[idx], down[idx], NED_UT, cur)
        return res.noise_std, res

    lag, res = fit_with_lag(t, series, fit_at)
    assert lag == pytest.approx(-0.1, abs=0.026) and -0.1 in np.round(LAGS_S, 3)
    np.testing.assert_allclose(res.motor_vector, k_true, atol=0.02)


def test_angles_interpolate_across_the_wrap():
    s = Series.of([0.0, 1.0], [np.radians(179.0), np.radians(-179.0)])
    assert np.degrees(abs(angle_at(s, np.array([0.5]))[0])) == pytest.approx(180.0)
    assert s.age(np.array([0.4, 2.0])).tolist() == pytest.approx([0.4, 1.0])


def _gyro_heading(f: dict, rng: np.random.Generator, bias_deg_s: float = 0.15):
    """What integrated gyros say: the true heading, an unknown start, a constant rate bias and a
    random walk (never the compass)."""
    t = f["time_s"]
    walk = np.cumsum(np.radians(0.05) * np.sqrt(0.1) * rng.standard_normal(len(t)))
    return 1.234 + f["yaw"] + np.radians(bias_deg_s) * t + walk


def test_gyro_heading_adds_the_horizontal_information():
    """With the gyros' heading (free per 10 s segment, bias fitted) the fit uses the horizontal
    components as well: offsets and motor term come out better, and the predicted σ says so."""
    raw, down, current, truth, k_true, _i, f = _flight(seed=3)
    heading = _gyro_heading(f, np.random.default_rng(5))
    plain = fit_aided(raw, down, NED_UT, current)
    aided = fit_aided(raw, down, NED_UT, current, heading_rad=heading, time_s=f["time_s"])
    assert np.linalg.norm(aided.offset_std) < 0.7 * np.linalg.norm(plain.offset_std)
    assert np.linalg.norm(aided.calibration.offset - truth.offset) < 4 * np.linalg.norm(aided.offset_std)
    np.testing.assert_allclose(aided.motor_vector, k_true, atol=0.02)
    assert aided.residual_rms < 0.5


def test_a_heading_turning_the_wrong_way_is_not_believed():
    """A gyro heading with the wrong sign (a frame flip) contradicts the field's turn: the heading
    equation's scatter is then estimated large and the fit does not follow it."""
    raw, down, current, truth, _k, _i, f = _flight(seed=3)
    wrong = fit_aided(raw, down, NED_UT, current, heading_rad=-f["yaw"], time_s=f["time_s"])
    right = fit_aided(raw, down, NED_UT, current, heading_rad=f["yaw"], time_s=f["time_s"])
    assert np.linalg.norm(right.calibration.offset - truth.offset) < 0.5
    assert np.linalg.norm(wrong.offset_std) > 1.3 * np.linalg.norm(right.offset_std)


def test_heading_segments_break_at_gaps_and_every_length():
    from gcs_magcal.fit.aided import heading_segments

    t = np.r_[np.arange(0.0, 12.0, 1.0), np.arange(14.0, 20.0, 1.0)]
    np.testing.assert_array_equal(heading_segments(t, 5.0), [0] * 5 + [1] * 5 + [2] * 2 + [3] * 5 + [4])
    with pytest.raises(FitError, match="times"):
        fit_aided(np.ones((30, 3)), np.tile([0, 0, 1.0], (30, 1)), NED_UT, heading_rad=np.zeros(30),
                  time_s=np.arange(30.0)[::-1])


def test_gyro_heading_integrates_the_euler_yaw_rate():
    """ψ̇ = (q sin φ + r cos φ)/cos θ: banked at 30° and turning, a body z rate alone under-reads."""
    from gcs_magcal.fit.pairing import gyro_heading

    t = np.linspace(0.0, 10.0, 101)
    roll, pitch = np.full_like(t, np.radians(30.0)), np.zeros_like(t)
    yaw_rate = np.radians(20.0)  # a coordinated turn: body q = ψ̇ sin φ, r = ψ̇ cos φ
    rates = np.column_stack([np.zeros_like(t), yaw_rate * np.sin(roll), yaw_rate * np.cos(roll)])
    h = gyro_heading(t, rates, roll, pitch)
    assert h.at(np.array([10.0]))[0] - h.at(np.array([0.0]))[0] == pytest.approx(np.radians(200.0), rel=1e-6)


def test_correlation_time_of_white_and_correlated_errors():
    from gcs_magcal.fit.aided import correlation_time

    rng = np.random.default_rng(0)
    assert correlation_time(rng.standard_normal(5000)) == pytest.approx(1.0, abs=0.15)
    ar = np.zeros(5000)
    for i, w in enumerate(rng.standard_normal(5000)[1:], start=1):
        ar[i] = 0.8 * ar[i - 1] + w
    assert correlation_time(ar) == pytest.approx((1 + 0.8) / (1 - 0.8), rel=0.3)
    # pairs never span two groups: equal neighbours that straddle a group boundary do not count
    steps = np.repeat(rng.standard_normal(2500), 2)
    assert correlation_time(steps) > 1.7
    assert correlation_time(steps, (np.arange(5000) + 1) // 2) == pytest.approx(1.0, abs=0.15)


def test_a_tilt_error_in_stretches_weighs_less_and_the_covariance_says_so():
    """An EKF's roll/pitch error comes in stretches (correlated over seconds): the same 0.5° RMS as
    white noise averages out far less. The vertical and heading equations' weights are divided by
    their residuals' correlation time, so the predicted σ of the offsets grows to cover the error
    (treated as independent, it would shrink below the white case's while the error grows)."""
    raw, _down, current, truth, _k, _i, f = _flight(seed=3)
    heading = _gyro_heading(f, np.random.default_rng(5))
    rng = np.random.default_rng(7)
    n, rho, tilt = len(raw), np.exp(-0.1 / 2.0), np.radians(0.5)

    def stretches() -> np.ndarray:  # AR(1), unit variance, correlated over 2 s at 10 Hz
        x = np.zeros(n)
        for i, w in enumerate(rng.standard_normal(n)[1:], start=1):
            x[i] = rho * x[i - 1] + np.sqrt(1 - rho**2) * w
        return x

    fits = {}
    for kind, (er, ep) in (("white", (rng.standard_normal(n), rng.standard_normal(n))),
                           ("stretches", (stretches(), stretches()))):
        down = down_in_body(f["roll"] + tilt * er, f["pitch"] + tilt * ep)
        fits[kind] = fit_aided(raw, down, NED_UT, current, heading_rad=heading, time_s=f["time_s"])
    sigma = {k: np.linalg.norm(r.offset_std) for k, r in fits.items()}
    assert sigma["stretches"] > 1.8 * sigma["white"]
    assert np.linalg.norm(fits["stretches"].calibration.offset - truth.offset) < 2 * sigma["stretches"]


def test_white_tilt_noise_does_not_bias_the_down_axis_offset():
    """Noise on roll/pitch is noise in the regressor ĝ (errors in variables): with the tilt term
    held in the weights the fit shrinks what multiplies it, the vertical field in the heading
    equation, and the weakly determined down-axis offset follows (−0.56 µT mean here, twenty
    times the quiet sensor's noise). With the tilt term in G (it depends on θ) it is unbiased."""
    z_errors = []
    for seed in range(1, 5):
        raw, _down, current, truth, _k, _i, f = _flight(seed=seed, noise_ut=0.05)
        rng = np.random.default_rng(100 + seed)
        heading = _gyro_heading(f, rng)
        tilt = np.radians(0.5)
        down = down_in_body(f["roll"] + tilt * rng.standard_normal(len(raw)),
                            f["pitch"] + tilt * rng.standard_normal(len(raw)))
        res = fit_aided(raw, down, NED_UT, current, heading_rad=heading, time_s=f["time_s"])
        z_errors.append(res.calibration.offset[2] - truth.offset[2])
        assert abs(z_errors[-1]) < 3 * res.offset_std[2] + 0.05
    assert abs(np.mean(z_errors)) < 0.15


def _correlation_time_by_definition(x: np.ndarray, group: np.ndarray) -> float:
    """τ = 1 + 2 Σ ρ_k up to Sokal's window, each ρ_k summed pair by pair within a group."""
    c0 = float(np.mean(x**2))
    lags = min(200, int(np.bincount(np.unique(group, return_inverse=True)[1]).max()) - 1)
    tau = 1.0
    for k in range(1, lags + 1):
        same = group[:-k] == group[k:]
        tau += 2.0 * float(np.sum((x[:-k] * x[k:])[same])) / (int(same.sum()) * c0)
        if k >= 5.0 * tau:
            break
    return max(tau, 1.0)


def test_correlation_time_direct_and_fft_sums_agree_with_the_definition():
    """The first lags are summed directly (where white residuals' window closes), longer windows
    come from the FFT: both give τ as defined, pairs never crossing a group."""
    from gcs_magcal.fit.aided import _DIRECT_LAGS, correlation_time

    rng = np.random.default_rng(4)
    group = np.repeat(np.arange(40), rng.integers(20, 150, 40))
    n = len(group)
    white = rng.standard_normal(n)
    slow = np.zeros(n)  # AR(1) correlated over ~20 samples: its window closes past the direct lags
    for i, w in enumerate(rng.standard_normal(n)[1:], start=1):
        slow[i] = 0.95 * slow[i - 1] + w
    for x in (white, slow):
        assert correlation_time(x, group) == pytest.approx(_correlation_time_by_definition(x, group), rel=1e-9)
    assert correlation_time(slow, group) > _DIRECT_LAGS / 5.0

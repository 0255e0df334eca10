"""What a live session spends its CPU on: the live fit only when the samples say something new,
the sphere first, sections binned once, the screen redrawn at a bounded rate, and each sample
decoded and judged on plain floats with the bits of the numpy forms."""

import io
import time

import numpy as np
import pytest
from rich.console import Console
from test_firmware_ardupilot import vehicle_params
from test_firmware_px4 import slot_params
from test_firmware_wire import raw_imu, scaled_imu
from test_session_machine import FIELD_NED_UT, PARAMS, TRUE, raw_samples, sample
from test_ui_terminal import snapshot

from gcs_magcal import events as ev
from gcs_magcal.coach.coverage import NUM_DISPLAY_CELLS, CoverageMap, display_cells_of, sections_of
from gcs_magcal.firmware import MagDecoder, get_firmware
from gcs_magcal.firmware.base import counts_to_ut, counts_to_ut_row
from gcs_magcal.firmware.decoder import mag_columns
from gcs_magcal.session.machine import CalibrationSession, SessionConfig, State
from gcs_magcal.session.runner import coach_factory_for
from gcs_magcal.ui.terminal import TerminalView


def live_session() -> CalibrationSession:
    config = SessionConfig()
    session = CalibrationSession(get_firmware("ardupilot"), config=config, coach_factory=coach_factory_for(config),
                                 field_ned_ut=FIELD_NED_UT)
    session.handle(ev.Connected("ardupilot", 1))
    session.handle(ev.ParamsRead(PARAMS))
    return session


def count_fits(session: CalibrationSession, samples: np.ndarray, start_us: int, dt_us: int = 20_000) -> int:
    """Feed ``samples`` at 50 Hz from ``start_us``; how many live fits were made meanwhile."""
    track, fits, last = session.tracks[0], 0, session.tracks[0].fit
    for k, raw in enumerate(samples):
        session.handle(sample(start_us + dt_us * k, raw))
        if track.fit is not last:
            fits, last = fits + 1, track.fit
    return fits


def one_region(n: int, seed: int = 3) -> np.ndarray:
    """Raw readings of a vehicle held within ~3° of one attitude (noise 0.2 µT)."""
    rng = np.random.default_rng(seed)
    d = np.array([0.3, -0.5, 0.81]) + rng.normal(0.0, 0.03, (n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return TRUE.uncorrect(d * TRUE.field_strength + rng.normal(0.0, 0.2, (n, 3)))


def test_no_live_fit_while_the_vehicle_dwells_where_it_has_been():
    session = live_session()
    raw = raw_samples(2000)
    lower_half = raw[TRUE.correct(raw)[:, 2] > 0][:600]  # 12 s turned with the field through the belly only
    assert count_fits(session, lower_half, 20_000) >= 5
    track = session.tracks[0]
    assert session.state is State.COLLECT and track.coverage.n_lit < 60
    lit, advised = track.coverage.n_lit, track.advice
    # 8 s held in a place already seen: no new direction, 400 samples more (not a quarter more);
    # a fit each second would be 8 fits of the same answer
    assert count_fits(session, one_region(400), 20_000 * 601) <= 2
    assert track.coverage.n_lit == lit
    assert track.advice is not advised  # the coach still advised every second


def test_live_fit_is_the_sphere_until_a_third_of_the_sphere_is_seen():
    session = live_session()
    track = session.tracks[0]
    rng = np.random.default_rng(5)
    d = rng.normal(size=(600, 3))
    d[:, 2] = np.abs(d[:, 2]) + 2.5  # a cap of directions around +z: a few sections only
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    models = []
    for k, raw in enumerate(TRUE.uncorrect(d * TRUE.field_strength + rng.normal(0.0, 0.2, (600, 3)))):
        session.handle(sample(20_000 * (k + 1), raw))
        if track.fit is not None and (not models or models[-1][0] is not track.fit):
            models.append((track.fit, track.fit.model))
    assert track.coverage.n_lit < 24 and len(models) >= 5
    assert {m for _, m in models} == {"offset"}
    count_fits(session, raw_samples(1500), 20_000 * 601)
    assert track.coverage.n_lit >= 24 and track.fit.model == "full"


def test_final_fit_bins_every_sample_with_the_final_estimate():
    session = live_session()
    count_fits(session, raw_samples(1200), 20_000)
    track = session.tracks[0]
    estimate = track.coverage.calibration
    cached, _ = track.section_cache
    assert len(cached) <= track.n_samples  # the live fits binned only what had arrived
    exact = session._sections(track, track.raw[:], exact=True)
    assert np.array_equal(exact, sections_of(track.coverage.directions(track.raw[:])))
    assert track.coverage.calibration is estimate


def test_coverage_counts_follow_samples_and_a_new_estimate():
    cov = CoverageMap()
    raw = raw_samples(800)
    for row in raw[:400]:
        cov.add(row)
        assert cov.section_counts.sum() == cov.n_kept  # asked after every sample, as the coach does
    for row in raw[400:]:
        cov.add(row)
    cov.recentre(TRUE)  # every kept sample is binned again, with the new estimate
    cells = display_cells_of(cov.directions())
    assert (cells >= 0).all()
    assert np.array_equal(cov.display_mask, np.bincount(cells, minlength=NUM_DISPLAY_CELLS) > 0)
    assert np.array_equal(cov.section_counts, np.bincount(sections_of(cov.directions()), minlength=80))


class CountingView(TerminalView):
    draws = 0

    def _renderable(self):
        self.draws += 1
        return super()._renderable()


def test_terminal_redraws_at_most_refresh_hz_and_only_for_a_new_snapshot():
    view = CountingView(Console(file=io.StringIO(), force_terminal=True, width=80, height=24), refresh_hz=20)
    snapshots = [snapshot(seconds=3.0 + k * 0.1) for k in range(50)]
    with view:
        view.update(snapshots[0])
        time.sleep(0.5)  # ten refresh periods, one snapshot
        unchanged = view.draws
        start = time.monotonic()
        for status in snapshots:  # 100 snapshots a second
            view.update(status)
            time.sleep(0.01)
        elapsed = time.monotonic() - start
        updated = view.draws - unchanged
    assert unchanged <= 3  # the first drawing (and "waiting"), not one per period
    assert 3 <= updated <= elapsed * 20 + 3  # bounded by the refresh rate, not by the 50 updates


# -- the per-sample path on plain floats: the same bits as the numpy forms --------------------------

def _mag_message(message: str, k: int, counts) -> object:
    if message == "RAW_IMU":
        return raw_imu(k * 10_000 + 1, counts)
    return scaled_imu({"SCALED_IMU": 1, "SCALED_IMU2": 2, "SCALED_IMU3": 3}[message], k * 10 + 1, counts)


def test_one_readings_counts_give_the_bits_of_the_bulk_conversion():
    counts = np.array([0, 1, -1, 7, -7, 32767, -32768, 1234, -4321], dtype=float)
    for rounding in ("toward_zero", "nearest"):
        for ut_per_count in (0.1, 100.0 / 1e3, 1e-3 * 100):
            bulk = counts_to_ut(counts, ut_per_count, rounding)
            assert np.array_equal(np.array(counts_to_ut_row(counts.tolist(), ut_per_count, rounding)), bulk)


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_the_live_decode_gives_the_bits_of_the_bulk_decode(autopilot):
    # MagDecoder.decode (a message at a time, plain floats) against the fast reader's path
    # (mag_columns over the columns, then unapply_rows in numpy): equal samples, bit for bit
    fw = get_firmware(autopilot)
    if autopilot == "ardupilot":
        params = {**vehicle_params(0, ofs=(100, 200, 300), dia=(1.0, 1.1, 1.2), odi=(0.004, 0.005, 0.005)),
                  **vehicle_params(1, ofs=(-40, 20, 7), dia=(0.97, 1.02, 1.01), odi=(-0.01, 0.0, 0.02), scale=1.03),
                  **vehicle_params(2, ofs=(3, -9, 150))}
    else:
        params = {**slot_params(0, 197388, off=(0.1, -0.05, 0.2), scale=(1.2, 0.9, 1.05), odiag=(0.01, 0, -0.02)),
                  **slot_params(1, 197644, off=(-0.3, 0.02, 0.0)), **slot_params(2, 396825)}
    decoder = MagDecoder(fw.for_vehicle(params, complete=True), params)
    rng = np.random.default_rng(4)
    for message in fw.mag_messages:
        counts = rng.integers(-3000, 3000, size=(300, 3))
        counts[:4] = [[0, 0, 0], [0, 5, 0], [-1, 0, 1], [-7, -8, -9]]  # an absent compass, zero axes, signs
        live = [decoder.decode(_mag_message(message, k, c)) for k, c in enumerate(counts)]
        inst = next(i for i in fw.profile.instances if i["message"] == message)
        columns = {f: counts[:, a] for a, f in enumerate(inst["fields"])}
        columns[inst["time_field"]] = np.array([getattr(_mag_message(message, k, (1, 1, 1)), inst["time_field"])
                                                for k in range(len(counts))])
        index, time_us, streamed, present = mag_columns(fw, message, columns)
        raw, known, _ = decoder.unapply_rows(index, streamed[present])
        assert [s is not None for s in live] == present.tolist() and not present[0]
        got = [s for s in live if s is not None]
        assert known and all(s.calibration_known and s.instance == index for s in got)
        assert [s.time_us for s in got] == time_us[present].tolist()
        assert np.array_equal(np.array([s.streamed_ut for s in got]), streamed[present])
        assert np.array_equal(np.array([s.raw_ut for s in got]), raw)
        # ArduPilot streams the corrected field: the calibration in force was un-applied (PX4 streams it raw)
        assert (np.abs(raw - streamed[present]).max() > 1.0) == (autopilot == "ardupilot")


def test_the_coachs_one_correction_a_sample_is_the_coverages_direction_and_field_check():
    # the coach corrects each sample once (direction and strength together): the same bits as
    # CoverageMap.direction and |A (x − b)| / H, before and after the estimate moves
    coverage = CoverageMap()
    coach = coach_factory_for(SessionConfig())()
    raw = raw_samples(600, seed=9)
    for k, x in enumerate(raw):
        if k == 300:
            coverage.recentre(TRUE)
        coverage.add(x)
        coach.observe_sample(20_000 * k, x, coverage)
        assert np.array_equal(coach._last_dir, coverage.direction(x))
        if k >= 300:  # the field is judged on an estimate that rests on a fair part of the sphere
            assert coach._field_ratio == float(np.linalg.norm(TRUE.correct(x))) / TRUE.field_strength
    assert coverage.n_lit >= 24

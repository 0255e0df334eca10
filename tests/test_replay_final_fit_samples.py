"""The final fit's samples: every distinct reading binned once, as binning every reading would.

ArduPilot's RAW_IMU at 20 Hz repeats its 10 Hz compass read (ardupilot-sitl README "Duplicate
samples"): the final fit drops the repeats, undoes the averaging's shrink on the distinct
readings (fit.averaging), and bins (for the even spread) only them; a repeat's section is its
predecessor's. The sections the live fits keep between fits must still cover every accepted
sample.
"""

from pathlib import Path

import numpy as np

from gcs_magcal.coach.coverage import even_rows, sections_of
from gcs_magcal.fit.averaging import undo_averaging_shrink
from gcs_magcal.replay import replay
from gcs_magcal.session.machine import SessionConfig

RECORDING = Path(__file__).resolve().parents[1] / "recordings" / "onboard_poses_noisy.tlog"  # real ArduPilot SITL


def test_final_fit_samples_equal_binning_every_reading() -> None:
    session, _ = replay(RECORDING)
    assert session.fits
    for track in session.tracks.values():
        raw = np.asarray(track.raw, dtype=float).reshape(-1, 3)
        repeat = np.r_[False, np.all(raw[1:] == raw[:-1], axis=1)]
        assert repeat.any()  # the recording has the repeats this is about
        cached, binned_with = track.section_cache
        v = binned_with.correct(raw)
        every = sections_of(v / np.linalg.norm(v, axis=1, keepdims=True))
        np.testing.assert_array_equal(cached, every)  # one section per accepted sample, as before
        rows = even_rows(every[~repeat], max_rows=SessionConfig().final_fit_max_samples)
        # ArduPilot averages its compass over each read: a turning vehicle's values come out short,
        # and are lengthened back about the centre (fit.averaging) by a few hundredths of a µT
        times = np.asarray(track.times_us, dtype=float)[~repeat] * 1e-6
        distinct = undo_averaging_shrink(raw[~repeat], times, track.coverage.calibration.offset)
        # (about the centre in force when the final fit ran: the one after it differs by a little)
        np.testing.assert_allclose(track.fit_samples_ut, distinct[rows], rtol=0, atol=1e-3)
        moved = np.linalg.norm(distinct[rows] - raw[~repeat][rows], axis=1)
        assert 0.0 < np.median(moved) < 0.1 and moved.max() < 3.0

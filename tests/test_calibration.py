import numpy as np
import pytest

from gcs_magcal import Calibration


def test_correct_uncorrect_round_trip():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(3, 3))
    A = m @ m.T + 3 * np.eye(3)
    cal = Calibration(np.array([10.0, -20.0, 5.0]), A, 50.0)
    raw = rng.normal(size=(20, 3)) * 40
    assert np.allclose(cal.uncorrect(cal.correct(raw)), raw)
    assert np.allclose(cal.correct(raw[0]), A @ (raw[0] - cal.offset))


def test_dict_round_trip_and_rejects_nan():
    cal = Calibration.identity(48.0)
    back = Calibration.from_dict(cal.to_dict())
    assert np.array_equal(back.matrix, cal.matrix) and back.field_strength == 48.0
    with pytest.raises(ValueError):
        Calibration(np.array([np.nan, 0, 0]), np.eye(3), 50.0)

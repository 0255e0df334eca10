import datetime as dt

import numpy as np
import pytest

from gcs_magcal.geomag import earth_field

DATE = dt.date(2026, 12, 12)


def test_zurich_field_matches_igrf_sign_conventions():
    f = earth_field(47.397742, 8.545594, 488.0, DATE)
    # Northern hemisphere: field points north and down (positive D in NED), ~48 µT.
    assert 46.0 < f.strength_ut < 51.0
    assert f.ned_ut[0] > 20.0 and f.ned_ut[2] > 40.0
    assert 60.0 < f.inclination_deg < 66.0
    assert 0.0 < f.declination_deg < 5.0  # Zurich: slightly east


def test_southern_hemisphere_points_up():
    f = earth_field(-35.3, 149.1, 600.0, DATE)  # Canberra
    assert f.ned_ut[2] < 0.0 and f.inclination_deg < -60.0
    assert f.declination_deg > 10.0


def test_rejects_bad_position():
    with pytest.raises(ValueError):
        earth_field(95.0, 0.0)
    assert np.isfinite(earth_field(0.0, 0.0, 0.0, DATE).strength_ut)

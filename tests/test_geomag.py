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


def test_matches_ppigrf_everywhere():
    """The numpy evaluation agrees with ppigrf.igrf (the reference implementation) to 1e-6 µT."""
    import ppigrf

    rng = np.random.default_rng(7)
    for _ in range(25):
        lat, lon, alt_km = rng.uniform(-89, 89), rng.uniform(-180, 360), rng.uniform(-0.4, 12.0)
        day = dt.date(int(rng.integers(1995, 2030)), int(rng.integers(1, 13)), int(rng.integers(1, 29)))
        f = earth_field(lat, lon, alt_km * 1000.0, day)  # rounded to 0.01°, 100 m: compare at the same point
        east, north, up = ppigrf.igrf(round(lon, 2), round(lat, 2), round(alt_km, 1),
                                      dt.datetime(day.year, day.month, day.day))
        reference = np.array([north.ravel()[0], east.ravel()[0], -up.ravel()[0]]) / 1000.0
        np.testing.assert_allclose(f.ned_ut, reference, rtol=0, atol=1e-6)


def test_the_field_does_not_import_pandas():
    """ppigrf imports pandas (about half a second of CPU): a replay needs only its coefficients."""
    import subprocess
    import sys

    code = ("import sys; from gcs_magcal.geomag import earth_field; earth_field(47.4, 8.5, 500.0); "
            "assert 'pandas' not in sys.modules and 'ppigrf' not in sys.modules, sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True)

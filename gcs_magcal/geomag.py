"""Expected Earth field at a position and date, from the IGRF model (via ``ppigrf``).

IGRF gives the geodetic east/north/up components in nT; the tool works in µT and the
aerospace NED frame, so ``ned_ut = (Bn, Be, −Bu) / 1000``. Total intensity H = |ned_ut| is the
sphere radius the fitter anchors its matrix to (seed eq. 3.8: H_m from IGRF), inclination is
atan2(down, horizontal), declination atan2(east, north).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class EarthField:
    """The reference field at one place: NED vector (µT) and the usual derived angles."""

    ned_ut: NDArray[np.float64]

    @property
    def strength_ut(self) -> float:
        return float(np.linalg.norm(self.ned_ut))

    @property
    def inclination_deg(self) -> float:
        north, east, down = self.ned_ut
        return math.degrees(math.atan2(down, math.hypot(north, east)))

    @property
    def declination_deg(self) -> float:
        north, east, _ = self.ned_ut
        return math.degrees(math.atan2(east, north))


@lru_cache(maxsize=64)
def _igrf_ned_ut(lat_deg: float, lon_deg: float, alt_km: float, date: dt.date) -> tuple[float, float, float]:
    import ppigrf  # pandas-backed and slow to import: only when a field is actually needed

    east_nt, north_nt, up_nt = ppigrf.igrf(lon_deg, lat_deg, alt_km, dt.datetime(date.year, date.month, date.day))
    return (float(north_nt.ravel()[0]) / 1000.0, float(east_nt.ravel()[0]) / 1000.0,
            -float(up_nt.ravel()[0]) / 1000.0)


def earth_field(lat_deg: float, lon_deg: float, alt_m: float = 0.0, date: dt.date | None = None) -> EarthField:
    """IGRF field at geodetic latitude/longitude (degrees) and altitude (m above the ellipsoid).

    Positions are rounded to 0.01° and 100 m before the model is evaluated: the field changes by
    well under 0.1 µT over that distance, and the cache then serves a moving vehicle.
    """
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 360.0):
        raise ValueError(f"position out of range: lat {lat_deg}, lon {lon_deg}")
    day = date or dt.date.today()
    ned = _igrf_ned_ut(round(lat_deg, 2), round(lon_deg, 2), round(alt_m / 1000.0, 1), day)
    return EarthField(np.array(ned))

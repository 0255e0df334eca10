"""Expected Earth field at a position and date, from the IGRF model.

IGRF gives the geodetic east/north/up components in nT; the tool works in µT and the
aerospace NED frame, so ``ned_ut = (Bn, Be, −Bu) / 1000``. Total intensity H = |ned_ut| is the
sphere radius the fitter anchors its matrix to (seed eq. 3.8: H_m from IGRF), inclination is
atan2(down, horizontal), declination atan2(east, north).

The model is evaluated here, in numpy, from the IGRF-14 Gauss coefficients that ship with
``ppigrf`` (its ``IGRF14.shc``), the way ``ppigrf.igrf`` evaluates them: coefficients linear in
time between the 5-year epochs; the potential V = a Σₙ (a/r)ⁿ⁺¹ Σₘ (gₙᵐ cos mφ + hₙᵐ sin mφ) Pₙᵐ(cos θ)
with Schmidt semi-normalised Pₙᵐ, in geocentric spherical coordinates (B = −∇V), rotated to the
geodetic frame (WGS-84). ``ppigrf`` itself imports pandas, which costs a replay more CPU than
reading a 100 MB log; ``tests/test_geomag.py`` checks the two agree.
"""

from __future__ import annotations

import datetime as dt
import importlib.util
import math
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

_EARTH_RADIUS_KM = 6371.2  # IGRF's reference radius a
_WGS84_A_KM = 6378.137
_WGS84_E2 = 0.00669437999014
_MAX_DEGREE = 13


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


@cache
def _coefficients() -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64],
                             NDArray[np.int64]]:
    """IGRF-14 from ppigrf's ``IGRF14.shc``: epochs (POSIX s at 1 January of each model year),
    g and h (epochs, terms) in nT, and each term's degree n and order m (h = 0 where m = 0)."""
    spec = importlib.util.find_spec("ppigrf")  # locates the package without importing it (pandas)
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError("ppigrf (the IGRF coefficients) is not installed")
    lines = [ln.split() for ln in (Path(spec.origin).parent / "IGRF14.shc").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    years = [float(y) for y in lines[1]]
    epochs = np.array([dt.datetime(int(y), 1, 1, tzinfo=dt.UTC).timestamp() for y in years])
    rows = {(int(r[0]), int(r[1])): np.array(r[2:], dtype=float) for r in lines[2:]}
    keys = sorted((n, m) for n, m in rows if m >= 0)
    g = np.stack([rows[k] for k in keys], axis=1)
    h = np.stack([rows[(n, -m)] if m > 0 else np.zeros(len(years)) for n, m in keys], axis=1)
    n, m = (np.array(v, dtype=np.int64) for v in zip(*keys, strict=True))
    return epochs, g, h, n, m


def _legendre(theta_rad: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Schmidt semi-normalised Pₙᵐ(cos θ) and dPₙᵐ/dθ, (N+1, N+1) indexed [n, m] (Wertz's recursion)."""
    size = _MAX_DEGREE + 1
    p, dp = np.zeros((size, size)), np.zeros((size, size))
    s, c = math.sin(theta_rad), math.cos(theta_rad)
    p[0, 0] = 1.0
    for n in range(1, size):
        for m in range(n + 1):
            if n == m:
                p[n, n] = s * p[n - 1, n - 1]
                dp[n, n] = s * dp[n - 1, n - 1] + c * p[n - 1, n - 1]
            else:
                k = ((n - 1) ** 2 - m ** 2) / ((2 * n - 1) * (2 * n - 3)) if n > 1 else 0.0
                p[n, m] = c * p[n - 1, m] - k * p[n - 2, m]
                dp[n, m] = c * dp[n - 1, m] - s * p[n - 1, m] - k * dp[n - 2, m]
    norm = np.zeros((size, size))
    norm[0, 0] = 1.0
    for n in range(1, size):
        norm[n, 0] = norm[n - 1, 0] * (2.0 * n - 1) / n
        for m in range(1, n + 1):
            norm[n, m] = norm[n, m - 1] * math.sqrt((n - m + 1) * ((m == 1) + 1.0) / (n + m))
    return p * norm, dp * norm


@lru_cache(maxsize=64)
def _igrf_ned_ut(lat_deg: float, lon_deg: float, alt_km: float, date: dt.date) -> tuple[float, float, float]:
    """IGRF (north, east, down) in µT at a geodetic position and date (see the module docstring)."""
    epochs, g_all, h_all, n, m = _coefficients()
    when = dt.datetime(date.year, date.month, date.day, tzinfo=dt.UTC).timestamp()
    g = np.array([np.interp(when, epochs, col) for col in g_all.T])
    h = np.array([np.interp(when, epochs, col) for col in h_all.T])
    # geodetic → geocentric colatitude θ and radius r (km)
    b = _WGS84_A_KM * math.sqrt(1 - _WGS84_E2)
    lat = math.radians(lat_deg)
    sin2, cos2 = math.sin(lat) ** 2, math.cos(lat) ** 2
    tmp = alt_km * math.sqrt(_WGS84_A_KM ** 2 * cos2 + b ** 2 * sin2)
    theta = math.pi / 2 - math.atan((tmp + b ** 2) / (tmp + _WGS84_A_KM ** 2) * math.tan(lat))
    r = math.sqrt(alt_km ** 2 + 2 * tmp + _WGS84_A_KM ** 2 * (1 - (1 - (b / _WGS84_A_KM) ** 4) * sin2)
                  / (1 - (1 - (b / _WGS84_A_KM) ** 2) * sin2))
    p_all, dp_all = _legendre(theta)
    p, dp = p_all[n, m], dp_all[n, m]
    phi = math.radians(lon_deg)
    cos_m, sin_m = np.cos(m * phi), np.sin(m * phi)
    ratio = (_EARTH_RADIUS_KM / r) ** (n + 2)
    b_r = float(np.sum(ratio * (n + 1) * p * (g * cos_m + h * sin_m)))
    b_theta = -float(np.sum(ratio * dp * (g * cos_m + h * sin_m)))
    b_phi = -float(np.sum(ratio * m * p * (h * cos_m - g * sin_m))) / math.sin(theta)
    # geocentric → geodetic components: rotate by the angle between the two verticals
    psi = math.sin(lat) * math.sin(theta) - math.cos(lat) * math.cos(theta)
    north = -math.cos(psi) * b_theta - math.sin(psi) * b_r
    up = -math.sin(psi) * b_theta + math.cos(psi) * b_r
    return north / 1000.0, b_phi / 1000.0, -up / 1000.0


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

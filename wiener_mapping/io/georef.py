"""Georeferencing of the map frame: a transverse Mercator projection about ``map_origin``
(docs/vehicle.md §4), without a projection library.

The ``map`` frame's (east, north) metres are taken to be the easting and northing of a
transverse Mercator projection on the WGS 84 ellipsoid whose central meridian and latitude of
origin pass through ``map_origin`` (scale 1, no false easting or northing). Within a few
kilometres of the origin this is the local ENU tangent plane to better than a millimetre
(the scale error of the projection grows as ``x²/(2R²)``: 1.2·10⁻⁸ at 1 km), and it is a
projection every GIS knows, so ``map.nc`` states it as a CF ``grid_mapping``.

The conversions use Krüger's series to sixth order in the third flattening n (the form of
Karney, *Transverse Mercator with an accuracy of a few nanometers*, 2011), accurate to well
below a millimetre within thousands of kilometres of the central meridian; the latitude comes
from the conformal latitude by Newton's method. ``test/io/test_georef.py`` checks them against
pyproj.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

__all__ = ['WGS84_A', 'WGS84_INVERSE_FLATTENING', 'MapOrigin', 'depth_standard_name',
           'grid_mapping_attributes', 'tm_forward', 'tm_inverse', 'wkt']

WGS84_A: Final = 6378137.0
WGS84_INVERSE_FLATTENING: Final = 298.257223563

_F = 1.0 / WGS84_INVERSE_FLATTENING
_E2 = _F * (2.0 - _F)
_E = math.sqrt(_E2)
_N = _F / (2.0 - _F)
_A_RECT = WGS84_A / (1.0 + _N) * (1.0 + _N ** 2 / 4 + _N ** 4 / 64 + _N ** 6 / 256)
_n = _N
_ALPHA = (
    _n / 2 - 2 * _n ** 2 / 3 + 5 * _n ** 3 / 16 + 41 * _n ** 4 / 180 - 127 * _n ** 5 / 288
    + 7891 * _n ** 6 / 37800,
    13 * _n ** 2 / 48 - 3 * _n ** 3 / 5 + 557 * _n ** 4 / 1440 + 281 * _n ** 5 / 630
    - 1983433 * _n ** 6 / 1935360,
    61 * _n ** 3 / 240 - 103 * _n ** 4 / 140 + 15061 * _n ** 5 / 26880
    + 167603 * _n ** 6 / 181440,
    49561 * _n ** 4 / 161280 - 179 * _n ** 5 / 168 + 6601661 * _n ** 6 / 7257600,
    34729 * _n ** 5 / 80640 - 3418889 * _n ** 6 / 1995840,
    212378941 * _n ** 6 / 319334400,
)
_BETA = (
    _n / 2 - 2 * _n ** 2 / 3 + 37 * _n ** 3 / 96 - _n ** 4 / 360 - 81 * _n ** 5 / 512
    + 96199 * _n ** 6 / 604800,
    _n ** 2 / 48 + _n ** 3 / 15 - 437 * _n ** 4 / 1440 + 46 * _n ** 5 / 105
    - 1118711 * _n ** 6 / 3870720,
    17 * _n ** 3 / 480 - 37 * _n ** 4 / 840 - 209 * _n ** 5 / 4480 + 5569 * _n ** 6 / 90720,
    4397 * _n ** 4 / 161280 - 11 * _n ** 5 / 504 - 830251 * _n ** 6 / 7257600,
    4583 * _n ** 5 / 161280 - 108847 * _n ** 6 / 3991680,
    20648693 * _n ** 6 / 638668800,
)


def _conformal_tan(phi: np.ndarray) -> np.ndarray:
    """``τ' = tan χ`` of the conformal latitude χ of the geodetic latitude ``phi`` (rad)."""
    tau = np.tan(phi)
    sigma = np.sinh(_E * np.arctanh(_E * tau / np.sqrt(1.0 + tau * tau)))
    return tau * np.sqrt(1.0 + sigma * sigma) - sigma * np.sqrt(1.0 + tau * tau)


def _gauss_krueger(lat: np.ndarray, dlon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Easting and northing (m) from the equator on the central meridian, for latitudes and
    longitude differences in radians."""
    tp = _conformal_tan(lat)
    xi_p = np.arctan2(tp, np.cos(dlon))
    eta_p = np.arcsinh(np.sin(dlon) / np.sqrt(tp * tp + np.cos(dlon) ** 2))
    xi, eta = xi_p.copy(), eta_p.copy()
    for j, a in enumerate(_ALPHA, 1):
        xi += a * np.sin(2 * j * xi_p) * np.cosh(2 * j * eta_p)
        eta += a * np.cos(2 * j * xi_p) * np.sinh(2 * j * eta_p)
    return _A_RECT * eta, _A_RECT * xi


def tm_forward(lat_deg: object, lon_deg: object, lat0_deg: float,
               lon0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """``(x east, y north)`` in metres of geographic points (degrees, WGS 84) in the transverse
    Mercator projection about ``(lat0, lon0)`` (scale 1, the origin at (0, 0))."""
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    dlon = np.radians(np.asarray(lon_deg, dtype=float) - lon0_deg)
    x, y = _gauss_krueger(lat, dlon)
    _, y0 = _gauss_krueger(np.radians(np.asarray(lat0_deg, dtype=float)), np.zeros(()))
    return x, y - y0


def tm_inverse(x: object, y: object, lat0_deg: float,
               lon0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """``(latitude, longitude)`` in degrees (WGS 84) of map-frame points ``x`` east and ``y``
    north (m) in the transverse Mercator projection about ``(lat0, lon0)``."""
    _, y0 = _gauss_krueger(np.radians(np.asarray(lat0_deg, dtype=float)), np.zeros(()))
    eta = np.asarray(x, dtype=float) / _A_RECT
    xi = (np.asarray(y, dtype=float) + y0) / _A_RECT
    xi_p, eta_p = xi.copy(), eta.copy()
    for j, b in enumerate(_BETA, 1):
        xi_p -= b * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
        eta_p -= b * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
    tp = np.sin(xi_p) / np.sqrt(np.sinh(eta_p) ** 2 + np.cos(xi_p) ** 2)
    dlon = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    tau = tp.copy()
    for _ in range(6):                          # Newton on τ' (τ), quadratic convergence
        tpi = _conformal_tan(np.arctan(tau))
        dtau = ((tp - tpi) / np.sqrt(1.0 + tpi * tpi)
                * (1.0 + (1.0 - _E2) * tau * tau) / ((1.0 - _E2) * np.sqrt(1.0 + tau * tau)))
        tau = tau + dtau
    return np.degrees(np.arctan(tau)), lon0_deg + np.degrees(dlon)


@dataclass(frozen=True)
class MapOrigin:
    """Where the map frame lies on the Earth (recorded in every product).

    Attributes:
        latitude, longitude: the map frame's origin, degrees (WGS 84).
    """

    latitude: float
    longitude: float


def grid_mapping_attributes(origin: MapOrigin) -> dict[str, object]:
    """CF ``grid_mapping`` attributes of the map frame's transverse Mercator projection."""
    return {
        'grid_mapping_name': 'transverse_mercator',
        'longitude_of_central_meridian': float(origin.longitude),
        'latitude_of_projection_origin': float(origin.latitude),
        'scale_factor_at_central_meridian': 1.0,
        'false_easting': 0.0,
        'false_northing': 0.0,
        'semi_major_axis': WGS84_A,
        'inverse_flattening': WGS84_INVERSE_FLATTENING,
        'longitude_of_prime_meridian': 0.0,
        'crs_wkt': wkt(origin),
    }


def wkt(origin: MapOrigin) -> str:
    """OGC WKT 1 of the map frame's transverse Mercator projection about ``origin``."""
    return (
        'PROJCS["wiener_mapping local transverse Mercator",GEOGCS["WGS 84",DATUM["WGS_1984",'
        f'SPHEROID["WGS 84",{WGS84_A},{WGS84_INVERSE_FLATTENING}]],PRIMEM["Greenwich",0],'
        'UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],'
        f'PARAMETER["latitude_of_origin",{origin.latitude!r}],'
        f'PARAMETER["central_meridian",{origin.longitude!r}],'
        'PARAMETER["scale_factor",1],PARAMETER["false_easting",0],'
        'PARAMETER["false_northing",0],UNIT["metre",1],AXIS["Easting",EAST],'
        'AXIS["Northing",NORTH]]')


#: CF standard names of a sea-floor depth below the named vertical datums.
_DATUM_STANDARD_NAMES: Final = {
    'sea_surface': 'sea_floor_depth_below_sea_surface',
    'mean_sea_level': 'sea_floor_depth_below_mean_sea_level',
    'geoid': 'sea_floor_depth_below_geoid',
    'reference_ellipsoid': 'sea_floor_depth_below_reference_ellipsoid',
}


def depth_standard_name(datum: str | None) -> str | None:
    """The CF standard name of ``depth`` below ``datum`` (None: the sonar's plane, for which
    CF's name is ``height_above_sea_floor``; an unknown datum has no standard name)."""
    if datum is None:
        return 'height_above_sea_floor'
    return _DATUM_STANDARD_NAMES.get(datum.lower())

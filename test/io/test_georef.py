"""Georeferenced map products (docs/vehicle.md §4): lat/lon of the map frame, CF map.nc."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import line_survey_grid
from wiener_mapping.io.georef import MapOrigin, tm_forward, tm_inverse
from wiener_mapping.io.products import write_netcdf

ORIGIN = MapOrigin(59.91, 10.75)


def test_transverse_mercator_matches_pyproj_to_a_micrometre() -> None:
    pyproj = pytest.importorskip('pyproj')
    rng = np.random.default_rng(0)
    for lat0, lon0 in ((59.91, 10.75), (-33.9, 151.2), (0.0, -30.0), (78.2, 15.6)):
        x, y = rng.uniform(-20_000, 20_000, (2, 200))
        lat, lon = tm_inverse(x, y, lat0, lon0)
        crs = pyproj.CRS.from_proj4(f'+proj=tmerc +lat_0={lat0} +lon_0={lon0} +k=1 +x_0=0 '
                                    '+y_0=0 +ellps=WGS84 +units=m +no_defs')
        to_geo = pyproj.Transformer.from_crs(crs, 'EPSG:4326', always_xy=True)
        plon, plat = to_geo.transform(x, y)
        # 1e-11 degrees is about a micrometre
        np.testing.assert_allclose(lat, plat, atol=1e-11)
        np.testing.assert_allclose(lon, plon, atol=1e-11)
        fx, fy = tm_forward(lat, lon, lat0, lon0)
        np.testing.assert_allclose(fx, x, atol=1e-6)
        np.testing.assert_allclose(fy, y, atol=1e-6)


def test_the_origin_maps_to_itself_and_a_metre_north_is_a_metre() -> None:
    lat, lon = tm_inverse(np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]),
                          ORIGIN.latitude, ORIGIN.longitude)
    assert (lat[0], lon[0]) == pytest.approx((ORIGIN.latitude, ORIGIN.longitude), abs=1e-12)
    # closed form: the meridian's radius of curvature M and the normal radius N at lat0
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    s = np.sin(np.radians(ORIGIN.latitude))
    m = a * (1 - e2) / (1 - e2 * s * s) ** 1.5
    n = a / np.sqrt(1 - e2 * s * s)
    assert np.radians(lat[1] - lat[0]) * m == pytest.approx(1.0, rel=1e-6)
    assert np.radians(lon[2] - lon[0]) * n * np.cos(np.radians(ORIGIN.latitude)) == \
        pytest.approx(1.0, rel=1e-6)


def test_map_nc_opens_in_xarray_with_lat_lon_datum_and_mask(tmp_path: Path) -> None:
    xr = pytest.importorskip('xarray')
    mapper, grid = line_survey_grid()
    assert grid is not None and grid.observed is not None
    assert 0 < grid.observed.sum() < grid.observed.size
    path = tmp_path / 'map.nc'
    write_netcdf(path, grid, frame='map', title='t', history='h', theta=mapper.state.theta,
                 frequencies=mapper.basis.frequencies, origin=ORIGIN, datum='sea_surface')
    ds = xr.open_dataset(path, engine='scipy')
    assert ds.depth.attrs['standard_name'] == 'sea_floor_depth_below_sea_surface'
    assert ds.depth.attrs['grid_mapping'] == 'crs'
    assert ds.crs.attrs['grid_mapping_name'] == 'transverse_mercator'
    assert 'lat' in ds.coords and 'lon' in ds.coords
    xx, yy = np.meshgrid(ds.x.values, ds.y.values)
    lat, lon = tm_inverse(xx, yy, ORIGIN.latitude, ORIGIN.longitude)
    np.testing.assert_allclose(ds.lat.values, lat)
    np.testing.assert_allclose(ds.lon.values, lon)
    # unobserved cells are masked (NaN through _FillValue), observed ones hold the estimate
    mask = ds['mask'].values.astype(bool)
    obs = grid.observed.reshape(mask.shape)
    np.testing.assert_array_equal(mask, obs)
    assert np.isnan(ds.depth.values[~mask]).all()
    np.testing.assert_allclose(ds.depth.values[mask], grid.depth.reshape(mask.shape)[mask],
                               rtol=1e-6)
    ds.close()


#: Offline copies of the CF tables cfchecks reads (the entries map.nc uses), instead of its
#: download of the full tables.
CF_TABLES = Path(__file__).resolve().parents[1] / 'data' / 'cf'


def _cfchecks() -> str | None:
    exe = str(Path(sys.executable).with_name('cfchecks'))
    if not Path(exe).exists():
        exe = shutil.which('cfchecks') or ''
    if not exe:
        return None
    try:
        import cfunits  # noqa: F401 - needs the UDUNITS-2 library
    except (ImportError, FileNotFoundError, OSError):
        return None
    return exe


@pytest.mark.parametrize('georeferenced', [True, False])
def test_map_nc_passes_the_cf_checker(tmp_path: Path, georeferenced: bool) -> None:
    exe = _cfchecks()
    if exe is None:
        pytest.skip('cfchecker (and the UDUNITS-2 library) not installed: pip install '
                    'cfchecker; apt-get install libudunits2-0')
    mapper, grid = line_survey_grid()
    path = tmp_path / 'map.nc'
    write_netcdf(path, grid, frame='map', title='t', history='h', theta=mapper.state.theta,
                 frequencies=mapper.basis.frequencies,
                 origin=ORIGIN if georeferenced else None,
                 datum='sea_surface' if georeferenced else None)
    out = subprocess.run([exe, '-v', '1.8', '-s', str(CF_TABLES / 'cf-standard-name-table.xml'),
                          '-a', str(CF_TABLES / 'area-type-table.xml'),
                          '-r', str(CF_TABLES / 'standardized-region-list.xml'), str(path)],
                         capture_output=True, text=True, timeout=120)
    text = out.stdout + out.stderr
    assert 'ERRORS detected: 0' in text, text
    assert 'WARNINGS given: 0' in text, text

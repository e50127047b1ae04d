"""map.tif (wiener_mapping.io.geotiff): the map.nc grid, north-up, on the map frame's CRS."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helpers import line_survey_grid
from wiener_mapping.io.georef import MapOrigin, tm_inverse

ORIGIN = MapOrigin(-33.9, 151.2)


def test_map_tif_holds_the_grid_north_up_with_its_crs_and_nodata(tmp_path: Path) -> None:
    rasterio = pytest.importorskip('rasterio')
    pyproj = pytest.importorskip('pyproj')
    from wiener_mapping.io.geotiff import NODATA, write_geotiff

    grid = line_survey_grid()[1]
    assert grid is not None and grid.observed is not None
    path = tmp_path / 'map.tif'
    write_geotiff(path, grid, ORIGIN, datum='sea_surface')
    with rasterio.open(path) as src:
        depth, std = src.read(1), src.read(2)
        assert src.nodata == NODATA and src.count == 2
        assert src.tags()['vertical_datum'] == 'sea_surface'
        # every cell centre is a grid point: the first row is the northernmost one
        n = grid.x.shape[0]
        rows, cols = np.divmod(np.arange(n), depth.shape[1])
        a = src.transform
        c, r = cols + 0.5, depth.shape[0] - 1 - rows + 0.5
        xs, ys = a.a * c + a.b * r + a.c, a.d * c + a.e * r + a.f
        np.testing.assert_allclose(xs, grid.x, atol=1e-9)
        np.testing.assert_allclose(ys, grid.y, atol=1e-9)
        flat = depth[::-1].ravel()
        obs = grid.observed
        np.testing.assert_allclose(flat[obs], grid.depth[obs], rtol=1e-6)
        assert (flat[~obs] == NODATA).all() and (std[::-1].ravel()[~obs] == NODATA).all()
        # the CRS is the map frame's transverse Mercator: a GIS places the cells on WGS 84
        # where tm_inverse does
        to_geo = pyproj.Transformer.from_crs(pyproj.CRS.from_wkt(src.crs.to_wkt()),
                                             'EPSG:4326', always_xy=True)
        lon, lat = to_geo.transform(grid.x, grid.y)
        tlat, tlon = tm_inverse(grid.x, grid.y, ORIGIN.latitude, ORIGIN.longitude)
        np.testing.assert_allclose(lat, tlat, atol=1e-11)
        np.testing.assert_allclose(lon, tlon, atol=1e-11)


def test_an_unwritable_map_tif_is_an_os_error(tmp_path: Path) -> None:
    pytest.importorskip('rasterio')
    from wiener_mapping.io.geotiff import write_geotiff

    with pytest.raises(OSError):
        write_geotiff(tmp_path / 'missing' / 'map.tif', line_survey_grid()[1], ORIGIN)

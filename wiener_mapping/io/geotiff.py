"""GeoTIFF export of the seabed map, for GIS: ``map.tif`` (needs rasterio, the ``gis`` extra).

Two float32 bands on the grid of ``map.nc`` (:func:`wiener_mapping.io.products.write_netcdf`):
band 1 ``depth`` (m, positive down below the vertical datum), band 2 ``depth_std`` (m), with
the unobserved cells as ``nodata``. The rows run north-up as GIS expect (``map.nc`` stores y
increasing), and the raster's CRS is the map frame's transverse Mercator projection about
``map_origin`` (docs/vehicle.md §4) in the same WKT as ``map.nc``'s ``crs_wkt``. The affine
transform puts each cell centre on its ``map.nc`` coordinate: a cell is the area of one grid
spacing around its point (``AREA_OR_POINT=Area``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wiener_mapping.io.georef import MapOrigin, depth_standard_name, wkt
from wiener_mapping.io.products import grid_axes, grid_mask
from wiener_mapping.stream.mapper import SeabedGrid

__all__ = ['NODATA', 'write_geotiff']

#: ``nodata`` of both bands: a value no depth or standard error takes.
NODATA = -9999.0


def write_geotiff(path: Path, grid: SeabedGrid, origin: MapOrigin, *,
                  datum: str | None = None) -> None:
    """Write ``grid`` as a two-band GeoTIFF (depth, depth_std in metres) on the transverse
    Mercator CRS about ``origin``.

    Raises:
        ImportError: rasterio is not installed (``pip install wiener_mapping[gis]``).
        OSError: the file cannot be written.
    """
    import rasterio
    from rasterio.crs import CRS
    from rasterio.transform import Affine

    gx, gy, depth, std = grid_axes(grid)
    mask = grid_mask(grid)
    res = float(grid.resolution)
    # north-up rows: the last grid row (largest y) first
    bands = np.stack([np.where(mask, depth, NODATA), np.where(mask, std, NODATA)])[:, ::-1, :]
    transform = Affine(res, 0.0, float(gx[0]) - res / 2, 0.0, -res, float(gy[-1]) + res / 2)
    profile = {'driver': 'GTiff', 'width': gx.size, 'height': gy.size, 'count': 2,
               'dtype': 'float32', 'crs': CRS.from_wkt(wkt(origin)), 'transform': transform,
               'nodata': NODATA, 'compress': 'deflate'}
    name = depth_standard_name(datum)
    where = 'the survey plane (z = 0 at the sonar)' if datum is None else f'the {datum} datum'
    try:
        with rasterio.open(path, 'w', **profile) as dst:
            dst.write(bands.astype(np.float32))
            dst.set_band_description(1, f'depth below {where} (m, positive down)')
            dst.set_band_description(2, 'depth 1-sigma standard error (m)')
            dst.update_tags(AREA_OR_POINT='Area', vertical_datum=datum or 'survey_plane',
                            map_origin_latitude=repr(float(origin.latitude)),
                            map_origin_longitude=repr(float(origin.longitude)),
                            **({} if name is None else {'depth_standard_name': name}))
            dst.update_tags(1, units='m')
            dst.update_tags(2, units='m')
    except rasterio.errors.RasterioIOError as exc:
        raise OSError(str(exc)) from None

"""Map products of offline mapping, without ROS: map.nc, report.png, summary.json.

* :func:`write_netcdf`: the seabed estimate on a grid as a CF-1.8 NetCDF3 classic file
  (``scipy.io.netcdf_file``; xarray, GMT and ncview read it).
* :func:`write_report`: report.png, the map, its uncertainty and the track, plus error curves
  when ground truth exists (needs matplotlib).
* :func:`position_errors`: position errors of an estimated track against a ground-truth track.
* :func:`write_summary`: summary.json (non-finite floats as ``null``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wiener_mapping import __version__
from wiener_mapping.io.georef import (MapOrigin, depth_standard_name, grid_mapping_attributes,
                                      tm_inverse)
from wiener_mapping.metrics import track_errors
from wiener_mapping.models.base import MapModel
from wiener_mapping.stream.mapper import SeabedGrid

__all__ = ['FILL_VALUE', 'MapOrigin', 'Track', 'grid_axes', 'grid_mask', 'json_safe', 'position_errors', 'write_netcdf', 'write_report',
           'write_summary']

#: At most this many points per line in report.png (a plot cannot show more anyway).
_PLOT_POINTS = 20_000


@dataclass(frozen=True)
class Track:
    """Per-update history for the report and the ground-truth errors.

    Attributes:
        stamps: ``(n,)`` depth stamps (ns).
        theta: ``(n, K)`` θ̂ after each update (m).
        position: ``(n, 2)`` position estimates (m).
        theta_var: ``(n,)`` ``tr Σθ`` (m²).
        position_var: ``(n,)`` ``tr P`` (m²).
    """

    stamps: np.ndarray
    theta: np.ndarray
    position: np.ndarray
    theta_var: np.ndarray
    position_var: np.ndarray


def position_errors(track: Track, truth_stamps_ns: np.ndarray, truth_xy: np.ndarray,
                    model: MapModel) -> np.ndarray:
    """``(n, 2)`` position errors (m) along the track, plain and modulo the map's period
    lattice, for the report's panel (:func:`wiener_mapping.metrics.track_errors`; NaN where an
    update lies outside the ground truth's time span)."""
    e = track_errors(track.stamps, track.position, truth_stamps_ns, truth_xy, model=model)
    out = np.full((track.stamps.shape[0], 2), np.nan)
    out[e.inside, 0] = np.linalg.norm(e.error, axis=1)
    out[e.inside, 1] = np.linalg.norm(e.wrapped, axis=1)
    return out


def truth_depth(nodes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """True depth (m) at ``points`` ``(n, 2)`` from the nodes ``(m, 3)`` (x, y, depth) of a
    regular grid, row by row in y then x (``sim_node``'s ``auv/ground_truth/seabed``): the
    bicubic interpolant through the nodes, the simulator's own seabed (docs/real_seabed.md §1);
    beyond the nodes the edge depth is held.

    Raises:
        ValueError: the nodes are not a regular grid of at least 4 x 4.
    """
    from scipy.interpolate import RectBivariateSpline

    xs, ys = np.unique(nodes[:, 0]), np.unique(nodes[:, 1])
    if xs.size < 4 or ys.size < 4 or xs.size * ys.size != nodes.shape[0]:
        msg = f'the {nodes.shape[0]} ground-truth nodes are not a regular grid of at least 4 x 4'
        raise ValueError(msg)
    order = np.lexsort((nodes[:, 0], nodes[:, 1]))         # rows in y, then x along a row
    spline = RectBivariateSpline(ys, xs, nodes[order, 2].reshape(ys.size, xs.size),
                                 kx=3, ky=3, s=0)
    px = np.clip(points[:, 0], xs[0], xs[-1])
    py = np.clip(points[:, 1], ys[0], ys[-1])
    return np.asarray(spline.ev(py, px), dtype=np.float64)


def grid_mask(grid: SeabedGrid) -> np.ndarray:
    """``(ny, nx)`` observed flags of a flattened grid (all true when unknown)."""
    n = grid.x.shape[0]
    nx = int(np.searchsorted(grid.y, grid.y[0], side='right'))
    obs = np.ones(n, dtype=bool) if grid.observed is None else np.asarray(grid.observed, bool)
    return obs.reshape(n // nx, nx)


def grid_axes(grid: SeabedGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x (nx,), y (ny,), depth (ny, nx), depth_std (ny, nx))`` of a flattened grid."""
    n = grid.x.shape[0]
    nx = int(np.searchsorted(grid.y, grid.y[0], side='right'))   # rows run along x
    ny = n // nx
    return (grid.x[:nx].copy(), grid.y[::nx].copy(), grid.depth.reshape(ny, nx),
            grid.depth_std.reshape(ny, nx))


#: ``_FillValue`` of the float variables (the netCDF default fill of a float).
FILL_VALUE = np.float32(9.96921e36)


def write_netcdf(path: Path, grid: SeabedGrid, *, frame: str, title: str, history: str,
                 theta: np.ndarray, frequencies: np.ndarray | None, source: str | None = None,
                 origin: MapOrigin | None = None, datum: str | None = None,
                 model: str | None = None) -> None:
    """The seabed estimate as a CF-1.8 NetCDF3 classic grid (readable by xarray and GMT).

    ``depth`` is ``h_θ̂(x)`` in metres, positive down: below the vertical ``datum`` of the
    vehicle depth when there is one (e.g. ``sea_surface``: CF's
    ``sea_floor_depth_below_sea_surface``), otherwise below the survey plane (``z = 0`` at the
    sonar: the height of that plane above the sea floor, CF's ``height_above_sea_floor``).
    ``depth_std`` is its standard error from Σθ alone (at a known position). Cells no sounding
    observed (:attr:`SeabedGrid.observed`) hold ``_FillValue`` in both and are 0 in ``mask``.
    ``source`` says which estimator made it (default: the online filter). A seabed model
    without frequencies (``frequencies`` None: the local bumps, docs/real_seabed.md §4) is
    named by ``model`` (its one-line description) in place of ``theta`` and the frequencies.

    With ``origin`` the file also has the map frame's transverse Mercator ``crs`` variable as
    the ``grid_mapping`` of both, and ``lat``/``lon`` auxiliary coordinates (docs/vehicle.md §4,
    :mod:`wiener_mapping.io.georef`); the origin is recorded in the global attributes.
    """
    from scipy.io import netcdf_file

    gx, gy, depth, std = grid_axes(grid)
    mask = grid_mask(grid)
    depth = np.where(mask, depth, FILL_VALUE).astype('f4')
    std = np.where(mask, std, FILL_VALUE).astype('f4')
    name = depth_standard_name(datum)
    where = 'the survey plane (z = 0 at the sonar)' if datum is None else f'the {datum} datum'
    with netcdf_file(path, 'w', version=1) as nc:
        nc.Conventions = 'CF-1.8'
        nc.title = title
        nc.history = history
        nc.institution = 'wiener_mapping'
        nc.source = source or (f'wiener_mapping {__version__}: parallel point filter '
                               '(OnlineMapper), Fourier seabed h(x) = sum_n theta_n phi_n(x)'
                               if frequencies is not None else
                               f'wiener_mapping {__version__}: joint filter (OnlineMapper), '
                               f'{model or "seabed model"}')
        nc.references = 'Nonlinear Bayesian Estimation for the Wiener Model (MSc thesis)'
        nc.comment = (f'Planar coordinates in the {frame} frame (ENU, REP-103). depth is the '
                      f'seabed below {where}, positive down; cells without a sounding are '
                      'filled.')
        nc.frame_id = frame
        nc.grid_resolution_m = float(grid.resolution)
        nc.vertical_datum = 'survey_plane' if datum is None else datum
        if origin is not None:
            nc.map_origin_latitude = float(origin.latitude)
            nc.map_origin_longitude = float(origin.longitude)
        if frequencies is not None:
            nc.theta = np.asarray(theta, dtype='f8')
            nc.basis_frequencies = np.asarray(frequencies, dtype='f8').ravel()
        elif model is not None:
            nc.map_model = model
        for axis, values, direction in (('x', gx, 'easting'), ('y', gy, 'northing')):
            nc.createDimension(axis, values.size)
            coord = nc.createVariable(axis, 'f8', (axis,))
            coord[:] = values
            coord.units = 'm'
            coord.axis = axis.upper()
            coord.standard_name = f'projection_{axis}_coordinate'
            coord.long_name = f'{direction} in the {frame} frame'
        extra: dict[str, str] = {}
        if origin is not None:
            crs = nc.createVariable('crs', 'i4', ())
            for key, value in grid_mapping_attributes(origin).items():
                setattr(crs, key, value)
            xx, yy = np.meshgrid(gx, gy)
            lat, lon = tm_inverse(xx, yy, origin.latitude, origin.longitude)
            for var, values, units, std_name in (('lat', lat, 'degrees_north', 'latitude'),
                                                 ('lon', lon, 'degrees_east', 'longitude')):
                v = nc.createVariable(var, 'f8', ('y', 'x'))
                v[:] = values
                v.units = units
                v.standard_name = std_name
                v.long_name = f'{std_name} (WGS 84)'
            extra = {'grid_mapping': 'crs', 'coordinates': 'lat lon'}
        vd = nc.createVariable('depth', 'f4', ('y', 'x'))
        vd._FillValue = FILL_VALUE
        vd[:] = depth
        vd.units = 'm'
        if name is not None:
            vd.standard_name = name
        vd.long_name = f'estimated seabed depth below {where} (positive down)'
        vd.ancillary_variables = 'depth_std mask'
        for key, value in extra.items():
            setattr(vd, key, value)
        ok = depth[mask]
        vd.actual_range = np.array([ok.min(), ok.max()] if ok.size else [0.0, 0.0], dtype='f4')
        vs = nc.createVariable('depth_std', 'f4', ('y', 'x'))
        vs._FillValue = FILL_VALUE
        vs[:] = std
        vs.units = 'm'
        if name is not None:
            vs.standard_name = f'{name} standard_error'
        vs.long_name = '1-sigma uncertainty of depth from the parameter covariance'
        for key, value in extra.items():
            setattr(vs, key, value)
        ok = std[mask]
        vs.actual_range = np.array([ok.min(), ok.max()] if ok.size else [0.0, 0.0], dtype='f4')
        vm = nc.createVariable('mask', 'i1', ('y', 'x'))
        vm[:] = mask.astype('i1')
        vm.long_name = 'a sounding observed this cell'
        vm.flag_values = np.array([0, 1], dtype='i1')
        vm.flag_meanings = 'unobserved observed'
        for key, value in extra.items():
            setattr(vm, key, value)


def _decimate(n: int) -> slice:
    return slice(None, None, max(1, -(-n // _PLOT_POINTS)))


def write_report(path: Path, grid: SeabedGrid, track: Track, *, title: str,
                 true_track: np.ndarray | None, theta_err: np.ndarray | None,
                 position_err: np.ndarray | None, refined_err: float | None,
                 depth_err: np.ndarray | None = None) -> None:
    """report.png: map, uncertainty and track, plus error curves when ground truth exists.

    With ``depth_err`` (``(n,)`` estimated minus true depth at the grid points, m: a bag with
    the true seabed) a third column shows it over the observed cells and its histogram.

    Raises:
        ImportError: matplotlib is not installed.
    """
    from matplotlib.figure import Figure

    gx, gy, depth, std = grid_axes(grid)
    n = track.stamps.shape[0]
    t = (track.stamps - track.stamps[0]) / 1e9
    sl = _decimate(n)
    xy = track.position[sl]
    fig = Figure(figsize=(13 if depth_err is None else 19, 9.5), layout='constrained')
    fig.suptitle(title)
    axes = fig.subplots(2, 2 if depth_err is None else 3)
    for ax, data, label, cmap in ((axes[0, 0], depth, 'depth below the survey plane (m)',
                                   'viridis_r'),
                                  (axes[0, 1], std, '1-sigma depth uncertainty (m)', 'magma')):
        mesh = ax.pcolormesh(gx, gy, data, shading='nearest', cmap=cmap)
        fig.colorbar(mesh, ax=ax, label=label)
        if true_track is not None:
            tt = true_track[_decimate(true_track.shape[0])]
            ax.plot(tt[:, 0], tt[:, 1], color='tab:red', lw=0.6, ls='--', label='true track')
        ax.plot(xy[:, 0], xy[:, 1], color='white', lw=0.6, alpha=0.8,
                label='estimated track')
        ax.set_xlabel('x / east (m)')
        ax.set_ylabel('y / north (m)')
        ax.set_aspect('equal')
        ax.legend(loc='upper right', fontsize=8, facecolor='0.85')
    ax = axes[1, 0]
    if theta_err is not None:
        ax.semilogy(t[sl], theta_err[sl], lw=0.8, label='online filter')
        if refined_err is not None:
            ax.axhline(refined_err, color='tab:green', ls='--', lw=1.0,
                       label=f'refined: {refined_err:.3g}')
        ax.set_ylabel('theta error |theta - theta_hat|^2 (m^2)')
        ax.legend(fontsize=8)
    else:
        ax.semilogy(t[sl], track.theta_var[sl], lw=0.8)
        ax.set_ylabel('tr Sigma_theta (m^2)')
    ax.set_xlabel('time since the first update (s)')
    ax.grid(True, which='both', alpha=0.3)
    ax = axes[1, 1]
    if position_err is not None:
        ax.plot(t[sl], position_err[sl, 0], lw=1.2, label='|x - x_hat|')
        ax.plot(t[sl], position_err[sl, 1], lw=0.6, ls='--',
                label='modulo the seabed period lattice')
        ax.set_ylabel('position error (m)')
        ax.legend(fontsize=8)
    else:
        ax.plot(t[sl], np.sqrt(track.position_var[sl]), lw=0.8)
        ax.set_ylabel('position standard deviation sqrt(tr P) (m)')
    ax.set_xlabel('time since the first update (s)')
    ax.grid(True, alpha=0.3)
    if depth_err is not None:
        mask = grid_mask(grid)
        err = np.where(mask, depth_err.reshape(mask.shape), np.nan)
        ok = err[np.isfinite(err)]
        rmse = float(np.sqrt(np.mean(ok ** 2))) if ok.size else math.nan
        lim = float(np.percentile(np.abs(ok), 99)) if ok.size else 1.0
        ax = axes[0, 2]
        mesh = ax.pcolormesh(gx, gy, err, shading='nearest', cmap='RdBu_r', vmin=-lim, vmax=lim)
        fig.colorbar(mesh, ax=ax, label='depth error, estimate - truth (m)')
        ax.plot(xy[:, 0], xy[:, 1], color='black', lw=0.4, alpha=0.6)
        ax.set_title(f'observed cells: RMSE {rmse:.3f} m', fontsize=10)
        ax.set_xlabel('x / east (m)')
        ax.set_ylabel('y / north (m)')
        ax.set_aspect('equal')
        ax = axes[1, 2]
        ax.hist(ok, bins=50, color='tab:blue')
        ax.set_xlabel('depth error over the observed cells (m)')
        ax.set_ylabel('cells')
        ax.grid(True, alpha=0.3)
    fig.savefig(path, dpi=100)


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as None (JSON has no NaN or infinity)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def write_summary(path: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """Write ``summary`` as indented JSON (non-finite floats as ``null``); return what was written."""
    safe = json_safe(summary)
    path.write_text(json.dumps(safe, indent=2, allow_nan=False) + '\n')
    return safe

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
from wiener_mapping.metrics import track_errors
from wiener_mapping.models.base import MapModel
from wiener_mapping.stream.mapper import SeabedGrid

__all__ = ['Track', 'grid_axes', 'json_safe', 'position_errors', 'write_netcdf', 'write_report',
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


def grid_axes(grid: SeabedGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x (nx,), y (ny,), depth (ny, nx), depth_std (ny, nx))`` of a flattened grid."""
    n = grid.x.shape[0]
    nx = int(np.searchsorted(grid.y, grid.y[0], side='right'))   # rows run along x
    ny = n // nx
    return (grid.x[:nx].copy(), grid.y[::nx].copy(), grid.depth.reshape(ny, nx),
            grid.depth_std.reshape(ny, nx))


def write_netcdf(path: Path, grid: SeabedGrid, *, frame: str, title: str, history: str,
                 theta: np.ndarray, frequencies: np.ndarray) -> None:
    """The seabed estimate as a CF-1.8 NetCDF3 classic grid (readable by xarray and GMT).

    ``depth`` is ``h_θ̂(x)``, the depth of the seabed below the survey plane (``z = 0`` at the
    sonar) in metres, positive down. That is the height of the survey plane above the sea
    floor, hence the CF standard name ``height_above_sea_floor``; ``depth_std`` is its standard
    error (the CF modifier) from Σθ alone, i.e. at a known position.
    """
    from scipy.io import netcdf_file

    gx, gy, depth, std = grid_axes(grid)
    with netcdf_file(path, 'w', version=1) as nc:
        nc.Conventions = 'CF-1.8'
        nc.title = title
        nc.history = history
        nc.institution = 'wiener_mapping'
        nc.source = (f'wiener_mapping {__version__}: parallel point filter (OnlineMapper), '
                     'Fourier seabed h(x) = sum_n theta_n phi_n(x)')
        nc.references = 'Nonlinear Bayesian Estimation for the Wiener Model (MSc thesis)'
        nc.comment = (f'Planar coordinates in the {frame} frame (ENU, REP-103). depth is the '
                      'seabed below the survey plane (z = 0 at the sonar), positive down.')
        nc.frame_id = frame
        nc.grid_resolution_m = float(grid.resolution)
        nc.theta = np.asarray(theta, dtype='f8')
        nc.basis_frequencies = np.asarray(frequencies, dtype='f8').ravel()
        for name, values, direction in (('x', gx, 'easting'), ('y', gy, 'northing')):
            nc.createDimension(name, values.size)
            coord = nc.createVariable(name, 'f8', (name,))
            coord[:] = values
            coord.units = 'm'
            coord.axis = name.upper()
            coord.standard_name = f'projection_{name}_coordinate'
            coord.long_name = f'{direction} in the {frame} frame'
        vd = nc.createVariable('depth', 'f4', ('y', 'x'))
        vd[:] = depth.astype('f4')
        vd.units = 'm'
        vd.standard_name = 'height_above_sea_floor'
        vd.long_name = 'estimated seabed depth below the survey plane (positive down)'
        vd.ancillary_variables = 'depth_std'
        vd.actual_range = np.array([depth.min(), depth.max()], dtype='f4')
        vs = nc.createVariable('depth_std', 'f4', ('y', 'x'))
        vs[:] = std.astype('f4')
        vs.units = 'm'
        vs.standard_name = 'height_above_sea_floor standard_error'
        vs.long_name = '1-sigma uncertainty of depth from the parameter covariance'
        vs.actual_range = np.array([std.min(), std.max()], dtype='f4')



def _decimate(n: int) -> slice:
    return slice(None, None, max(1, -(-n // _PLOT_POINTS)))


def write_report(path: Path, grid: SeabedGrid, track: Track, *, title: str,
                 true_track: np.ndarray | None, theta_err: np.ndarray | None,
                 position_err: np.ndarray | None, refined_err: float | None) -> None:
    """report.png: map, uncertainty and track, plus error curves when ground truth exists.

    Raises:
        ImportError: matplotlib is not installed.
    """
    from matplotlib.figure import Figure

    gx, gy, depth, std = grid_axes(grid)
    n = track.stamps.shape[0]
    t = (track.stamps - track.stamps[0]) / 1e9
    sl = _decimate(n)
    xy = track.position[sl]
    fig = Figure(figsize=(13, 9.5), layout='constrained')
    fig.suptitle(title)
    axes = fig.subplots(2, 2)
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
                       label=f'refined (last window): {refined_err:.3g}')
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

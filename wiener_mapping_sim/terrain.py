"""Seabeds from gridded elevation models: real terrain rescaled to survey scale, and fractal terrain.

A :class:`GriddedSeabed` is the bicubic interpolant (``scipy.interpolate.RectBivariateSpline``,
``kx = ky = 3``, through the nodes) of a depth grid. It is the truth of the real-seabed surveys
(docs/real_seabed.md §1): it has no basis and no coefficients, only depths. Its grid comes from

* an elevation model shipped by a registry package: matplotlib's sample data
  ``jacksboro_fault_dem.npz`` (a 344 × 403 terrain model with ridges and valleys) and
  ``topobathy.npz`` (91 × 120 cells of real topography and bathymetry); :data:`SAMPLE_DEMS`;
* a user's grid: a numpy ``.npz`` (``array`` names the variable) or a netCDF file
  (``scipy.io.netcdf_file``; ``array`` names the variable, rows along y);
* :func:`fractal_grid`: a stationary Gaussian field with a Matérn spectrum (synthetic terrain
  drawn by FFT), for surveys larger than a sample model and for terrain of known statistics.

:func:`rescale` cuts a window out of a grid and maps it to survey scale: ``cell_size`` metres
per cell, the window's relief (standard deviation over the surveyed box) scaled to
``relief_std`` and its mean to ``mean_depth``, the survey box's south-west corner at ``origin``.
Elevation becomes depth by the sign: high ground is shallow.

Positions are planar (east, north) in metres; depths positive down, metres. Rows of a grid run
along y (north), columns along x (east).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_float_array, as_positive

#: Elevation models in matplotlib's sample data: name → (file, variable).
SAMPLE_DEMS: dict[str, tuple[str, str]] = {
    'jacksboro': ('jacksboro_fault_dem.npz', 'elevation'),
    'topobathy': ('topobathy.npz', 'topo'),
}

#: Sources :func:`load_grid` accepts besides a file path.
GRID_SOURCES = (*SAMPLE_DEMS, 'fractal')


def sample_dem(name: str) -> np.ndarray:
    """The elevation grid of a matplotlib sample model (:data:`SAMPLE_DEMS`), float64, metres.

    Raises:
        ValidationError: unknown name, or matplotlib (with its sample data) is not installed.
    """
    if name not in SAMPLE_DEMS:
        msg = f'dem: unknown sample model {name!r}; known: {", ".join(SAMPLE_DEMS)}'
        raise ValidationError(msg)
    try:
        from matplotlib import cbook
    except ImportError:  # pragma: no cover - matplotlib is a dependency of the package
        msg = f'dem {name!r}: needs matplotlib (its sample data holds the elevation model)'
        raise ValidationError(msg) from None
    fname, var = SAMPLE_DEMS[name]
    with cbook.get_sample_data(fname) as data:
        return np.asarray(data[var], dtype=np.float64)


def read_grid(path: str | Path, array: str = '') -> np.ndarray:
    """A 2-D grid from a ``.npz`` (variable ``array``, default: the only 2-D one) or a netCDF
    file (variable ``array``, default: the only 2-D one), float64, rows along y."""
    p = Path(path)
    if not p.is_file():
        msg = f'dem: file not found: {p}'
        raise ValidationError(msg)
    if p.suffix == '.npz':
        with np.load(p) as data:
            names = [k for k in data.files if np.ndim(data[k]) == 2]
            grid = _pick(names, array, p, lambda k: data[k])
    else:
        from scipy.io import netcdf_file
        try:
            with netcdf_file(p, 'r', mmap=False) as nc:
                names = [k for k, v in nc.variables.items() if len(v.shape) == 2]
                grid = _pick(names, array, p, lambda k: nc.variables[k][:])
        except (OSError, TypeError, ValueError) as exc:
            msg = f'dem: {p} is neither a .npz nor a netCDF-3 file ({exc})'
            raise ValidationError(msg) from None
    out = np.asarray(grid, dtype=np.float64)
    if not np.isfinite(out).all():
        msg = f'dem: {p} variable holds non-finite values (fill them before use)'
        raise ValidationError(msg)
    return out


def _pick(names: list[str], array: str, path: Path, get: object) -> np.ndarray:
    if array:
        if array not in names:
            msg = f'dem: {path} has no 2-D variable {array!r} (2-D variables: {names})'
            raise ValidationError(msg)
        return np.array(get(array))  # type: ignore[operator]
    if len(names) != 1:
        msg = f'dem: {path} has {len(names)} 2-D variables {names}; name one'
        raise ValidationError(msg)
    return np.array(get(names[0]))  # type: ignore[operator]


def fractal_grid(shape: tuple[int, int], cell_size: float, length_scale: float,
                 smoothness: float = 1.5, seed: int = 0) -> np.ndarray:
    """A stationary Gaussian field on a ``shape`` grid, Matérn spectrum, unit variance, zero mean.

    Drawn by FFT on a periodic grid twice the size (so the window shows no wrap-around): each
    Fourier mode gets a Gaussian amplitude with variance proportional to the 2-D Matérn density
    ``(2ν/ℓ² + |ω|²)^−(ν+1)`` (docs/real_seabed.md §2), then the field is normalised.

    Args:
        shape: ``(rows, cols)``.
        cell_size: grid spacing in metres.
        length_scale: ℓ in metres.
        smoothness: ν (1.5: once differentiable surfaces, as the real models here).
        seed: random seed.
    """
    rows, cols = (int(v) for v in shape)
    if rows < 2 or cols < 2:
        msg = f'shape: expected at least 2 x 2 cells, got {shape}'
        raise ValidationError(msg)
    h = as_positive(cell_size, 'cell_size')
    ell = as_positive(length_scale, 'length_scale')
    nu = as_positive(smoothness, 'smoothness')
    ny, nx = 2 * rows, 2 * cols
    ky = 2.0 * np.pi * np.fft.fftfreq(ny, d=h)
    kx = 2.0 * np.pi * np.fft.fftfreq(nx, d=h)
    w2 = ky[:, None] ** 2 + kx[None, :] ** 2
    amp = np.sqrt((2.0 * nu / ell**2 + w2) ** (-(nu + 1.0)))
    rng = np.random.default_rng([int(seed), 11])
    z = rng.standard_normal((ny, nx)) + 1j * rng.standard_normal((ny, nx))
    field_ = np.fft.ifft2(amp * z).real[:rows, :cols]
    field_ -= field_.mean()
    return field_ / field_.std()


@dataclass(frozen=True)
class GriddedSeabed:
    """The bicubic interpolant of a depth grid (m, positive down) on a regular lattice.

    Attributes:
        depths: ``(ny, nx)`` depths at the nodes, row ``i`` at ``y = y0 + i·cell_size``.
        origin: ``(x0, y0)`` position of node ``[0, 0]`` in metres.
        cell_size: node spacing in metres.
        kind: provenance (``'real'``, ``'fractal'``, ...).
        box: ``(x_min, x_max, y_min, y_max)`` of the surveyed area the grid was scaled over (m).
        description: one line saying where the grid came from.
    """

    depths: np.ndarray
    origin: tuple[float, float]
    cell_size: float
    kind: str = 'real'
    box: tuple[float, float, float, float] | None = None
    description: str = ''
    _spline: object = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        from scipy.interpolate import RectBivariateSpline

        d = as_float_array(self.depths, 'depths', shape=(None, None)).copy()
        if d.shape[0] < 4 or d.shape[1] < 4:
            msg = f'depths: a bicubic interpolant needs at least 4 x 4 nodes, got {d.shape}'
            raise ValidationError(msg)
        d.setflags(write=False)
        object.__setattr__(self, 'depths', d)
        h = as_positive(self.cell_size, 'cell_size')
        o = as_float_array(self.origin, 'origin', shape=(2,))
        object.__setattr__(self, 'origin', (float(o[0]), float(o[1])))
        ys = o[1] + h * np.arange(d.shape[0])
        xs = o[0] + h * np.arange(d.shape[1])
        object.__setattr__(self, '_spline', RectBivariateSpline(ys, xs, d, kx=3, ky=3, s=0))

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` covered by the nodes (m)."""
        ny, nx = self.depths.shape
        x0, y0 = self.origin
        return (x0, x0 + (nx - 1) * self.cell_size, y0, y0 + (ny - 1) * self.cell_size)

    def depth(self, x: object) -> np.ndarray:
        """Depth (m) at positions ``(..., 2)``; beyond the nodes the edge value is held (clipped)."""
        pts = as_float_array(x, 'x', ndim=None)
        if pts.shape[-1:] != (2,):
            msg = f'x: expected shape (..., 2), got {pts.shape}'
            raise ValidationError(msg)
        x0, x1, y0, y1 = self.extent
        px = np.clip(pts[..., 0], x0, x1)
        py = np.clip(pts[..., 1], y0, y1)
        out = self._spline.ev(py, px)  # type: ignore[attr-defined]
        return np.asarray(out, dtype=np.float64).reshape(pts.shape[:-1])

    def gradient(self, x: object) -> np.ndarray:
        """``∇h`` (m/m) at positions ``(..., 2)`` (inside the nodes)."""
        pts = as_float_array(x, 'x', ndim=None)
        sp = self._spline
        gx = sp.ev(pts[..., 1], pts[..., 0], dx=0, dy=1)  # type: ignore[attr-defined]
        gy = sp.ev(pts[..., 1], pts[..., 0], dx=1, dy=0)  # type: ignore[attr-defined]
        return np.stack([gx, gy], axis=-1)

    def depth_range(self) -> tuple[float, float]:
        """Smallest and largest node depth (m); a bicubic interpolant overshoots them slightly."""
        return float(self.depths.min()), float(self.depths.max())

    def describe(self) -> str:
        """One line naming the seabed, its extent and depth range."""
        lo, hi = self.depth_range()
        x0, x1, y0, y1 = self.extent
        text = (f'seabed {self.kind!r}: {self.depths.shape[1]} x {self.depths.shape[0]} nodes, '
                f'{self.cell_size:g} m apart, x in [{x0:g}, {x1:g}] m, y in [{y0:g}, {y1:g}] m, '
                f'depth in [{lo:.2f}, {hi:.2f}] m')
        return text + (f' ({self.description})' if self.description else '')


def rescale(grid: np.ndarray, *, window: tuple[int, int, int, int] | None = None,
            cell_size: float = 1.0, relief_std: float = 1.5, mean_depth: float = 40.0,
            box: tuple[float, float, float, float] = (0.0, 60.0, 0.0, 60.0),
            margin: float = 15.0, kind: str = 'real', description: str = '') -> GriddedSeabed:
    """Cut a window out of an elevation grid and map it to survey scale (module docstring).

    The window holds the survey ``box`` plus ``margin`` metres on every side (the true track
    drifts out of the box by the dead-reckoning error); its relief is scaled so that the depth
    over the box has standard deviation ``relief_std`` and mean ``mean_depth``. Elevation turns
    into depth with a sign flip.

    Args:
        grid: ``(rows, cols)`` elevations (any unit; only the shape of the relief is used).
        window: ``(row, col, rows, cols)`` of the grid to use; default: the smallest window at
            the grid's south-west corner that holds box and margin.
        cell_size: metres per grid cell.
        relief_std: standard deviation of the depth over the box (m).
        mean_depth: mean depth over the box (m).
        box: ``(x_min, x_max, y_min, y_max)`` of the surveyed area (m).
        margin: extra terrain around the box (m).
        kind, description: provenance for :meth:`GriddedSeabed.describe`.

    Raises:
        ValidationError: the window does not fit in the grid or is smaller than box and margin.
    """
    g = as_float_array(grid, 'grid', shape=(None, None))
    h = as_positive(cell_size, 'cell_size')
    std = as_positive(relief_std, 'relief_std')
    depth = as_positive(mean_depth, 'mean_depth')
    pad = as_positive(margin, 'margin', allow_zero=True)
    bx = as_float_array(box, 'box', shape=(4,))
    if bx[1] <= bx[0] or bx[3] <= bx[2]:
        msg = f'box: expected (x_min, x_max, y_min, y_max) with x_max > x_min, y_max > y_min, got {box}'
        raise ValidationError(msg)
    need = (int(math.ceil((bx[3] - bx[2] + 2 * pad) / h)) + 1,
            int(math.ceil((bx[1] - bx[0] + 2 * pad) / h)) + 1)
    r0, c0, nr, nc = (0, 0, *need) if window is None else (int(v) for v in window)
    if nr < need[0] or nc < need[1]:
        msg = (f'window: {nr} x {nc} cells at {h:g} m per cell cannot hold the box and a '
               f'{pad:g} m margin ({need[0]} x {need[1]} cells)')
        raise ValidationError(msg)
    if r0 < 0 or c0 < 0 or r0 + nr > g.shape[0] or c0 + nc > g.shape[1]:
        msg = (f'window: rows {r0}..{r0 + nr}, cols {c0}..{c0 + nc} do not fit in the '
               f'{g.shape[0]} x {g.shape[1]} grid')
        raise ValidationError(msg)
    w = -g[r0:r0 + nr, c0:c0 + nc]                 # elevation → depth: high ground is shallow
    origin = (float(bx[0] - pad), float(bx[2] - pad))
    iy0, ix0 = int(round(pad / h)), int(round(pad / h))
    iy1 = iy0 + int(round((bx[3] - bx[2]) / h)) + 1
    ix1 = ix0 + int(round((bx[1] - bx[0]) / h)) + 1
    core = w[iy0:iy1, ix0:ix1]
    s = float(core.std())
    if not s > 0.0:
        msg = 'grid: the window is flat over the box (no relief to rescale)'
        raise ValidationError(msg)
    depths = (w - core.mean()) * (std / s) + depth
    return GriddedSeabed(depths, origin, h, kind, (float(bx[0]), float(bx[1]), float(bx[2]),
                                                    float(bx[3])), description)


def load_grid(source: str, *, shape: tuple[int, int] | None = None, cell_size: float = 1.0,
              length_scale: float = 8.0, smoothness: float = 1.5, seed: int = 0,
              array: str = '') -> tuple[np.ndarray, str]:
    """A grid and its description from a source name: a sample model (:data:`SAMPLE_DEMS`),
    ``'fractal'`` (needs ``shape``; :func:`fractal_grid`) or a file path (:func:`read_grid`)."""
    if source in SAMPLE_DEMS:
        return sample_dem(source), f"matplotlib sample data {SAMPLE_DEMS[source][0]}"
    if source == 'fractal':
        if shape is None:
            msg = "dem 'fractal': needs the grid shape"
            raise ValidationError(msg)
        g = fractal_grid(shape, cell_size, length_scale, smoothness, seed)
        return g, f'Matern-{smoothness:g} field, l = {length_scale:g} m, seed {seed}'
    return read_grid(source, array), str(source)


def make_terrain(source: str = 'jacksboro', *, window: tuple[int, int] = (0, 0),
                 cell_size: float = 1.0, relief_std: float = 1.5, mean_depth: float = 40.0,
                 box: tuple[float, float, float, float] = (0.0, 60.0, 0.0, 60.0),
                 margin: float = 15.0, length_scale: float = 8.0, smoothness: float = 1.5,
                 seed: int = 0, array: str = '') -> GriddedSeabed:
    """A survey-scale seabed from a named source (:func:`load_grid`, :func:`rescale`).

    ``window`` is the ``(row, col)`` of the window's south-west cell in the source grid (its
    size follows from box, margin and cell size); a fractal grid is drawn at that size.
    """
    need = (int(math.ceil((box[3] - box[2] + 2 * margin) / cell_size)) + 1,
            int(math.ceil((box[1] - box[0] + 2 * margin) / cell_size)) + 1)
    grid, text = load_grid(source, shape=need, cell_size=cell_size, length_scale=length_scale,
                           smoothness=smoothness, seed=seed, array=array)
    if source == 'fractal':
        window = (0, 0)
    kind = 'fractal' if source == 'fractal' else 'real'
    return rescale(grid, window=(int(window[0]), int(window[1]), *need), cell_size=cell_size,
                   relief_std=relief_std, mean_depth=mean_depth, box=box, margin=margin,
                   kind=kind, description=f'{text}, window at row {window[0]}, col {window[1]}, '
                   f'{cell_size:g} m per cell, relief std {relief_std:g} m')

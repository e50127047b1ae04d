"""Local seabed model: Gaussian bumps on multi-scale lattices, grouped into tiles (docs/real_seabed.md §4).

The seabed is a mean depth plus bumps of a few widths, each on its own square lattice over the
map bounds (grown by two widths)::

    h(x) = d0 + Σ_s Σ_c θ_sc g_sc(x),   g_sc(x) = exp(−|x − c|² / (2 w_s²))

With independent ``θ_sc ~ N(0, τ_s²)`` on a lattice of spacing ``h_s``, the depth is a Gaussian
field with covariance ``Σ_s σh² a_s exp(−r² / (2ℓ_s²))``, ``ℓ_s = √2 w_s`` and
``τ_s² = σh² a_s h_s² / (π w_s²)`` (a process convolution; the lattice ripple of the variance is
``2 exp(−π² w_s² / h_s²)`` relative, 0.4 % at ``h_s = 1.25 w_s``). The weights ``a_s`` fit the
seabed's correlation ``ρ(r)`` (a Matérn or squared-exponential kernel of length ``ℓ``) with
squared exponentials at the scales ``ℓ_s = f_s ℓ`` (:func:`~wiener_mapping.models.spectral.se_mixture`).

Every expectation under a Gaussian position ``x ~ N(m, P)`` is closed form (a product of
Gaussians is a Gaussian): with ``A = P + w²I`` and ``μ = m − c``::

    E g      = w² / √|A| · exp(−½ μᵀA⁻¹μ)               E ∇g = −A⁻¹μ · E g
    E g_c g_d = exp(−|c − d|² / (2(w_c² + w_d²))) · s / √|P + sI| · exp(−½ νᵀ(P + sI)⁻¹ν),
                s = w_c² w_d² / (w_c² + w_d²),   ν = m − (w_d² c + w_c² d) / (w_c² + w_d²)

and a bump is negligible beyond a few widths (``g = 1.1 %`` at 3w), so only the bumps near the
vehicle enter an update: the cost per depth does not grow with the mapped area. The bumps of a
scale are grouped into square tiles of ``tile_size × tile_size`` lattice cells; the online filter
holds the tiles near the vehicle jointly with the position
(:mod:`wiener_mapping.filters.local`).

Feature 0 is the constant; then the bumps, scale by scale and tile by tile, so that the features
of a tile are one contiguous range (:attr:`LocalBasis.tile_slices`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.base import LinearInTheta, check_points, out_buffer
from wiener_mapping.models.hilbert import check_box
from wiener_mapping.models.moments import PointDBS
from wiener_mapping.models.pointset import BumpPointSet, check_point_set
from wiener_mapping.models.spectral import KERNELS, check_kernel, se_mixture
from wiener_mapping.validation import as_float_array, as_positive

__all__ = ['LocalBasis', 'bump_moments', 'bump_values']

#: Scales of the squared-exponential mixture, as multiples of ℓ, per kernel: a Matérn field
#: has structure at every scale (the finer scales carry its roughness); a squared exponential
#: is its own one-term mixture.
DEFAULT_SCALES: dict[str, tuple[float, ...]] = {
    'matern12': (0.2, 0.5, 1.2), 'matern32': (0.35, 0.8, 1.8), 'matern52': (0.45, 0.9, 1.8),
    'se': (1.0,),
}

#: A bump is taken as zero beyond this many widths from its centre (g = 1.1 % at 3 widths).
SUPPORT_WIDTHS = 3.0


@dataclass(frozen=True, eq=False)
class LocalBasis(LinearInTheta):
    """Gaussian bumps on multi-scale lattices over the map bounds (module docstring).

    A :class:`~wiener_mapping.models.base.MapModel` (its dense methods evaluate every feature:
    fine for small areas and tests; the local filter evaluates only the bumps near the vehicle).

    Attributes:
        bounds: ``(x_min, x_max, y_min, y_max)`` of the area to map (m); the lattices extend
            two widths beyond it.
        kernel: the seabed's kernel (:data:`~wiener_mapping.models.spectral.KERNELS`).
        length_scale: ℓ in metres.
        relief_std: σh in metres.
        scales: the mixture's scales as multiples of the lattice scale Λ (default:
            :data:`DEFAULT_SCALES`).
        spacing: lattice spacing in bump widths (``h_s = spacing · w_s``).
        tile_size: lattice cells per tile side.
        lattice_scale: Λ in metres, the length the lattices are built for: bump widths
            ``w_s = f_s Λ/√2``, spacings ``h_s = spacing · w_s``; the weights ``a_s`` still fit
            the correlation of length ℓ (docs/multibeam.md §12). None: Λ = ℓ.
    """

    bounds: tuple[float, float, float, float]
    kernel: str = 'matern32'
    length_scale: float = 8.0
    relief_std: float = 1.5
    scales: tuple[float, ...] | None = None
    spacing: float = 1.25
    tile_size: int = 2
    lattice_scale: float | None = None
    widths: np.ndarray = field(init=False, repr=False)
    centres: np.ndarray = field(init=False, repr=False)
    prior_variance: np.ndarray = field(init=False, repr=False)
    weights: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        b = check_box(self.bounds, 'bounds')
        object.__setattr__(self, 'bounds', b)
        check_kernel(self.kernel)
        ell = as_positive(self.length_scale, 'length_scale')
        # the lattices' own length: narrower bumps hold finer relief under the same prior
        lam = ell if self.lattice_scale is None else as_positive(self.lattice_scale,
                                                                 'lattice_scale')
        sig = as_positive(self.relief_std, 'relief_std')
        sp = as_positive(self.spacing, 'spacing')
        if sp > 2.0:
            msg = f'spacing: at most 2 bump widths (the variance ripples beyond), got {sp:g}'
            raise ValidationError(msg)
        if isinstance(self.tile_size, bool) or int(self.tile_size) != self.tile_size or \
                self.tile_size < 1:
            msg = f'tile_size: expected a positive integer, got {self.tile_size!r}'
            raise ValidationError(msg)
        factors = np.asarray(DEFAULT_SCALES[self.kernel] if self.scales is None else self.scales,
                             dtype=np.float64).reshape(-1)
        if factors.size == 0 or np.any(factors <= 0):
            msg = f'scales: expected positive multiples of the length scale, got {self.scales!r}'
            raise ValidationError(msg)
        object.__setattr__(self, 'scales', tuple(float(f) for f in factors))
        a = se_mixture(self.kernel, ell, factors * lam) \
            if KERNELS[self.kernel] is not None or lam != ell else np.ones(1)
        keep = a > 1e-3
        factors, a = factors[keep], a[keep]
        widths, cents, var, slices, rects, tscale = [], [], [], [], [], []
        lattices = []
        start = 1
        tn = int(self.tile_size)
        for s, (f, wt) in enumerate(zip(factors, a)):
            w = f * lam / math.sqrt(2.0)
            h = sp * w
            pad = 2.0 * w
            x0, y0 = b[0] - pad, b[2] - pad
            nx = int(math.ceil((b[1] + pad - x0) / h)) + 1
            ny = int(math.ceil((b[3] + pad - y0) / h)) + 1
            tx, ty = -(-nx // tn), -(-ny // tn)
            tau2 = sig * sig * wt * h * h / (math.pi * w * w)
            lattices.append((x0, y0, h, nx, ny, tx, ty, len(slices)))
            for ti in range(ty):
                for tj in range(tx):
                    ii = np.arange(ti * tn, min((ti + 1) * tn, ny))
                    jj = np.arange(tj * tn, min((tj + 1) * tn, nx))
                    yy, xx = np.meshgrid(y0 + ii * h, x0 + jj * h, indexing='ij')
                    c = np.stack([xx.ravel(), yy.ravel()], axis=1)
                    cents.append(c)
                    n = c.shape[0]
                    widths.append(np.full(n, w))
                    var.append(np.full(n, tau2))
                    slices.append((start, start + n))
                    rects.append((x0 + (tj * tn - 0.5) * h, x0 + ((tj + 1) * tn - 0.5) * h,
                                  y0 + (ti * tn - 0.5) * h, y0 + ((ti + 1) * tn - 0.5) * h))
                    tscale.append(s)
                    start += n
        centres = np.concatenate(cents)
        wv = np.concatenate(widths)
        pv = np.concatenate(([0.0], np.concatenate(var)))
        for name, arr in (('widths', wv), ('centres', centres), ('prior_variance', pv),
                          ('weights', a)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, '_w2', wv * wv)
        object.__setattr__(self, 'tile_slices', np.array(slices, dtype=np.int64))
        object.__setattr__(self, 'tile_rects', np.array(rects))
        object.__setattr__(self, 'tile_scale', np.array(tscale, dtype=np.int64))
        object.__setattr__(self, '_lattices', tuple(lattices))
        object.__setattr__(self, 'scale_widths',
                           np.array([f * lam / math.sqrt(2.0) for f in factors]))

    # --------------------------------------------------------------------- structure
    @property
    def size(self) -> int:
        """Number of features K = 1 + number of bumps."""
        return 1 + int(self.centres.shape[0])

    @property
    def tiles(self) -> int:
        """Number of tiles (all scales)."""
        return int(self.tile_slices.shape[0])

    @property
    def periods(self) -> np.ndarray:
        """``[inf, inf]``: the model is not periodic."""
        return np.full(2, np.inf)

    @property
    def represented_fraction(self) -> float:
        """``Σ a_s``: the share of the relief's variance the bumps represent (the rest is finer)."""
        return float(self.weights.sum())

    def tiles_near(self, m: object, spread: float) -> np.ndarray:
        """Tiles holding a bump within ``SUPPORT_WIDTHS·w_s + spread`` metres of ``m`` (sorted)."""
        return self.tiles_within(m, (spread,))[0]

    def tiles_within(self, m: object, spreads: tuple[float, ...]) -> list[np.ndarray]:
        """:meth:`tiles_near` (or, for points ``m`` ``(B, 2)``, :meth:`tiles_near_points`) for
        several spreads (m) at once, from one pass over the lattices with the largest (the
        local filter asks for its reach and its hysteresis together)."""
        ids, base, d2 = self.tile_reach(m, max(spreads))
        return [np.sort(ids[d2 <= (base + spread) ** 2]) for spread in spreads]

    def tile_reach(self, m: object, spread: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every tile holding a bump within ``SUPPORT_WIDTHS·w_s + spread`` of the bounding box
        of ``m`` (a point ``(2,)`` or points ``(B, 2)``), and maybe a few more: ``(ids, base,
        d2)``, its ids, its scale's ``SUPPORT_WIDTHS·w_s`` (m) and its squared distance (m²)
        from its rectangle to the nearest point. A tile that is not listed is farther than
        ``base + spread`` from every point."""
        pts = np.asarray(m, dtype=np.float64).reshape(-1, 2)
        ids, base, d2 = [], [], []
        for b, i, d in self._tile_distances(pts, spread):
            ids.append(i)
            base.append(np.full(i.shape[0], b))
            d2.append(d)
        if not ids:
            return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)
        return np.concatenate(ids), np.concatenate(base), np.concatenate(d2)

    def tiles_near_points(self, points: object, spread: float) -> np.ndarray:
        """Tiles holding a bump within ``SUPPORT_WIDTHS·w_s + spread`` metres of any of
        ``points`` ``(B, 2)`` (sorted): the tiles a multibeam swath reaches."""
        return self.tiles_within(points, (spread,))[0]

    def _tile_distances(self, pts: np.ndarray,
                        spread: float) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        """Per lattice with tiles within ``SUPPORT_WIDTHS·w_s + spread`` of the bounding box of
        ``pts`` ``(B, 2)``: ``(SUPPORT_WIDTHS·w_s, ids, d2)``, the candidate tile ids of that
        block and each one's squared distance (m²) from its rectangle to the nearest point."""
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        for s, (x0, y0, h, _nx, _ny, tx, ty, first) in enumerate(self._lattices):
            base = SUPPORT_WIDTHS * float(self.scale_widths[s])
            r = base + spread
            t = h * int(self.tile_size)
            j0 = max(int(math.floor((float(lo[0]) - r - x0 + 0.5 * h) / t)), 0)
            j1 = min(int(math.floor((float(hi[0]) + r - x0 + 0.5 * h) / t)), tx - 1)
            i0 = max(int(math.floor((float(lo[1]) - r - y0 + 0.5 * h) / t)), 0)
            i1 = min(int(math.floor((float(hi[1]) + r - y0 + 0.5 * h) / t)), ty - 1)
            if j1 < j0 or i1 < i0:
                continue
            # row-major tile ids of the block [i0, i1] x [j0, j1] (broadcast: no meshgrid)
            ids = (first + np.arange(i0, i1 + 1)[:, None] * tx
                   + np.arange(j0, j1 + 1)[None, :]).ravel()
            rect = self.tile_rects[ids]                                 # (n, 4)
            dx = np.maximum(np.maximum(rect[:, None, 0] - pts[:, 0], pts[:, 0] - rect[:, None, 1]),
                            0.0)
            dy = np.maximum(np.maximum(rect[:, None, 2] - pts[:, 1], pts[:, 1] - rect[:, None, 3]),
                            0.0)
            yield base, ids, (dx * dx + dy * dy).min(axis=1)

    def support_points(self, points: object, spread: float, features: np.ndarray) -> np.ndarray:
        """Positions within ``features`` (indices into θ, ≥ 1) of the bumps within
        ``SUPPORT_WIDTHS·w + spread`` of any of ``points`` ``(B, 2)``."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        c = self.centres[features - 1]
        r = SUPPORT_WIDTHS * self.widths[features - 1] + spread
        d2 = ((c[:, None, :] - pts[None, :, :]) ** 2).sum(axis=-1).min(axis=1)
        return np.flatnonzero(d2 <= r * r)

    def tile_features(self, tile: int) -> np.ndarray:
        """Feature indices (into θ) of a tile."""
        a, b = self.tile_slices[int(tile)]
        return np.arange(a, b)

    def support(self, m: object, spread: float, features: np.ndarray) -> np.ndarray:
        """Positions within ``features`` (indices into θ, ≥ 1) of the bumps within
        ``SUPPORT_WIDTHS·w + spread`` of ``m``."""
        c = self.centres[features - 1]
        r = SUPPORT_WIDTHS * self.widths[features - 1] + spread
        d2 = (c[:, 0] - float(m[0])) ** 2 + (c[:, 1] - float(m[1])) ** 2  # type: ignore[index]
        return np.flatnonzero(d2 <= r * r)

    # ------------------------------------------------------------------------ MapModel
    def features(self, x: object, out: np.ndarray | None = None, *,
                 check: bool = True) -> np.ndarray:
        """``φ(x) = [1, g_1(x), …]`` for points ``(..., 2)``; returns ``(..., K)`` (all bumps)."""
        pts = check_points(x, 'x', check)
        phi = out_buffer(out, (*pts.shape[:-1], self.size))
        phi[..., 1:] = bump_values(pts, self.centres, self._w2)
        phi[..., 0] = 1.0
        return phi

    def feature_jacobian(self, x: object, out: np.ndarray | None = None, *,
                         check: bool = True) -> np.ndarray:
        """``∂φ/∂x = −(x − c)/w² · g`` (1/m) for points ``(..., 2)``; returns ``(..., K, 2)``."""
        pts = check_points(x, 'x', check)
        jac = out_buffer(out, (*pts.shape[:-1], self.size, 2))
        g = bump_values(pts, self.centres, self._w2)
        d = pts[..., None, :] - self.centres
        jac[..., 1:, :] = -(d / self._w2[:, None]) * g[..., None]
        jac[..., 0, :] = 0.0
        return jac


    def point_moments(self, m: object, P: object, *, check: bool = True) -> PointDBS:
        """``E φ``, ``Cov φ`` and ``E[∂φ/∂x]`` at ``x ~ N(m, P)`` over every bump (module
        docstring; ``O(K²)``: for small models; the local filter uses :func:`bump_moments`)."""
        m_ = check_points(m, 'm', check)
        P_ = as_float_array(P, 'P', ndim=None)
        if P_.shape != (*m_.shape[:-1], 2, 2):
            msg = f'P: expected shape {(*m_.shape[:-1], 2, 2)} (the batch axes of m), got {P_.shape}'
            raise ValidationError(msg)
        batch = m_.shape[:-1]
        k = self.size
        mean = np.empty((*batch, k))
        cov = np.zeros((*batch, k, k))
        jac = np.zeros((*batch, k, 2))
        for i in np.ndindex(*batch):
            e, c, g = bump_moments(m_[i], P_[i], self.centres, self._w2)
            assert c is not None
            mean[i + (slice(1, None),)] = e
            cov[i + (slice(1, None), slice(1, None))] = c
            jac[i + (slice(1, None),)] = g
        mean[..., 0] = 1.0
        return PointDBS(mean, cov, jac)

    def point_set_moments(self, m: object, P: object, offsets: object, *,
                          check: bool = True) -> BumpPointSet:
        """Moments of ``φ`` at the points ``x + o_i`` of ``x ~ N(m, P)`` over every bump (a
        multibeam ping, docs/multibeam.md §7.2): ``m`` ``(2,)`` m, ``P`` ``(2, 2)`` m², offsets
        ``(B, 2)`` m. ``O(B² K²)``: for small models; the local filter forms them over the
        bumps within reach of the swath only."""
        if check:
            m, P, offsets = check_point_set(m, P, offsets)
        m_ = np.asarray(m, dtype=np.float64)
        if m_.shape != (2,):
            msg = f'm: the local model takes one position (2,), got shape {m_.shape}'
            raise ValidationError(msg)
        return BumpPointSet(self.centres, self._w2, m_, np.asarray(P, dtype=np.float64),
                            np.asarray(offsets, dtype=np.float64))

    def trajectory_moments(self, means: object, cov: object) -> PointDBS:
        """Not available: the batch estimator needs a global basis (``map_model: hsgp``)."""
        msg = ('the local map model has no trajectory moments; refine a real seabed with '
               'map_model hsgp (a global basis)')
        raise ValidationError(msg)

    def random_walk_moments(self, means: object, same_time_cov: object) -> PointDBS:
        """Not available (see :meth:`trajectory_moments`)."""
        return self.trajectory_moments(means, same_time_cov)

    def map_moments(self, points: object, blocks: object) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of ``h`` at ``points`` (n, 2) for a θ held in independent blocks.

        ``blocks`` yields ``(features, mean, cov)``: feature indices (into θ, ≥ 1), their mean
        and covariance; bumps of no block are at their prior ``N(0, τ²)``. Row 0 (``d0``) is
        passed as a block ``([0], [d0], [[σ²]])``. Each bump contributes only within its support.
        """
        pts = check_points(points, 'points')
        n = pts.shape[0]
        mean = np.zeros(n)
        var = np.zeros(n)
        seen = np.zeros(self.size, dtype=bool)
        for feats, mu, cov in blocks:  # type: ignore[attr-defined]
            feats = np.asarray(feats, dtype=np.int64)
            seen[feats] = True
            if feats[0] == 0:                                   # the constant d0
                mean += float(mu[0])
                var += float(cov[0, 0])
                feats, mu, cov = feats[1:], mu[1:], cov[1:, 1:]
                if feats.size == 0:
                    continue
            near, g = self._near(pts, feats)
            if near.size == 0:
                continue
            mean[near] += g @ mu
            var[near] += np.einsum('pk,kl,pl->p', g, cov, g)
        rest = np.flatnonzero(~seen[1:]) + 1
        for chunk in np.array_split(rest, max(1, rest.size // 2048)):
            if chunk.size == 0:
                continue
            near, g = self._near(pts, chunk)
            if near.size:
                var[near] += (g * g) @ self.prior_variance[chunk]
        return mean, var

    def _near(self, pts: np.ndarray, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points within the support of any of ``feats`` and the bumps' values there."""
        c = self.centres[feats - 1]
        r = SUPPORT_WIDTHS * float(self.widths[feats - 1].max())
        lo, hi = c.min(axis=0) - r, c.max(axis=0) + r
        near = np.flatnonzero((pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0])
                              & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1]))
        return near, bump_values(pts[near], c, self._w2[feats - 1])

    def describe(self) -> str:
        """One line: bounds, kernel, scales, number of bumps and tiles."""
        b = self.bounds
        sc = ', '.join(f'{math.sqrt(2.0) * w:.3g} m' for w in self.scale_widths)
        lattice = '' if self.lattice_scale is None else \
            f' (lattices for {self.lattice_scale:g} m)'
        return (f'local: {self.size - 1} bumps in {self.tiles} tiles over x in [{b[0]:g}, '
                f'{b[1]:g}] m, y in [{b[2]:g}, {b[3]:g}] m; {self.kernel} l = '
                f'{self.length_scale:g} m as squared exponentials of {sc}{lattice} (weights '
                f'{np.round(self.weights, 3).tolist()}), relief std {self.relief_std:g} m')


def bump_values(x: np.ndarray, centres: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """``g_c(x) = exp(−|x − c|²/(2w_c²))`` for points ``(..., 2)``; returns ``(..., n)``."""
    dx = x[..., 0:1] - centres[:, 0]
    dy = x[..., 1:2] - centres[:, 1]
    return np.exp(-0.5 * (dx * dx + dy * dy) / w2)


def bump_moments(m: np.ndarray, P: np.ndarray, centres: np.ndarray, w2: np.ndarray, *,
                 pairs: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(E g (n,), Cov g (n, n), E ∇g (n, 2))`` of bumps at ``x ~ N(m, P)`` (module docstring).

    ``m`` ``(2,)`` m, ``P`` ``(2, 2)`` m² (positive semi-definite), ``centres`` ``(n, 2)``,
    ``w2`` ``(n,)`` squared widths (m²). Exact; with ``P = 0`` the values and gradients at ``m``.
    ``pairs=False`` skips the covariance (returned as None).
    """
    p00, p01, p11 = float(P[0, 0]), float(P[0, 1]), float(P[1, 1])
    mx, my = float(m[0]), float(m[1])
    cx, cy = centres[:, 0], centres[:, 1]
    # singles: A = P + w²I
    a, d = p00 + w2, p11 + w2
    det = a * d - p01 * p01
    ux, uy = mx - cx, my - cy
    ax = (d * ux - p01 * uy) / det
    ay = (a * uy - p01 * ux) / det
    eg = w2 / np.sqrt(det) * np.exp(-0.5 * (ux * ax + uy * ay))
    grad = np.stack([-ax * eg, -ay * eg], axis=1)
    if not pairs:
        return eg, None, grad
    # pairs: s = w_c² w_d² / (w_c² + w_d²), centre (w_d² c + w_c² d) / (w_c² + w_d²)
    sw = w2[:, None] + w2[None, :]
    s = w2[:, None] * w2[None, :] / sw
    fc, fd = w2[None, :] / sw, w2[:, None] / sw
    vx = mx - (fc * cx[:, None] + fd * cx[None, :])
    vy = my - (fc * cy[:, None] + fd * cy[None, :])
    A, D = p00 + s, p11 + s
    det2 = A * D - p01 * p01
    q = (D * vx * vx - 2.0 * p01 * vx * vy + A * vy * vy) / det2
    ddx = cx[:, None] - cx[None, :]
    ddy = cy[:, None] - cy[None, :]
    egg = s / np.sqrt(det2) * np.exp(-0.5 * (q + (ddx * ddx + ddy * ddy) / sw))
    egg -= eg[:, None] * eg[None, :]
    return eg, egg, grad

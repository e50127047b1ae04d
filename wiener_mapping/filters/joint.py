"""Joint affine point filter: the parallel point filter plus the x–θ cross-covariance (docs/model.md §8).

The thesis's filter (:mod:`wiener_mapping.filters.thesis`) updates x and θ from one innovation as if
they were independent, so it never learns that a position error and a parameter error can
explain the same residual. Here the state is ``z = [x; θ]`` with the joint covariance
``Z = [[P, Pxθ], [Pxθᵀ, Σθ]]`` and one affine MMSE update of z per depth, with moments from the
DBS and Stein's lemma (``Cov(x, h(x)) = P E[∇h]``), to first order in ``Pxθ``::

    (μφ, Σφ, C) = DBS(m, P),   g = Cᵀθ̂
    E[y]      ≈ θ̂ᵀμφ + tr(C Pxθ)
    Cov(x, y) ≈ P g + Pxθ μφ
    Cov(θ, y) ≈ Pxθᵀ g + Σθ μφ
    Var(y)    ≈ μφᵀΣθμφ + tr(Σφ(Σθ + θ̂θ̂ᵀ)) + 2 μφᵀPxθᵀg + σv²
    z += c e / s,   Z -= c cᵀ / s        (c = Cov(z, y), s = Var(y), e = y - E[y])

The time update adds the displacement to m and ``Q·dt`` to P and leaves Pxθ and Σθ unchanged.

Approximations (all first order, stated so they can be measured): the DBS is taken at the
marginal ``N(m, P)``, ignoring the dependence of θ and x in the second moments; ``E[y]`` and
``Cov`` keep only the first-order Stein terms in ``Pxθ``. Because the truncated ``Var(y)`` can
fall below what any consistent joint Gaussian allows, it is floored at the projection bound
``s ≥ cᵀZ⁻¹c + σv²`` (the variance of y is at least that of its best linear predictor from z plus
the independent noise), which keeps Z positive definite. No solve is needed: with
``v = [g; μφ]`` the cross-covariance is ``c = Z v``, so ``cᵀZ⁻¹c = vᵀZv`` and, since
``vᵀZv = gᵀPg + 2 μφᵀPxθᵀg + μφᵀΣθμφ``, the floor amounts to::

    s = vᵀZv + max(tr(Σφ(Σθ + θ̂θ̂ᵀ)) − gᵀPg, 0) + σv²

i.e. the exact DBS variance of the relief term never counts for less than its linearization.

Outliers: an optional innovation gate skips updates with ``|e| > gate·√s``; an optional
saturation ``c`` instead applies every update with ``s' = max(s, (e/c)²)``, so an implausible
innovation moves the estimate as much as one of ``c`` standard deviations would (a
redescending robust update: the correction ``c e/s'`` falls as ``1/e`` beyond ``c√s``). A hard
gate starves a filter whose estimate has drifted, because every innovation it then sees is
large; saturation keeps pulling it back while a gross outlier still barely moves it
(docs/robustness.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import dsyrk

from wiener_mapping.filters.base import FilterPrior, Gaussian, UpdateInfo, check_prior, readonly
from wiener_mapping.filters.inputs import (accept_all, check_depth, check_displacement,
                                           check_extra_variance, check_step, check_variance,
                                           column, dot, frobenius, matvec, maximum, outer,
                                           vecmat)
from wiener_mapping.filters.points import (PingErrors, check_errors, check_points,
                                           error_covariance)
from wiener_mapping.filters.thesis import position_noise
from wiener_mapping.errors import ValidationError
from wiener_mapping.models.base import MapModel, PointSetModel, check_model
from wiener_mapping.validation import as_covariance, as_positive


@dataclass(frozen=True, eq=False, slots=True)
class JointState:
    """State of a :class:`JointFilter`: the Gaussian of ``z = [x; θ]`` (read-only arrays).

    Attributes:
        mean: ``(..., 2+K)`` ``[m; θ̂]`` (m).
        cov: ``(..., 2+K, 2+K)`` ``Z = [[P, Pxθ], [Pxθᵀ, Σθ]]`` (m²).
    """

    mean: np.ndarray
    cov: np.ndarray

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch axes (``()`` for one run)."""
        return self.mean.shape[:-1]

    @property
    def position(self) -> np.ndarray:
        """``(..., 2)`` position mean (a view)."""
        return self.mean[..., :2]

    @property
    def theta(self) -> np.ndarray:
        """``(..., K)`` θ̂ (a view)."""
        return self.mean[..., 2:]


class JointFilter:
    """Joint affine x–θ filter (docs/model.md §8), see the module docstring.

    Args:
        model: the map model (K features).
        process_noise: density ``Q`` in m²/s (scalar, diagonal or 2×2, PSD).
        measurement_variance: default σv² in m².
        gate: optional innovation gate in standard deviations: a gated update is skipped
            (``accepted = False``).
        saturation: optional innovation saturation ``c`` in standard deviations: an update whose
            normalized innovation exceeds ``c`` is applied with its variance raised to ``(e/c)²``,
            i.e. as if the innovation were ``c`` standard deviations. With a gate, gated updates are
            then applied saturated instead of skipped (``accepted`` still reports the gate).
        unresolved: add the model's relief above its basis's cut-off (the hsgp model:
            :meth:`~wiener_mapping.models.hilbert.HilbertGP.unresolved_covariance`) to every
            depth's variance, and between the beams of a ping its covariance
            (docs/multibeam.md §11). Off: the basis is taken as the whole seabed.
    """

    name: ClassVar[str] = 'joint'
    stochastic: ClassVar[bool] = False

    def __init__(self, model: MapModel, process_noise: object, measurement_variance: float, *,
                 gate: float | None = None, saturation: float | None = None,
                 unresolved: bool = False) -> None:
        self.model = check_model(model)
        if unresolved and not hasattr(self.model, 'unresolved_covariance'):
            msg = (f'unresolved: the {type(self.model).__name__} model has no relief beyond its '
                   'basis to add (the hsgp model has; docs/multibeam.md §11)')
            raise ValidationError(msg)
        self.unresolved = bool(unresolved)
        self._unresolved_var = float(self.model.unresolved_variance()) if unresolved else 0.0  # type: ignore[attr-defined]
        self.process_noise = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
        readonly(self.process_noise)
        self.measurement_variance = as_positive(measurement_variance, 'measurement_variance')
        self.gate = None if gate is None else as_positive(gate, 'gate')
        self.saturation = None if saturation is None else as_positive(saturation, 'saturation')

    def initial(self, prior: FilterPrior, batch_shape: tuple[int, ...] = ()) -> JointState:
        """``z = [x₀; θ]`` with the independent priors (zero cross-covariance), broadcast to
        ``batch_shape``."""
        th, sig, mx, px = check_prior(prior, self.model.size, batch_shape)
        k = self.model.size
        z = np.concatenate((mx, th), axis=-1)
        Z = np.zeros((*th.shape[:-1], 2 + k, 2 + k))
        Z[..., :2, :2] = px
        Z[..., 2:, 2:] = sig
        readonly(z, Z)
        return JointState(z, Z)

    def predict(self, state: JointState, displacement: object, dt: object,
                extra_variance: object = 0.0) -> JointState:
        """Time update: ``m += displacement``, ``P += Q·dt + extra_variance·I``; θ, Σθ and Pxθ
        are unchanged (θ is static, the random walk of x independent of it)."""
        bs = state.batch_shape
        d = check_displacement(displacement, bs)
        dt = check_step(dt, bs)
        extra = check_extra_variance(extra_variance, bs)
        z = state.mean.copy()
        z[..., :2] += d
        Z = state.cov.copy()
        Z[..., :2, :2] += position_noise(self.process_noise, dt, extra)
        readonly(z, Z)
        return JointState(z, Z)

    def update(self, state: JointState, depth: object,
               variance: object | None = None) -> tuple[JointState, UpdateInfo]:
        """Joint measurement update with depth y (m) and σv² (m², default: the filter's).

        Returns the new state and the innovation ``e = y − E[y]`` with its (floored) variance.
        """
        bs = state.batch_shape
        y = check_depth(depth, bs)
        r = check_variance(variance, self.measurement_variance, bs) + self._unresolved_var
        z, Z = state.mean, state.cov
        mo = self.model.point_moments(z[..., :2], Z[..., :2, :2], check=False)
        v, c, e, s, ok, ginv = joint_innovation(z, Z, mo.mean, mo.cov, mo.jacobian, y, r,
                                                self.gate, self.saturation, bs)
        if ginv is None:
            return state, UpdateInfo(e, s, ok)
        z2, Z2 = apply_gain(z, Z, c, ginv, e)
        readonly(z2, Z2)
        return JointState(z2, Z2), UpdateInfo(e, s, ok)

    def update_points(self, state: JointState, depths: object, offsets: object,
                      variances: object | None = None,
                      errors: PingErrors | None = None) -> tuple[JointState, UpdateInfo]:
        """One vector update with the B depths of a ping (docs/multibeam.md §3).

        ``y_i = h_θ(x + o_i) + v_i`` with offsets ``o_i`` (m, map frame) and independent beam
        noise of variance ``variances[i]`` (m²). The moments of §8 of docs/model.md become, with
        ``v_i = [g_i; μφ_i]`` stacked into ``V`` (B × (2+K)) and ``D`` the depth covariance beyond
        its linearization in x (positive semi-definite, no floor needed)::

            E[y_i] ≈ θ̂ᵀμφ_i + tr(C_i Pxθ),   Cov(z, y) ≈ Z Vᵀ,   S = V Z Vᵀ + D + diag(r)

        and ``z += Z Vᵀ S⁻¹ e``, ``Z −= Z Vᵀ S⁻¹ V Z`` through a Cholesky factor of S. For one beam
        at zero offset this is :meth:`update` (to rounding). Robustness acts per beam on
        ``e_i / √S_ii``: saturation adds ``(e_i/c)² − S_ii`` to the beam's noise variance when
        that is positive; a gate without saturation removes the gated beams from the update.
        ``errors`` (:class:`~wiener_mapping.filters.points.PingErrors`) adds the covariance of
        the error sources that act through the seabed's slope, at the expected gradients
        ``g_i`` (docs/multibeam.md §4): diagonal for the per-beam sources, dense for the shared
        ones.

        Returns:
            The new state and per-beam diagnostics (``(..., B)`` innovations, their variances
            ``S_ii`` and the gate's flags).
        """
        if not isinstance(self.model, PointSetModel):
            msg = (f'update_points: the {type(self.model).__name__} model has no closed-form '
                   'moments at shifted points (docs/multibeam.md §2)')
            raise ValidationError(msg)
        bs = state.batch_shape
        y, o, r = check_points(depths, offsets, variances, self.measurement_variance, bs)
        errs = check_errors(errors, y.shape[-1])
        z, Z = state.mean, state.cov
        m, theta = z[..., :2], z[..., 2:]
        P, pxt, sig = Z[..., :2, :2], Z[..., :2, 2:], Z[..., 2:, 2:]
        mo = self.model.point_set_moments(m, P, o, check=False)
        g = mo.depth_gradients(theta)                                   # (..., B, 2)
        V = np.concatenate((g, mo.mean), axis=-1)                       # (..., B, 2+K)
        c = Z @ np.swapaxes(V, -1, -2)                                  # Cov(z, y), (..., 2+K, B)
        ey = (mo.mean @ theta[..., :, None])[..., 0] + np.einsum(
            '...bkd,...dk->...b', mo.jacobian, pxt)
        S = V @ c + mo.residual_covariance(theta, sig)
        if self.unresolved:     # the relief above the basis's cut-off, shared by close beams
            S = S + self.model.unresolved_covariance(o)  # type: ignore[attr-defined]
        if errs is not None:
            diag, dense = error_covariance(errs, g)
            r = r + diag
            if dense is not None:
                S = S + dense
        out = ping_update(z, Z, c, S, y - ey, r, self.gate, self.saturation, bs)
        if out[0] is None:
            return state, out[2]
        z2, Z2, info = out
        readonly(z2, Z2)
        return JointState(z2, Z2), info

    def summary(self, state: JointState) -> Gaussian:
        """Views of the means and covariance blocks of ``[x; θ]``."""
        z, Z = state.mean, state.cov
        return Gaussian(z[..., :2], Z[..., :2, :2], z[..., 2:], Z[..., 2:, 2:], Z[..., :2, 2:])


def joint_innovation(z: np.ndarray, Z: np.ndarray, mu: np.ndarray, cov: np.ndarray,
                     jac: np.ndarray, y: object, r: object, gate: float | None,
                     saturation: float | None, bs: tuple[int, ...],
                     gradient: np.ndarray | None = None) -> tuple[
                         np.ndarray, np.ndarray, object, object, object, object]:
    """The joint affine update's moments for ``z = [m; θ]`` with ``Z = Cov(z)`` (module docstring).

    ``mu``, ``cov``, ``jac`` are the feature moments ``μφ``, ``Σφ``, ``C`` at the position
    (``(…, K)``, ``(…, K, K)``, ``(…, K, 2)``). Returns ``v = [Cᵀθ̂; μφ]``, ``c = Z v = Cov(z, y)``,
    the innovation ``e``, its floored variance ``s``, the gate's verdict and the gain factor
    ``1/s'`` (``s'`` saturated; zero for a gated run; None when every run was gated).
    ``gradient`` ``(…, 2)`` replaces ``Cᵀθ̂`` as the position's regressor (the local filter's
    lagged Jacobian, docs/real_seabed.md §6.2).
    """
    theta = z[..., 2:]
    P, pxt, sig = Z[..., :2, :2], Z[..., :2, 2:], Z[..., 2:, 2:]
    g = vecmat(theta, jac)                                          # E[∇h_θ̂] = Cᵀθ̂
    tr = frobenius(cov, sig) + dot(theta, matvec(cov, theta))       # tr(Σφ(Σθ + θ̂θ̂ᵀ))
    # the floor below keeps Cᵀθ̂: it is the features' own spread, whatever the regressor
    v = np.concatenate((g if gradient is None else gradient, mu), axis=-1)   # [g; μφ]
    c = matvec(Z, v)                                                # Cov(z, y) = Z v
    # E[y] ≈ θ̂ᵀμφ + tr(C Pxθ); Var(y) floored at the projection bound vᵀZv + σv²
    ey = dot(theta, mu) + frobenius(jac, np.swapaxes(pxt, -1, -2))
    s = dot(v, c) + maximum(tr - dot(g, matvec(P, g)), 0.0) + r
    e = y - ey
    if gate is None:
        ok = accept_all(bs)
    else:
        ok = np.abs(e) <= gate * s ** 0.5
    if saturation is not None:
        ginv = 1.0 / maximum(s, (e / saturation) ** 2)
    elif gate is None:
        ginv = 1.0 / s
    else:
        if not ok.any():
            return v, c, e, s, ok, None
        ginv = np.where(ok, 1.0 / s, 0.0)        # a gated run: a zero gain changes nothing
    return v, c, e, s, ok, ginv


def apply_gain(z: np.ndarray, Z: np.ndarray, c: np.ndarray, ginv: object,
               e: object) -> tuple[np.ndarray, np.ndarray]:
    """``z + c e/s'`` and ``Z − c cᵀ/s'`` (``ginv = 1/s'``), the downdate exactly symmetric."""
    cs = c * column(ginv ** 0.5)                 # (c√g)(c√g)ᵀ is exactly symmetric
    # Z + (−cs csᵀ) in place of Z − cs csᵀ: the same bits (a − b = a + (−b) in IEEE
    # arithmetic) with one fresh N×N buffer instead of two
    down = outer(cs, -cs)
    down += Z
    return z + c * column(ginv * e), down


def ping_update(z: np.ndarray, Z: np.ndarray, c: np.ndarray, S: np.ndarray, e: np.ndarray,
                r: np.ndarray, gate: float | None, saturation: float | None,
                bs: tuple[int, ...]) -> tuple[np.ndarray | None, np.ndarray | None, UpdateInfo]:
    """The vector update of one ping (docs/multibeam.md §3) from its moments.

    ``z`` ``(..., N)`` and ``Z`` the state, ``c = Cov(z, y)`` ``(..., N, B)``, ``S`` the
    covariance of the depths without the beams' own noise ``(..., B, B)``, ``e = y − E[y]``
    ``(..., B)`` and the beams' noise variances ``r`` ``(..., B)`` (m²). Robustness per beam on
    ``e_i/√S_ii``: saturation raises the beam's noise by ``max((e_i/κ)² − S_ii, 0)``; a gate
    without saturation removes the gated beams. Returns ``(z', Z', info)``, or
    ``(None, None, info)`` when every beam was gated.
    """
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    e_info = e
    s_diag = np.diagonal(S, axis1=-2, axis2=-1).copy()
    s_diag += r
    ok = (np.ones(e.shape, dtype=bool) if gate is None
          else np.abs(e) <= gate * np.sqrt(s_diag))
    noise = r.copy()
    if saturation is not None:
        noise += np.maximum((e / saturation) ** 2 - s_diag, 0.0)
    elif gate is not None and not ok.all():
        if not ok.any():
            return None, None, UpdateInfo(e_info, s_diag, ok)
        # a gated beam leaves the update: no gain, no coupling to the other beams
        out = ~ok
        c = c * ok[..., None, :]
        e = np.where(ok, e, 0.0)
        S = S * (ok[..., :, None] & ok[..., None, :])
        noise = np.where(out, 1.0, noise)
    idx = np.arange(e.shape[-1])
    S[..., idx, idx] += noise
    L = np.linalg.cholesky(S)
    if not bs:
        # [cᵀ e] (B, N+1) in the LAPACK's column order, solved in place: no copy of a C-ordered
        # right-hand side into that order (cᵀ's copy is contiguous when c is C-ordered)
        n = c.shape[-2]
        rhs = np.empty((e.shape[-1], n + 1), order='F')
        rhs[:, :n] = c.T
        rhs[:, n] = e
        X = solve_triangular(L, rhs, lower=True, check_finite=False, overwrite_b=True)
    else:
        rhs = np.concatenate((np.swapaxes(c, -1, -2), e[..., :, None]), axis=-1)  # (..., B, N+1)
        X = np.linalg.solve(L, rhs)
    Y, w = X[..., :-1], X[..., -1]                                      # L⁻¹cᵀ, L⁻¹e
    z2 = z + (np.swapaxes(Y, -1, -2) @ w[..., :, None])[..., 0]
    if not bs:
        # Z − YᵀY as a symmetric rank-B downdate into one triangle (half the flops of the
        # product), mirrored (docs/multibeam.md §15.1); Z is symmetric, so its transpose is
        # Z in the BLAS's column order (no transposing copy; the BLAS reads one triangle)
        Z2 = symmetric_from_upper(dsyrk(-1.0, Y, beta=1.0, c=Z.T, trans=1))
    else:
        Z2 = Z - np.swapaxes(Y, -1, -2) @ Y
        Z2 = 0.5 * (Z2 + np.swapaxes(Z2, -1, -2))
    return z2, Z2, UpdateInfo(e_info, s_diag, ok)


#: Rows per block of :func:`symmetric_from_upper`'s mirror: a block row and the column band it
#: is read from stay in the cache.
MIRROR_BLOCK = 64


def symmetric_from_upper(U: np.ndarray) -> np.ndarray:
    """The exactly symmetric matrix whose upper triangle is that of ``U`` ``(n, n)``, in
    Fortran order (the triangle a BLAS symmetric product writes; the other holds anything), as
    a C-ordered view of ``U``, which is overwritten: ``Uᵀ``'s lower triangle is copied to its
    upper one block row by block row (a whole transposed copy of a large matrix misses the
    cache at every element)."""
    L = U.T                                     # C-ordered; its lower triangle is U's upper
    n = L.shape[0]
    flat = L.view()
    flat.shape = (n * n,)                       # raises rather than copy a strided U
    for i0 in range(0, n, MIRROR_BLOCK):
        i1 = min(i0 + MIRROR_BLOCK, n)
        L[i0:i1, i1:] = L[i1:, i0:i1].T
        # the diagonal block's strict lower triangle to its upper one, through the flat
        # offsets of both from the block's corner (np.tril's masks cost several times more)
        upper, lower = _mirror_offsets(i1 - i0, n)
        blk = flat[i0 * (n + 1):]
        blk[upper] = blk[lower]
    return L


@lru_cache(maxsize=64)
def _mirror_offsets(b: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat offsets, from a ``(b, b)`` diagonal block's corner in a C-ordered ``(n, n)``
    matrix, of the block's strict upper triangle ``(i, j > i)`` and of the entries ``(j, i)``
    mirroring them, row by row."""
    i, j = np.triu_indices(b, 1)
    upper, lower = i * n + j, j * n + i
    upper.flags.writeable = False
    lower.flags.writeable = False
    return upper, lower

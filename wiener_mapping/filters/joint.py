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

from typing import Any

import math

import numpy as np

from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.models.moments import pair_kernel, relief_moments
from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.thesis import (FilterState, MomentCheckpoint, UpdateInfo,
                                         depth_and_variance, displacement2, step_length)
from wiener_mapping.validation import as_covariance, as_float_array, as_positive


class JointPointFilter(MomentCheckpoint):
    """Joint affine x–θ filter (docs/model.md §8) with the :class:`~wiener_mapping.filters.thesis.PointFilter` API.

    Args:
        basis: Seabed basis with K terms.
        theta_mean: ``(K,)`` or ``(..., K)`` prior mean of θ.
        theta_cov: ``K×K`` prior covariance of θ.
        x0_mean: ``(2,)`` or ``(..., 2)`` prior mean of the first position.
        x0_cov: ``2×2`` prior covariance of that position.
        process_noise: density ``Q`` in m²/s.
        measurement_variance: default σv² in m².
        batch_shape: leading batch shape.
        gate: optional innovation gate in standard deviations.
        saturation: optional innovation saturation ``c`` in standard deviations: an update whose
            normalized innovation exceeds ``c`` is applied with its variance raised to ``(e/c)²``,
            i.e. as if the innovation were ``c`` standard deviations. With a gate, gated updates are
            then applied saturated instead of skipped (``accepted`` still reports the gate).
    """

    def __init__(self, basis: FourierBasis, theta_mean: object, theta_cov: object,
                 x0_mean: object, x0_cov: object, process_noise: object,
                 measurement_variance: float, *, batch_shape: tuple[int, ...] = (),
                 gate: float | None = None, saturation: float | None = None) -> None:
        self.basis = basis
        k = basis.size
        self._k = k
        self._f1 = np.ascontiguousarray(basis.frequencies[1:])
        self._kernel = pair_kernel(self._f1)
        self.batch_shape = tuple(int(b) for b in batch_shape)
        bs = self.batch_shape
        th = as_float_array(theta_mean, 'theta_mean', ndim=None)
        if th.shape[-1:] != (k,):
            msg = f'theta_mean: expected shape (..., {k}), got {th.shape}'
            raise ValidationError(msg)
        sig = as_covariance(theta_cov, 'theta_cov', k, allow_scalar=False, batch=True)
        mx = as_float_array(x0_mean, 'x0_mean', ndim=None)
        if mx.shape[-1:] != (2,):
            msg = f'x0_mean: expected shape (..., 2), got {mx.shape}'
            raise ValidationError(msg)
        px = as_covariance(x0_cov, 'x0_cov', 2, batch=True, allow_singular=True)
        self.process_noise = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
        self.measurement_variance = as_positive(measurement_variance, 'measurement_variance')
        self.gate = None if gate is None else as_positive(gate, 'gate')
        self.saturation = None if saturation is None else as_positive(saturation, 'saturation')
        try:
            self._z = np.empty((*bs, 2 + k))
            self._z[..., :2] = mx
            self._z[..., 2:] = th
            self._Z = np.zeros((*bs, 2 + k, 2 + k))
            self._Z[..., :2, :2] = px
            self._Z[..., 2:, 2:] = sig
        except ValueError:
            msg = f'batch_shape: priors cannot be broadcast to batch shape {bs}'
            raise ValidationError(msg) from None
        self._f1t = np.ascontiguousarray(self._f1.T)
        self._v = np.zeros(2 + k)       # [g; μφ] of the unbatched update (μφ₀ = 1)
        self._v[2] = 1.0
        self.steps = 0
        self.time = 0.0

    # ----------------------------------------------------------------------------------- state
    @property
    def theta(self) -> np.ndarray:
        """``(..., K)`` current θ̂ (a view)."""
        return self._z[..., 2:]

    @property
    def theta_cov(self) -> np.ndarray:
        """``(..., K, K)`` current Σθ (a view)."""
        return self._Z[..., 2:, 2:]

    @property
    def position(self) -> np.ndarray:
        """``(..., 2)`` current position estimate (a view)."""
        return self._z[..., :2]

    @property
    def position_cov(self) -> np.ndarray:
        """``(..., 2, 2)`` current position covariance (a view)."""
        return self._Z[..., :2, :2]

    @property
    def cross_cov(self) -> np.ndarray:
        """``(..., 2, K)`` current cross-covariance ``Pxθ`` (a view)."""
        return self._Z[..., :2, 2:]

    @property
    def joint_cov(self) -> np.ndarray:
        """``(..., 2+K, 2+K)`` joint covariance of ``[x; θ]`` (a view)."""
        return self._Z

    @property
    def state(self) -> FilterState:
        """A copy of the state, including the cross-covariance.

        The fields are views into one private copy of ``z`` and ``Z`` (two copies instead of
        five: the pipeline takes two states per pair).
        """
        z, Z = self._z.copy(), self._Z.copy()
        return FilterState(z[..., 2:], Z[..., 2:, 2:], z[..., :2], Z[..., :2, :2], self.steps,
                           self.time, Z[..., :2, 2:])

    @state.setter
    def state(self, value: FilterState) -> None:
        bs, k = self.batch_shape, self._k
        cross = np.zeros((*bs, 2, k)) if value.cross_cov is None else value.cross_cov
        for name, arr, core in (('theta', value.theta, (k,)), ('theta_cov', value.theta_cov, (k, k)),
                                ('position', value.position, (2,)),
                                ('position_cov', value.position_cov, (2, 2)),
                                ('cross_cov', cross, (2, k))):
            if np.shape(arr) != (*bs, *core):
                msg = f'state: {name} has shape {np.shape(arr)}, this filter needs {(*bs, *core)}'
                raise ValidationError(msg)
        self._z[..., :2] = value.position
        self._z[..., 2:] = value.theta
        self._Z[..., :2, :2] = value.position_cov
        self._Z[..., 2:, 2:] = value.theta_cov
        self._Z[..., :2, 2:] = cross
        self._Z[..., 2:, :2] = np.swapaxes(cross, -1, -2)
        self.steps = int(value.steps)
        self.time = float(value.time)

    def to_dict(self) -> dict[str, Any]:
        """Full checkpoint, including the cross-covariance."""
        return self.state.to_dict()

    # ------------------------------------------------------------------------------- recursion
    def inflate_position(self, variance: float) -> None:
        """Adds ``variance·I`` (m²) to the position covariance, e.g. over a velocity gap."""
        v = as_positive(variance, 'variance', allow_zero=True)
        self._Z[..., 0, 0] += v
        self._Z[..., 1, 1] += v

    def predict(self, displacement: object, dt: float) -> None:
        """Time update: ``m += displacement``, ``P += Q·dt``; θ, Σθ and Pxθ are unchanged."""
        if not self.batch_shape:
            dx, dy = displacement2(displacement)
            dt = step_length(dt)
            self._z[0] += dx
            self._z[1] += dy
            if dt > 0.0:
                self._Z[:2, :2] += self.process_noise * dt
            self.time += dt
            return
        d = np.asarray(displacement, dtype=float)
        if d.shape[-1:] != (2,) or not np.all(np.isfinite(d)):
            msg = f'displacement: expected finite values of shape (..., 2), got {d.shape}'
            raise ValidationError(msg)
        dt = float(dt)
        if not (dt >= 0.0 and np.isfinite(dt)):
            msg = f'dt: expected a finite non-negative step length in seconds, got {dt}'
            raise ValidationError(msg)
        self._z[..., :2] += d
        if dt > 0.0:
            self._Z[..., :2, :2] += self.process_noise * dt
        self.time += dt

    def step(self, displacement: object, dt: float, depth: object,
             variance: object | None = None) -> UpdateInfo:
        """One (displacement, depth) pair: :meth:`predict` then :meth:`update`."""
        self.predict(displacement, dt)
        return self.update(depth, variance)

    def update(self, depth: object, variance: object | None = None) -> UpdateInfo:
        """Joint measurement update with depth y (metres) and σv² (default: the filter's)."""
        if not self.batch_shape:
            return self._update_single(*depth_and_variance(depth, variance,
                                                           self.measurement_variance))
        y = np.asarray(depth, dtype=float)
        if y.shape not in ((), self.batch_shape) or not np.all(np.isfinite(y)):
            msg = f'depth: expected finite values of shape {self.batch_shape}, got {y.shape}'
            raise ValidationError(msg)
        r = self.measurement_variance if variance is None else np.asarray(variance, dtype=float)
        if np.any(~np.isfinite(r)) or np.any(r <= 0):
            msg = f'variance: measurement variance must be finite and positive, got {r}'
            raise ValidationError(msg)
        z, Z, n = self._z, self._Z, self._k - 1
        m, theta = z[..., :2], z[..., 2:]
        P, pxt = Z[..., :2, :2], Z[..., :2, 2:]
        lead = P.shape[:-2]
        a = m @ self._f1.T
        G = (P.reshape(*lead, 4) @ self._kernel).reshape(*lead, n, n)
        u, w, h = relief_moments(a, G)
        th1 = theta[..., 1:]
        # tr(Σφ(Σθ + θ̂θ̂ᵀ)) over the non-constant terms (the constant φ₀ = 1 has no variance)
        tr = 4.0 * np.einsum('...mn,...mn->...', Z[..., 3:, 3:] + th1[..., :, None] * th1[..., None, :], h)
        v = np.empty((*lead, self._k + 2))
        v[..., :2] = -2.0 * np.einsum('...n,...ni->...i', th1 * w, self._f1)   # g = Cᵀθ̂
        v[..., 2] = 1.0
        v[..., 3:] = 2.0 * u                                                    # μφ
        g = v[..., :2]
        c = np.einsum('...ij,...j->...i', Z, v)                                 # Cov(z, y)
        q = np.einsum('...i,...i->...', v, c)
        gpg = np.einsum('...i,...ij,...j->...', g, P, g)
        ey = (np.einsum('...k,...k->...', theta, v[..., 2:])
              - 2.0 * np.einsum('...n,...in,ni->...', w, pxt[..., :, 1:], self._f1))
        s = q + np.maximum(tr - gpg, 0.0) + r
        e = y - ey
        if self.gate is not None:
            ok = np.abs(e) <= self.gate * np.sqrt(s)
        else:
            ok = np.ones(np.shape(s), dtype=bool)
        if self.saturation is not None:
            ginv = 1.0 / np.maximum(s, (e / self.saturation) ** 2)
        else:
            ginv = np.where(ok, 1.0 / s, 0.0)
        z += c * (ginv * e)[..., None]
        cs = c * np.sqrt(ginv)[..., None]            # (c√g)(c√g)ᵀ is exactly symmetric
        Z -= cs[..., :, None] * cs[..., None, :]
        self.steps += 1
        return UpdateInfo(e, s, ok)

    def _update_single(self, y: float, r: float) -> UpdateInfo:
        # The batched update written for one run: the same algebra in few numpy calls.
        z, Z, f1 = self._z, self._Z, self._f1
        n = self._k - 1
        th1 = z[3:]
        P = Z[:2, :2]
        a = f1 @ z[:2]
        G = (P.reshape(4) @ self._kernel).reshape(n, n)
        u, w, h = relief_moments(a, G)
        tr = 4.0 * (float(np.vdot(Z[3:, 3:], h)) + float(th1 @ h @ th1))
        v = self._v
        v[:2] = -2.0 * ((th1 * w) @ f1)
        v[3:] = 2.0 * u
        g = v[:2]
        c = Z @ v
        q = float(v @ c)
        gx, gy = g.tolist()
        (pxx, pxy), (_, pyy) = P.tolist()
        gpg = gx * gx * pxx + 2.0 * gx * gy * pxy + gy * gy * pyy
        ey = float(z[2:] @ v[2:]) - 2.0 * float(w @ (self._f1t * Z[:2, 3:]).sum(axis=0))
        s = q + max(tr - gpg, 0.0) + r
        e = y - ey
        ok = self.gate is None or abs(e) <= self.gate * math.sqrt(s)
        if self.saturation is not None:
            s_used = max(s, (e / self.saturation) ** 2)
        else:
            s_used = s if ok else 0.0
        if s_used:
            z += c * (e / s_used)
            cs = c / math.sqrt(s_used)
            Z -= np.outer(cs, cs)
        self.steps += 1
        return UpdateInfo(e, s, ok)

"""Parallel point filter: the online dual state-parameter estimator (docs/model.md §3, thesis Algorithm 6).

One step per (displacement, depth) pair. With ``A = I`` the time update adds the caller's
displacement (velocity × Δt or an integrated velocity stream) to the position mean and ``Q·Δt``
to its covariance; the measurement update applies the affine MMSE updates of θ and x from the same
innovation, both computed from the DBS of the predicted position and the parameters *before* this
step ("parallel")::

    (μφ, Σφ, C) = DBS(m⁻, P⁻)
    s  = μφᵀ Σθ μφ + tr(Σφ (Σθ + θ̂θ̂ᵀ)) + σv²,   e = y - μφᵀθ̂
    θ̂ += Σθμφ e/s,   Σθ -= Σθμφμφᵀ Σθ/s
    c  = Cᵀθ̂,   m = m⁻ + P⁻c e/s,   P = P⁻ - P⁻ccᵀP⁻/s

Every array carries optional leading batch axes, so the same code runs many independent filters at
once (Monte Carlo studies). The covariance downdates keep exact symmetry (``vvᵀ/s`` is symmetric in
floating point) and stay positive definite because ``s ≥ cᵀP⁻c + σv²`` and ``s ≥ μφᵀΣθμφ + σv²``
(Stein's lemma: the variance of h(x) dominates that of its linear regression on x).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any, NamedTuple

import numpy as np

from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.models.moments import DIRECT_FORM_MAX, pair_kernel, relief_moments
from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_covariance, as_float_array, as_positive


@dataclass
class FilterState:
    """Readable, serializable state of a :class:`PointFilter` (arrays may carry batch axes).

    Attributes:
        theta: ``(..., K)`` parameter estimate θ̂.
        theta_cov: ``(..., K, K)`` its covariance Σθ.
        position: ``(..., 2)`` position estimate x̂ (metres, map frame; after the last update).
        position_cov: ``(..., 2, 2)`` its covariance P (m²).
        steps: number of measurement updates applied.
        time: elapsed filter time in seconds (sum of the step lengths).
        cross_cov: ``(..., 2, K)`` position–parameter cross-covariance ``Pxθ`` for filters that
            keep it (:class:`~wiener_mapping.filters.joint.JointPointFilter`); None otherwise.
    """

    theta: np.ndarray
    theta_cov: np.ndarray
    position: np.ndarray
    position_cov: np.ndarray
    steps: int = 0
    time: float = 0.0
    cross_cov: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict (lists and numbers) for JSON/YAML checkpoints."""
        out = {'theta': self.theta.tolist(), 'theta_cov': self.theta_cov.tolist(),
               'position': self.position.tolist(), 'position_cov': self.position_cov.tolist(),
               'steps': int(self.steps), 'time': float(self.time)}
        if self.cross_cov is not None:
            out['cross_cov'] = self.cross_cov.tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FilterState:
        """Inverse of :meth:`to_dict`; validates shapes, finiteness and covariances."""
        missing = {'theta', 'theta_cov', 'position', 'position_cov'} - set(data)
        if missing:
            msg = f'state: missing keys {sorted(missing)}'
            raise ValidationError(msg)
        theta = as_float_array(data['theta'], 'state.theta', ndim=None)
        k = theta.shape[-1] if theta.ndim else 0
        batch = theta.shape[:-1]
        sig = as_float_array(data['theta_cov'], 'state.theta_cov', shape=(*batch, k, k))
        pos = as_float_array(data['position'], 'state.position', shape=(*batch, 2))
        pc = as_float_array(data['position_cov'], 'state.position_cov', shape=(*batch, 2, 2))
        as_covariance(sig, 'state.theta_cov', k, batch=True)
        as_covariance(pc, 'state.position_cov', 2, batch=True)
        steps = int(data.get('steps', 0))
        t = float(data.get('time', 0.0))
        if steps < 0 or not np.isfinite(t):
            msg = f'state: invalid steps/time ({steps}, {t})'
            raise ValidationError(msg)
        cross = data.get('cross_cov')
        if cross is not None:
            cross = as_float_array(cross, 'state.cross_cov', shape=(*batch, 2, k))
        return cls(theta, sig, pos, pc, steps, t, cross)


class UpdateInfo(NamedTuple):
    """Diagnostics of one measurement update (floats, or arrays with the filter's batch shape).

    Attributes:
        innovation: ``e = y - μφᵀθ̂`` in metres.
        innovation_var: ``s`` in m².
        accepted: whether the update was applied (False when gated out).
    """

    innovation: Any
    innovation_var: Any
    accepted: Any

    @property
    def normalized(self) -> Any:
        """Normalized innovation ``e / √s`` (standard normal when the filter is consistent)."""
        return self.innovation / np.sqrt(self.innovation_var)


def displacement2(displacement: object) -> tuple[float, float]:
    """A finite planar displacement as two floats (metres)."""
    try:
        if type(displacement) is np.ndarray and displacement.shape == (2,):
            dx, dy = displacement.tolist()      # the common case, without two index calls
        else:
            if np.shape(displacement) != (2,):
                raise IndexError
            dx, dy = float(displacement[0]), float(displacement[1])  # type: ignore[index]
    except (TypeError, IndexError, ValueError):
        msg = f'displacement: expected finite values of shape (2,), got {np.shape(displacement)}'
        raise ValidationError(msg) from None
    if not (math.isfinite(dx) and math.isfinite(dy)):
        msg = f'displacement: expected finite values, got ({dx}, {dy})'
        raise ValidationError(msg)
    return float(dx), float(dy)


def depth_and_variance(depth: object, variance: object | None,
                       default_variance: float) -> tuple[float, float]:
    """A finite depth (m) and a finite positive σv² (m², ``default_variance`` when None) as floats.

    The scalar checks of the unbatched filters' hot paths (no array round trips).
    """
    try:
        y = float(depth)  # type: ignore[arg-type]
        r = default_variance if variance is None else float(variance)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        msg = f'depth: expected finite values of shape (), got {np.shape(depth)}'
        raise ValidationError(msg) from None
    if not math.isfinite(y):
        msg = f'depth: expected a finite value, got {y}'
        raise ValidationError(msg)
    if not (r > 0.0 and math.isfinite(r)):
        msg = f'variance: measurement variance must be finite and positive, got {r}'
        raise ValidationError(msg)
    return y, r


def step_length(dt: object) -> float:
    """A finite non-negative step length in seconds."""
    try:
        value = float(dt)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        value = math.nan
    if not (value >= 0.0 and math.isfinite(value)):
        msg = f'dt: expected a finite non-negative step length in seconds, got {dt}'
        raise ValidationError(msg)
    return value


class MomentCheckpoint:
    """``checkpoint``/``restore`` for filters whose whole state is a :class:`FilterState`.

    The pipeline's numerical guard (:mod:`wiener_mapping.stream.mapper`) takes a checkpoint before a
    measurement update and restores it if the update produced an unusable estimate; particle
    filters keep more than the moments and provide their own pair of methods.
    """

    state: FilterState

    def checkpoint(self) -> FilterState:
        """A copy of the full state (the same object :attr:`state` returns)."""
        return self.state

    def restore(self, checkpoint: FilterState) -> None:
        """Return to a state taken with :meth:`checkpoint`."""
        self.state = checkpoint


class PointFilter(MomentCheckpoint):
    """The parallel point filter (thesis Algorithm 6) with ``A = I`` and caller-supplied displacements.

    Args:
        basis: Seabed basis with K terms.
        theta_mean: ``(K,)`` or ``(..., K)`` prior mean of θ.
        theta_cov: ``K×K`` (or batched) prior covariance of θ.
        x0_mean: ``(2,)`` or ``(..., 2)`` prior mean of the position at the first measurement.
        x0_cov: ``2×2`` prior covariance of that position (scalar or diagonal accepted).
        process_noise: density ``Q`` in m²/s; a step of ``dt`` seconds adds ``Q·dt`` (scalar,
            diagonal or 2×2).
        measurement_variance: default σv² in m² (an update may pass its own).
        batch_shape: leading batch shape; the priors are broadcast to it.
        gate: optional innovation gate in standard deviations; an update with ``|e|/√s > gate`` is
            rejected (``accepted = False``) and leaves the estimate unchanged. ``None`` (the thesis
            filter) accepts everything.
    """

    def __init__(self, basis: FourierBasis, theta_mean: object, theta_cov: object,
                 x0_mean: object, x0_cov: object, process_noise: object,
                 measurement_variance: float, *, batch_shape: tuple[int, ...] = (),
                 gate: float | None = None) -> None:
        self.basis = basis
        k = basis.size
        self._k = k
        self._f1 = np.ascontiguousarray(basis.frequencies[1:])
        self._f1t = np.ascontiguousarray(self._f1.T)
        self._n = k - 1
        self._kernel = pair_kernel(self._f1)
        self._init_single_constants()
        self.batch_shape = tuple(int(b) for b in batch_shape)
        bs = self.batch_shape
        th = as_float_array(theta_mean, 'theta_mean', ndim=None)
        sig = as_float_array(theta_cov, 'theta_cov', ndim=None)
        if th.shape[-1:] != (k,):
            msg = f'theta_mean: expected shape (..., {k}), got {th.shape}'
            raise ValidationError(msg)
        sig = as_covariance(sig, 'theta_cov', k, allow_scalar=False, batch=True)
        self.process_noise = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
        self._q3 = (float(self.process_noise[0, 0]), float(self.process_noise[0, 1]),
                    float(self.process_noise[1, 1]))
        self.measurement_variance = as_positive(measurement_variance, 'measurement_variance')
        mx = as_float_array(x0_mean, 'x0_mean', ndim=None)
        if mx.shape[-1:] != (2,):
            msg = f'x0_mean: expected shape (..., 2), got {mx.shape}'
            raise ValidationError(msg)
        px = as_covariance(x0_cov, 'x0_cov', 2, batch=True, allow_singular=True)
        if gate is not None:
            gate = as_positive(gate, 'gate')
        self.gate = gate
        self._size = int(np.prod(bs)) if bs else 0
        try:
            self._theta = self._from_api(np.broadcast_to(th, (*bs, k)), 1)
            self._sig = self._from_api(np.broadcast_to(sig, (*bs, k, k)), 2)
            self._m = self._from_api(np.broadcast_to(mx, (*bs, 2)), 1)
            self._p = self._from_api(np.broadcast_to(px, (*bs, 2, 2)), 2)
        except ValueError:
            msg = f'batch_shape: priors cannot be broadcast to batch shape {bs}'
            raise ValidationError(msg) from None
        self.steps = 0
        self.time = 0.0
        self._workspace: tuple[np.ndarray, ...] | None = None
        self._bind_single_views()

    # ----------------------------------------------------------------------------------- state
    # Batched filters store every array batch-last, (*core, B), so that each numpy operation runs
    # over long contiguous rows of B runs; the API shows the usual (*batch, *core) layout.
    def _from_api(self, arr: np.ndarray, core: int) -> np.ndarray:
        if not self.batch_shape:
            return np.array(arr, dtype=float)
        moved = np.moveaxis(np.asarray(arr, dtype=float), tuple(range(len(self.batch_shape))),
                            tuple(range(-len(self.batch_shape), 0)))
        return np.array(moved.reshape(*moved.shape[:core], self._size), order="C")  # always writable

    def _to_api(self, arr: np.ndarray, core: int) -> np.ndarray:
        if not self.batch_shape:
            return arr
        shaped = arr.reshape(*arr.shape[:core], *self.batch_shape)
        return np.moveaxis(shaped, tuple(range(core)), tuple(range(-core, 0)))

    @property
    def state(self) -> FilterState:
        """A copy of the current state."""
        return FilterState(self.theta.copy(), self.theta_cov.copy(), self.position.copy(),
                           self.position_cov.copy(), self.steps, self.time)

    @state.setter
    def state(self, value: FilterState) -> None:
        bs, k = self.batch_shape, self._k
        for name, arr, core in (('theta', value.theta, (k,)), ('theta_cov', value.theta_cov, (k, k)),
                                ('position', value.position, (2,)),
                                ('position_cov', value.position_cov, (2, 2))):
            if np.shape(arr) != (*bs, *core):
                msg = f'state: {name} has shape {np.shape(arr)}, this filter needs {(*bs, *core)}'
                raise ValidationError(msg)
        self._theta = self._from_api(value.theta, 1)
        self._sig = self._from_api(value.theta_cov, 2)
        self._m = self._from_api(value.position, 1)
        self._p = self._from_api(value.position_cov, 2)
        self._bind_single_views()
        self.steps = int(value.steps)
        self.time = float(value.time)

    @property
    def theta(self) -> np.ndarray:
        """``(..., K)`` current θ̂ (a view; do not modify)."""
        return self._to_api(self._theta, 1)

    @property
    def theta_cov(self) -> np.ndarray:
        """``(..., K, K)`` current Σθ (a view; do not modify)."""
        return self._to_api(self._sig, 2)

    @property
    def position(self) -> np.ndarray:
        """``(..., 2)`` current position estimate (a view when batched; do not modify)."""
        if not self.batch_shape:
            return np.array(self._s5[:2])
        return self._to_api(self._m, 1)

    @property
    def position_cov(self) -> np.ndarray:
        """``(..., 2, 2)`` current position covariance (a view when batched; do not modify)."""
        if not self.batch_shape:
            pxx, pxy, pyy = self._s5[2:]
            return np.array(((pxx, pxy), (pxy, pyy)))
        return self._to_api(self._p, 2)

    # ------------------------------------------------------------------------------- recursion
    def inflate_position(self, variance: float) -> None:
        """Adds ``variance·I`` (m²) to the position covariance, e.g. over a velocity gap."""
        v = as_positive(variance, 'variance', allow_zero=True)
        if not self.batch_shape:
            self._s5[2] += v
            self._s5[4] += v
        else:
            self._p[0, 0] += v
            self._p[1, 1] += v

    def predict(self, displacement: object, dt: float) -> None:
        """Time update: ``m += displacement``, ``P += Q·dt`` (``A = I``).

        Args:
            displacement: ``(2,)`` or ``(..., 2)`` metres travelled since the last update.
            dt: step length in seconds (≥ 0).
        """
        if not self.batch_shape:
            dx, dy = displacement2(displacement)
            dt = step_length(dt)
            s5 = self._s5
            s5[0] += dx
            s5[1] += dy
            if dt > 0.0:
                qxx, qxy, qyy = self._q3
                s5[2] += qxx * dt
                s5[3] += qxy * dt
                s5[4] += qyy * dt
            self.time += dt
            return
        d = np.asarray(displacement, dtype=float)
        if d.shape[-1:] != (2,) or not np.all(np.isfinite(d)):
            msg = f'displacement: expected finite values of shape (..., 2), got {d.shape}'
            raise ValidationError(msg)
        dt = step_length(dt)
        d = np.broadcast_to(d, (*self.batch_shape, 2)).reshape(self._size, 2).T
        self._m += d
        if dt > 0.0:
            self._p += (self.process_noise * dt)[:, :, None]
        self.time += dt

    def update(self, depth: object, variance: object | None = None) -> UpdateInfo:
        """Measurement update with depth ``y`` (metres) and noise variance σv² (default: the filter's).

        Returns the innovation and its variance; with a gate, gated-out runs keep their estimate.
        """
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
        y = np.broadcast_to(y, self.batch_shape).reshape(self._size)
        if np.ndim(r):
            r = np.broadcast_to(r, self.batch_shape).reshape(self._size)
        info = self._update_batch(y, r)
        return UpdateInfo(*(np.reshape(x, self.batch_shape) for x in info))


    def step(self, displacement: object, dt: float, depth: object,
             variance: object | None = None) -> UpdateInfo:
        """One (displacement, depth) pair: :meth:`predict` then :meth:`update`."""
        if self.batch_shape:
            self.predict(displacement, dt)
            return self.update(depth, variance)
        # Unbatched hot path: the same checks, then the fused time and measurement update.
        dx, dy = displacement2(displacement)
        dt = step_length(dt)
        y, r = depth_and_variance(depth, variance, self.measurement_variance)
        self.time += dt
        return self._update_single(y, r, dx, dy, dt)

    def run(self, displacements: np.ndarray, dts: np.ndarray, depths: np.ndarray,
            variances: np.ndarray | None = None) -> np.ndarray:
        """Filter a whole record (``(T+1, ..., 2)``, ``(T+1,)``, ``(T+1, ...)``); returns θ̂ after each step."""
        n = depths.shape[0]
        out = np.empty((n, *self.batch_shape, self._k))
        for t in range(n):
            self.step(displacements[t], dts[t], depths[t],
                      None if variances is None else variances[t])
            out[t] = self.theta
        return out

    # --------------------------------------------------------------------------- the maths
    def _init_single_constants(self) -> None:
        # The unbatched path is a hot loop (one call per sonar ping), so its constants are laid
        # out to need few numpy calls: [u; w] = e ∘ cos([a; a - π/2]) in one go, and the 2×2
        # covariance enters as p = (p_xx, p_xy, p_yy).
        f1, n = self._f1, self._n
        fx, fy = f1[:, 0], f1[:, 1]
        # z = (m_x, m_y, p_xx, p_xy, p_yy) maps linearly onto [a; a; -½g; -½g; G] (g_n = f_nᵀPf_n)
        lin = np.zeros((6, 4 * n + n * n))
        lin[0:2, 0:n] = f1.T
        lin[0:2, n:2 * n] = f1.T
        d3 = np.stack([fx * fx, 2.0 * fx * fy, fy * fy])
        lin[2:5, 2 * n:3 * n] = -0.5 * d3
        lin[2:5, 3 * n:4 * n] = -0.5 * d3
        lin[2:5, 4 * n:] = np.stack([np.outer(fx, fx).ravel(),
                                     (np.outer(fx, fy) + np.outer(fy, fx)).ravel(),
                                     np.outer(fy, fy).ravel()])
        lin[5, n:2 * n] = -0.5 * np.pi                 # a constant 1 in z: cos(a - π/2) = sin a
        self._lin = lin
        # G_mn ≤ |f|²_max tr P: below this trace the direct cosh/sinh form cannot overflow
        self._direct_trace_max = DIRECT_FORM_MAX / float(np.max(np.sum(f1 * f1, axis=1)))
        # persistent work buffers and views: each saved slice is a saved numpy call per step
        self._zbuf = np.empty(lin.shape[1])
        self._z_cos = self._zbuf[:2 * n]
        self._z_exp = self._zbuf[2 * n:4 * n]
        self._G = self._zbuf[4 * n:].reshape(n, n)
        self._uw = np.empty(2 * n)
        self._u, self._w = self._uw[:n], self._uw[n:]
        uw2 = self._uw.reshape(2, n)
        self._uw_col, self._uw_row = uw2[:, :, None], uw2[:, None, :]
        self._ebuf = np.empty(2 * n)
        self._cs = np.empty((2, n, n))
        self._ch, self._sh = self._cs[0], self._cs[1]
        self._outer = np.empty((2, n, n))
        self._hfull = np.zeros((self._k, self._k))   # Σφ/4 with its zero row and column 0
        self._h = self._hfull[1:, 1:]
        self._mu = np.ones(self._k)
        self._mu1 = self._mu[1:]
        self._v = np.empty(self._k)
        self._vs = np.empty(self._k)
        self._vs_col = self._vs[:, None]
        self._vv = np.empty((self._k, self._k))

    def _bind_single_views(self) -> None:
        # Views into the current θ and Σθ arrays (rebound whenever the state is replaced) and
        # the unbatched position state as Python floats (m_x, m_y, p_xx, p_xy, p_yy).
        if self.batch_shape:
            return
        self._th1 = self._theta[1:]
        (pxx, pxy), (_, pyy) = self._p.tolist()
        self._s5 = [*self._m.tolist(), pxx, pxy, pyy]

    def _update_single(self, y: float, r: float, dx: float = 0.0, dy: float = 0.0,
                       dt: float = 0.0) -> UpdateInfo:
        # Optionally fused with the time update (m += d, P += Q·dt) on Python floats. Every
        # array below is a persistent buffer or view: the step is dominated by per-call numpy
        # overhead, so fewer calls is what makes it fast.
        theta, sig, th1, s5 = self._theta, self._sig, self._th1, self._s5
        mx, my, pxx, pxy, pyy = s5
        mx += dx
        my += dy
        if dt > 0.0:
            qxx, qxy, qyy = self._q3
            pxx += qxx * dt
            pxy += qxy * dt
            pyy += qyy * dt
        np.dot(np.array((mx, my, pxx, pxy, pyy, 1.0)), self._lin, out=self._zbuf)
        uw = self._uw
        np.cos(self._z_cos, out=uw)
        uw *= np.exp(self._z_exp, out=self._ebuf)          # [u; w] = e ∘ [cos a; sin a]
        cs, h, G = self._cs, self._h, self._G
        if pxx + pyy < self._direct_trace_max:
            np.cosh(G, out=self._ch)
            self._ch -= 1.0
            np.sinh(G, out=self._sh)
            # tr(Σφ (Σθ + θθᵀ)) = 4 Σ_mn (Σθ + θθᵀ)_mn (u_m u_n (cosh G - 1) + w_m w_n sinh G)
            cs *= np.multiply(self._uw_col, self._uw_row, out=self._outer)
            np.add(self._ch, self._sh, out=h)
        else:
            # a position covariance of hundreds of m² (no fix yet): cosh G would overflow
            h[...] = relief_moments(self._z_cos[:self._n], G)[2]
        hf = self._hfull
        tr = 4.0 * (float(np.vdot(sig, hf)) + float(theta.dot(hf.dot(theta))))
        mu = self._mu
        np.multiply(self._u, 2.0, out=self._mu1)
        v = np.dot(sig, mu, out=self._v)
        s = float(mu.dot(v)) + tr + r
        e = y - float(mu.dot(theta))
        self.steps += 1
        if self.gate is not None and abs(e) > self.gate * math.sqrt(s):
            s5[:] = (mx, my, pxx, pxy, pyy)          # keep the time update, skip the measurement
            return UpdateInfo(e, s, False)
        cx, cy = (th1 * self._w).dot(self._f1).tolist()   # Cᵀθ̂ / (-2), pre-update θ̂
        cx *= -2.0
        cy *= -2.0
        pcx = pxx * cx + pxy * cy
        pcy = pxy * cx + pyy * cy
        gain = e / s
        inv_s = 1.0 / s
        theta += v * gain
        # (v/√s)(v/√s)ᵀ is exactly symmetric in floating point, so Σθ stays symmetric
        vs = np.multiply(v, math.sqrt(inv_s), out=self._vs)
        sig -= np.multiply(self._vs_col, vs, out=self._vv)
        s5[:] = (mx + pcx * gain, my + pcy * gain, pxx - pcx * pcx * inv_s,
                 pxy - pcx * pcy * inv_s, pyy - pcy * pcy * inv_s)
        return UpdateInfo(e, s, True)

    def _update_batch(self, y: np.ndarray, r: np.ndarray | float) -> UpdateInfo:
        # Same maths as _update_single on batch-last arrays: theta (K, B), sig (K, K, B),
        # m (2, B), p (2, 2, B). The (N, N, B) temporaries live in a reused workspace because
        # allocating them afresh each step costs more than the arithmetic.
        theta, sig, m, p, n, b = self._theta, self._sig, self._m, self._p, self._n, self._size
        ws = self._workspace
        if ws is None:
            ws = self._workspace = tuple(np.empty((n, n, b)) for _ in range(3)) + (
                np.empty((self._k, self._k, b)), np.ones((self._k, b)))
        ch, sh, tmp, vv, mu = ws
        np.matmul(self._kernel.T, p.reshape(4, b), out=tmp.reshape(n * n, b))
        G = tmp
        e = np.exp(-0.5 * G.reshape(n * n, b)[::n + 1])          # diagonal f_nᵀPf_n
        a = self._f1 @ m
        u = e * np.cos(a)
        w = e * np.sin(a)
        np.cosh(G, out=ch)
        ch -= 1.0
        np.sinh(G, out=sh)
        # H = Σφ[1:, 1:] / 4 = uuᵀ∘(cosh G - 1) + wwᵀ∘sinh G
        ch *= np.multiply(u[:, None, :], u[None, :, :], out=tmp)
        sh *= np.multiply(w[:, None, :], w[None, :, :], out=tmp)
        h = ch
        h += sh
        th1 = theta[1:]
        # tr(Σφ (Σθ + θθᵀ)) = 4 [Σ Σθ∘H + θᵀHθ]
        tr = np.multiply(sig[1:, 1:], h, out=tmp).reshape(n * n, b).sum(axis=0)
        tr += (np.multiply(h, th1[None, :, :], out=tmp).sum(axis=1) * th1).sum(axis=0)
        tr *= 4.0
        np.multiply(u, 2.0, out=mu[1:])
        v = np.multiply(sig, mu[None, :, :], out=vv).sum(axis=1)
        s = (mu * v).sum(axis=0) + tr + r
        e = y - (mu * theta).sum(axis=0)
        if self.gate is not None:
            ok = np.abs(e) <= self.gate * np.sqrt(s)
            g = np.where(ok, 1.0 / s, 0.0)
        else:
            ok = np.ones(b, dtype=bool)
            g = 1.0 / s
        c = -2.0 * (self._f1t @ (th1 * w))                       # (2, B) = Cᵀθ̂
        pc = (p * c[None, :, :]).sum(axis=1)
        ge = g * e
        theta += v * ge
        vs = v * np.sqrt(g)         # (v√g)(v√g)ᵀ is exactly symmetric, so Σθ stays symmetric
        sig -= np.multiply(vs[:, None, :], vs[None, :, :], out=vv)
        m += pc * ge
        pcs = pc * np.sqrt(g)
        p -= pcs[:, None, :] * pcs[None, :, :]
        self.steps += 1
        return UpdateInfo(e, s, ok)

"""Online dual BPF-KF (thesis Section 6-2, docs/model.md §5): a bootstrap particle filter for the
position driven by the current θ̂, and a Kalman filter for θ.

Per depth ``y_t`` (σv²_t):

1. systematic resampling of the ``N_f`` particles (at every update but the first) and their
   propagation by the pending process noise ``N(0, Q·Δt)`` (the displacement was applied by
   :meth:`DualBpfKf.predict`); the first update draws the x₀ cloud ``N(μx0 + d, Σx0 + Q·Δt)``;
2. ``H_t`` = the mean of ``φ(x_t^i)`` (:mod:`wiener_mapping.models`) under the particle weights;
3. weights ``ν̄_t^i ∝ N(y_t; θ̂ᵀφ(x_t^i), σv²_t)`` with the current θ̂;
4. the Kalman update of the static parameter ``y_t = H_tᵀθ + v_t``::

       s = H_tᵀ Σθ H_t + σv²_t,   θ̂ += Σθ H_t (y_t − H_tᵀθ̂)/s,   Σθ −= (Σθ H_t)(Σθ H_t)ᵀ/s

With ``h_weights='predicted'`` (default) ``H_t`` uses the particle weights before ``y_t``
(equal after resampling): ``H_t ≈ E[φ(x_t) | y_0..y_{t-1}]``, the particle counterpart of the
point filter's ``μφ`` at the predicted state (docs/model.md §3). ``'filtered'`` uses the weights
after ``y_t``, ``H_t ≈ E[φ(x_t) | y_0..y_t]``; those weights were chosen to fit ``y_t`` under the
current, wrong θ̂, which shrinks the innovation and stalls learning (docs/baselines.md). The
downdate is exactly symmetric and stays positive definite because ``s > H_tᵀΣθH_t``. Cost
``O(N_f·K + K²)`` per update. Thesis setting: ``N_f = 6000``.

The state keeps every run's random stream (:mod:`wiener_mapping.filters.streams`): a run draws,
in this order, the x₀ normals ``(N_f, 2)`` at its first update, then at every later update one
uniform (resampling) and ``(N_f, 2)`` normals (propagation).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.points import SequentialPoints
from wiener_mapping.filters.base import FilterPrior, Gaussian, UpdateInfo, check_prior, readonly
from wiener_mapping.filters.inputs import (check_depth, check_displacement, check_extra_variance,
                                           check_step, check_variance, column)
from wiener_mapping.filters.rbpf import POSITION_COV_FLOOR
from wiener_mapping.filters.streams import generators, initial_streams, snapshot
from wiener_mapping.models.base import MapModel, check_model
from wiener_mapping.smc.particle_filter import psd_sqrt, scale_noise
from wiener_mapping.smc.resampling import normalize_log_weights, systematic_indices
from wiener_mapping.validation import as_count, as_covariance, as_positive

#: Values of the ``h_weights`` option (module docstring).
H_WEIGHTS = ('predicted', 'filtered')


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``Σ_k a_k b_k`` over the last axis with the same 1-D kernel for every run, so a run's
    result does not depend on the batch it is in (a 2-D einsum sums in another order)."""
    if a.ndim == 1:
        return np.einsum('k,k->', a, b)
    a2, b2 = a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1])
    return np.array([np.einsum('k,k->', x, z) for x, z in zip(a2, b2)]).reshape(a.shape[:-1])


@dataclass(frozen=True, eq=False, slots=True)
class DualBpfKfState:
    """State of a :class:`DualBpfKf` (read-only arrays; ``...`` = batch axes).

    Attributes:
        particles: ``(..., N, 2)`` particle positions (m); before the first update every
            particle sits at the prior mean (plus the displacements so far).
        weights: ``(..., N)`` normalized weights after the last update (uniform before).
        prior_cov: ``(..., 2, 2)`` the x₀ covariance (m²), drawn at the first update (zero after).
        pending_dt: ``(...)`` seconds of process noise ``Q·dt`` not drawn yet.
        pending_extra: ``(...)`` extra isotropic variance (m²) not drawn yet.
        theta: ``(..., K)`` θ̂ (m).
        theta_cov: ``(..., K, K)`` Σθ (m²).
        rng: ``(...)`` object array: each run's bit-generator state.
        started: whether the x₀ cloud has been drawn (the first update happened).
    """

    particles: np.ndarray
    weights: np.ndarray
    prior_cov: np.ndarray
    pending_dt: np.ndarray
    pending_extra: np.ndarray
    theta: np.ndarray
    theta_cov: np.ndarray
    rng: np.ndarray
    started: bool

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch axes (``()`` for one run)."""
        return self.theta.shape[:-1]


class DualBpfKf(SequentialPoints):
    """The dual BPF-KF baseline (module docstring).

    Args:
        model: the map model (K features).
        process_noise: density ``Q`` in m²/s (PSD).
        measurement_variance: default σv² in m².
        particles: ``N_f ≥ 1`` particles per run.
        h_weights: ``'predicted'`` (before ``y_t``) or ``'filtered'`` (after) weights for ``H_t``.
        seed: non-negative integer seed of the random streams when :meth:`initial` gets no
            ``rng``.
    """

    name: ClassVar[str] = 'dual_bpf_kf'
    stochastic: ClassVar[bool] = True

    def __init__(self, model: MapModel, process_noise: object, measurement_variance: float, *,
                 particles: int = 1000,
                 h_weights: Literal['predicted', 'filtered'] = 'predicted',
                 seed: int = 0) -> None:
        self.model = check_model(model)
        self.process_noise = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
        readonly(self.process_noise)
        self._q_sqrt = psd_sqrt(self.process_noise)
        self.measurement_variance = as_positive(measurement_variance, 'measurement_variance')
        self.particles = as_count(particles, 'particles')
        if h_weights not in H_WEIGHTS:
            msg = f"h_weights: expected 'predicted' or 'filtered', got {h_weights!r}"
            raise ValidationError(msg)
        self.h_weights = h_weights
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            msg = f'seed: expected a non-negative integer, got {seed!r}'
            raise ValidationError(msg)
        self.seed = int(seed)

    def initial(self, prior: FilterPrior, batch_shape: tuple[int, ...] = (), *,
                rng: object = None) -> DualBpfKfState:
        """The priors, broadcast to ``batch_shape``; the x₀ cloud is drawn at the first update.

        ``rng`` selects the random streams (:func:`~wiener_mapping.filters.streams.initial_streams`).
        """
        th, sig, mx, px = check_prior(prior, self.model.size, batch_shape)
        bs = th.shape[:-1]
        n = self.particles
        x = np.broadcast_to(mx[..., None, :], (*bs, n, 2)).copy()
        w = np.full((*bs, n), 1.0 / n)
        zero = np.zeros(bs)
        readonly(x, w, px, zero, th, sig)
        streams = initial_streams(rng, bs, self.seed)
        streams.flags.writeable = False
        return DualBpfKfState(x, w, px, zero, zero, th, sig, streams, False)

    def predict(self, state: DualBpfKfState, displacement: object, dt: object,
                extra_variance: object = 0.0) -> DualBpfKfState:
        """Time update: the particles move by ``displacement`` (m); ``Q·dt`` and
        ``extra_variance·I`` (m²) are drawn at the next update."""
        bs = state.batch_shape
        d = check_displacement(displacement, bs)
        dt = check_step(dt, bs)
        extra = check_extra_variance(extra_variance, bs)
        x = state.particles + d[..., None, :]
        pdt = np.asarray(state.pending_dt + dt)
        pex = np.asarray(state.pending_extra + extra)
        readonly(x, pdt, pex)
        return DualBpfKfState(x, state.weights, state.prior_cov, pdt, pex, state.theta,
                              state.theta_cov, state.rng, state.started)

    def update(self, state: DualBpfKfState, depth: object,
               variance: object | None = None) -> tuple[DualBpfKfState, UpdateInfo]:
        """Resample and propagate the particles, weight them by the depth y (m, σv² in m²) and
        apply the Kalman update of θ; returns the new state and the Kalman innovation
        ``e = y − H_tᵀθ̂`` with its variance ``s`` (every update is accepted)."""
        bs = state.batch_shape
        y = check_depth(depth, bs)
        r = check_variance(variance, self.measurement_variance, bs)
        n = self.particles
        gens = generators(state.rng)
        x = state.particles
        if state.started:
            # systematic resampling of every run (one uniform each), then the process noise
            u = np.array([g.random() for g in gens])
            idx = systematic_indices(state.weights.reshape(-1, n), u)
            x = x.reshape(-1, n, 2)[np.arange(idx.shape[0])[:, None], idx].reshape(x.shape)
            z = self._normals(gens, bs)
            if not np.any(state.pending_extra):
                zt = scale_noise(z, self._q_sqrt)
                zt *= np.sqrt(state.pending_dt)[..., None, None]
            else:
                zt = np.einsum('...nj,...ij->...ni', z, self._factor(
                    self.process_noise * column(column(state.pending_dt)) + column(column(
                        state.pending_extra)) * np.eye(2)))
            x += zt
        else:
            # the x₀ cloud: N(μx0 + d, Σx0 + Q·Δt + extra·I)
            z = self._normals(gens, bs)
            cov = (state.prior_cov + self.process_noise * column(column(state.pending_dt))
                   + column(column(state.pending_extra)) * np.eye(2))
            x = x + np.einsum('...nj,...ij->...ni', z, self._factor(cov))
        phi = self.model.features(x, check=False)                       # (..., N, K)
        theta, sig = state.theta, state.theta_cov
        pred = np.matmul(phi, theta[..., :, None])[..., 0]              # θ̂ᵀφ(x_t^i)
        yc, rc = column(y), column(r)
        res = yc - pred
        lw = res * res
        lw *= -0.5 / rc
        _, w = normalize_log_weights(lw)
        if self.h_weights == 'filtered':
            hvec = np.matmul(w[..., None, :], phi)[..., 0, :]
        else:
            hvec = phi.mean(axis=-2)                                    # equal weights after resampling
        v = np.matmul(sig, hvec[..., :, None])[..., 0]                  # Σθ H
        s = _dot(hvec, v) + r
        e = y - _dot(hvec, theta)
        theta2 = theta + v * column(e / s)
        vs = v / column(np.sqrt(s))
        sig2 = sig - vs[..., :, None] * vs[..., None, :]                # exactly symmetric
        zero = np.zeros(bs)
        readonly(x, w, theta2, sig2, zero)
        cov0 = state.prior_cov if state.started else np.zeros(state.prior_cov.shape)
        readonly(cov0)
        new = DualBpfKfState(x, w, cov0, zero, zero, theta2, sig2, snapshot(gens, bs), True)
        return new, UpdateInfo(e, s, np.ones(bs, dtype=bool))

    def summary(self, state: DualBpfKfState) -> Gaussian:
        """θ̂ and Σθ of the Kalman filter; the weighted mean and covariance of the particles plus
        the noise not drawn yet (the x₀ covariance before the first update) and
        :data:`~wiener_mapping.filters.rbpf.POSITION_COV_FLOOR`·I (a collapsed cloud still
        reports a positive-definite covariance); zero cross-covariance."""
        w, x = state.weights, state.particles
        wr = w[..., None, :]
        xbar = (wr @ x)[..., 0, :]
        dx = x - xbar[..., None, :]
        p = (np.swapaxes(dx, -1, -2) * wr) @ dx
        p = 0.5 * (p + np.swapaxes(p, -1, -2))
        p = (p + state.prior_cov + self.process_noise * column(column(state.pending_dt))
             + column(column(state.pending_extra) + POSITION_COV_FLOOR) * np.eye(2))
        cross = np.zeros((*state.batch_shape, 2, self.model.size))
        readonly(xbar, p, cross)
        return Gaussian(xbar, p, state.theta, state.theta_cov, cross)

    def _normals(self, gens: list[np.random.Generator], bs: tuple[int, ...]) -> np.ndarray:
        """``(..., N, 2)`` standard normals, one draw per run from its own stream."""
        n = self.particles
        if not bs:
            return gens[0].standard_normal((n, 2))
        return np.stack([g.standard_normal((n, 2)) for g in gens]).reshape(*bs, n, 2)

    @staticmethod
    def _factor(cov: np.ndarray) -> np.ndarray:
        """``L`` with ``LLᵀ = cov`` per run (:func:`~wiener_mapping.smc.particle_filter.psd_sqrt`)."""
        flat = cov.reshape(-1, 2, 2)
        return np.stack([psd_sqrt(c) for c in flat]).reshape(cov.shape)

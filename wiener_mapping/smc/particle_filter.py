"""Particle filtering and smoothing for the Wiener seabed model at fixed θ (docs/model.md §5, thesis
Algorithms 7, 8 and Appendix A-3).

Model (docs/model.md §1, ``A = I``, record convention of :mod:`wiener_mapping.record`)::

    x_{-1} ~ N(μx0, Σx0),   x_t = x_{t-1} + d_t + w_t,   w_t ~ N(0, Q·dt_t)
    y_t = θᵀφ(x_t) + v_t,   v_t ~ N(0, σv²_t)

so ``x_0 ~ N(μx0 + d_0, Σx0 + Q·dt_0)``; with the usual ``d_0 = 0, dt_0 = 0`` the x₀ prior applies
to the first depth ``y_0``.

* :func:`bootstrap_particle_filter` — BPF, thesis Algorithm 7 (systematic resampling, every step
  by default or when the effective sample size drops below a threshold).
* :func:`ffbsi` — forward-filtering backward-simulation of whole trajectories (the FFBS smoother of
  Appendix A-3 in its backward-simulation form), ``O(N_s·N_f)`` per step.
* :func:`conditional_pf_ancestor_sampling` — the conditional particle filter of Algorithm 8 with
  ancestor sampling (Lindsten, Jordan & Schön 2014), the state kernel of PGAS
  (:mod:`wiener_mapping.smc.pgas`).

Every random function takes a :class:`numpy.random.Generator`. Weights stay in the log domain
(:mod:`wiener_mapping.smc.resampling`), so they never underflow even when θ is far from the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.linalg import solve_triangular

from wiener_mapping.errors import EstimatorError, ValidationError
from wiener_mapping.models.base import MapModel, check_model
from wiener_mapping.record import Record
from wiener_mapping.smc.resampling import (categorical_rows, effective_sample_size, inverse_cdf,
                                           logsumexp, multinomial, systematic_resample)
from wiener_mapping.validation import as_count, as_covariance, as_float_array, as_fraction

#: ``measurement_fn(x)`` maps particles ``(..., 2)`` to predicted depths ``(...)`` (metres). The
#: default is ``θᵀφ(x)``; a custom function (e.g. a linear ``Hx``) lets the SMC machinery be
#: checked against the Kalman filter.
MeasurementFn = Callable[[np.ndarray], np.ndarray]

#: Largest ``(N_s × N_f)`` block of backward weights formed at once by :func:`ffbsi` (16 MB).
_FFBSI_BLOCK = 1 << 21

_LOG_2PI = math.log(2.0 * math.pi)


def check_record(record: object, name: str = 'record') -> Record:
    """``record`` if it is a :class:`~wiener_mapping.record.Record`, else a named ValidationError."""
    if not isinstance(record, Record):
        msg = f'{name}: expected a Record, got {type(record).__name__}'
        raise ValidationError(msg)
    return record


def check_rng(rng: object, name: str = 'rng') -> np.random.Generator:
    """``rng`` if it is a :class:`numpy.random.Generator`, else a named ValidationError."""
    if not isinstance(rng, np.random.Generator):
        msg = f'{name}: expected a numpy.random.Generator, got {type(rng).__name__}'
        raise ValidationError(msg)
    return rng


def psd_sqrt(c: np.ndarray) -> np.ndarray:
    """A factor ``L`` with ``L Lᵀ = c`` for a symmetric PSD ``c`` (Cholesky when it exists)."""
    try:
        return np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        lam, vec = np.linalg.eigh(c)
        return vec * np.sqrt(np.clip(lam, 0.0, None))


def scale_noise(z: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """``z @ factorᵀ`` for ``(..., 2)`` normals and a 2×2 factor, in place and without a batched
    matmul (slow for many tiny matrices); the common diagonal factor costs one multiply."""
    if factor[0, 1] == 0.0:
        z1 = z[..., 0] * factor[1, 0] if factor[1, 0] != 0.0 else None
        z *= np.diagonal(factor)
        if z1 is not None:
            z[..., 1] += z1
        return z
    return z @ factor.T


def _chol_or_none(c: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor of a 2×2 step covariance, or None when it is (numerically) singular.

    A singular step covariance makes the transition density a point mass; the smoothers then follow
    the forward filter's ancestry instead of evaluating a density (see :func:`ffbsi`).
    """
    scale = float(np.max(np.abs(c)))
    if scale == 0.0:
        return None
    if float(np.linalg.det(c)) <= 1e-14 * scale * scale:
        return None
    return np.linalg.cholesky(c)


@dataclass(frozen=True)
class StateSpace:
    """Validated state-space model pieces shared by the SMC routines."""

    disp: np.ndarray        # (T+1, 2)
    dts: np.ndarray         # (T+1,)
    depths: np.ndarray      # (T+1,)
    variances: np.ndarray   # (T+1,)
    q: np.ndarray           # (2, 2) process-noise density
    q_sqrt: np.ndarray      # (2, 2) L with L Lᵀ = Q
    init_mean: np.ndarray   # (2,) mean of x_0
    init_sqrt: np.ndarray   # (2, 2) factor of Cov(x_0)
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def length(self) -> int:
        return int(self.depths.shape[0])

    def sample_initial(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.init_mean + scale_noise(rng.standard_normal((n, 2)), self.init_sqrt)

    def propagate(self, x: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:
        """``x + d_t + w_t`` with ``w_t ~ N(0, Q·dt_t)``, for particles ``(n, 2)``."""
        out = x + self.disp[t]
        dt = self.dts[t]
        if dt > 0.0:
            out += scale_noise(rng.standard_normal(x.shape), self.q_sqrt * math.sqrt(dt))
        return out

    def step_whitener(self, t: int) -> tuple[np.ndarray, float] | None:
        """``(L⁻¹, log det(Q·dt_t))`` for the step covariance of ``w_t``, None if it is singular.

        ``L⁻¹`` comes from a triangular solve of the Cholesky factor and is cached per step
        length (records usually have one), so whitening N particles is one small matrix product.
        """
        dt = float(self.dts[t])
        if dt not in self.cache:
            chol = _chol_or_none(self.q * dt)
            if chol is None:
                self.cache[dt] = None
            else:
                inv = solve_triangular(chol, np.eye(2), lower=True, check_finite=False)
                self.cache[dt] = (inv, 2.0 * float(np.log(chol[0, 0]) + np.log(chol[1, 1])))
        return self.cache[dt]

    def transition_logpdf(self, x_next: np.ndarray, x_prev: np.ndarray, t: int,
                          whitener: tuple[np.ndarray, float]) -> np.ndarray:
        """``log N(x_next; x_prev + d_t, Q·dt_t)`` broadcasting ``(..., 2)`` arrays."""
        inv, logdet = whitener
        z = (x_next - x_prev - self.disp[t]) @ inv.T
        return -0.5 * (np.einsum('...j,...j->...', z, z) + logdet) - _LOG_2PI


def state_space(record: object, x0_mean: object, x0_cov: object,
                process_noise: object) -> StateSpace:
    """The validated :class:`StateSpace` of a record and the priors (x₀ ~ N(μx0 + d_0, Σx0 + Q·dt_0))."""
    rec = check_record(record)
    mx0 = as_float_array(x0_mean, 'x0_mean', shape=(2,))
    px0 = as_covariance(x0_cov, 'x0_cov', 2, allow_singular=True)
    q = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
    init_cov = px0 + q * rec.dts[0]
    return StateSpace(rec.displacements, rec.dts, rec.depths, rec.variances, q, psd_sqrt(q),
                      mx0 + rec.displacements[0], psd_sqrt(init_cov))


def measurement(model: MapModel | None, theta: object,
                measurement_fn: MeasurementFn | None) -> MeasurementFn:
    """``h(x)``: ``measurement_fn`` if given, else ``θᵀφ(x)`` with the model's features."""
    if measurement_fn is not None:
        if not callable(measurement_fn):
            msg = 'measurement_fn: expected a callable mapping (n, 2) particles to (n,) depths'
            raise ValidationError(msg)
        return measurement_fn
    model = check_model(model, 'basis')
    th = as_float_array(theta, 'theta', shape=(model.size,))
    return lambda x: model.features(x, check=False) @ th


def _predict(h: MeasurementFn, x: np.ndarray) -> np.ndarray:
    pred = np.asarray(h(x), dtype=float)
    if pred.shape != x.shape[:1]:
        msg = f'measurement_fn: must map ({x.shape[0]}, 2) particles to ({x.shape[0]},), got {pred.shape}'
        raise ValidationError(msg)
    return pred


def gauss_loglik(pred: np.ndarray, y: float, var: float) -> np.ndarray:
    """``log N(y; pred, var)`` per particle."""
    r = y - pred
    return -0.5 * (r * r / var + math.log(var) + _LOG_2PI)


@dataclass(frozen=True)
class ParticleFilterOutput:
    """Output of :func:`bootstrap_particle_filter` (thesis Algorithm 7).

    Attributes:
        particles: ``(T+1, N_f, 2)`` particles ``x_t^i`` after propagation to time t (metres).
        log_weights: ``(T+1, N_f)`` normalized log-weights ``log ν̄_t^i`` (filtering weights
            after ``y_t``).
        ancestors: ``(T+1, N_f)`` index into time ``t-1`` of each particle's parent
            (``ancestors[0] = arange(N_f)``; the identity at steps without resampling).
        log_likelihood: estimate of ``log p(y_0..y_T | θ)`` (unbiased in ``p``).
        ess: ``(T+1,)`` effective sample size ``1/Σ(ν̄_t^i)²`` after each weighting.
        resampled: ``(T+1,)`` whether step t resampled before propagating (``resampled[0]`` False).
    """

    particles: np.ndarray
    log_weights: np.ndarray
    ancestors: np.ndarray
    log_likelihood: float
    ess: np.ndarray = field(repr=False)
    resampled: np.ndarray = field(repr=False)

    @property
    def weights(self) -> np.ndarray:
        """``(T+1, N_f)`` normalized weights."""
        return np.exp(self.log_weights)

    def filtered_mean(self) -> np.ndarray:
        """``(T+1, 2)`` filtering means ``E[x_t | y_0..y_t]``."""
        return np.einsum('tn,tnj->tj', self.weights, self.particles)

    def filtered_cov(self) -> np.ndarray:
        """``(T+1, 2, 2)`` filtering covariances."""
        w = self.weights
        r = self.particles - self.filtered_mean()[:, None, :]
        return np.einsum('tn,tni,tnj->tij', w, r, r)

    def trace(self, indices: np.ndarray) -> np.ndarray:
        """Ancestral lineages of final-time particles ``indices`` ``(M,)``: ``(M, T+1, 2)``."""
        return trace_lineages(self.particles, self.ancestors, np.asarray(indices, dtype=np.intp))


def trace_lineages(particles: np.ndarray, ancestors: np.ndarray, idx: np.ndarray) -> np.ndarray:
    t1 = particles.shape[0]
    out = np.empty((idx.shape[0], t1, 2))
    for t in range(t1 - 1, -1, -1):
        out[:, t] = particles[t, idx]
        idx = ancestors[t, idx]
    return out


def run_bpf(h: MeasurementFn, m: StateSpace, n: int, rng: np.random.Generator,
            threshold: float) -> ParticleFilterOutput:
    """:func:`bootstrap_particle_filter` on checked arguments (resampling ``threshold`` in [0, 1])."""
    t1 = m.length
    parts = np.empty((t1, n, 2))
    logw = np.empty((t1, n))
    anc = np.empty((t1, n), dtype=np.intp)
    ess = np.empty(t1)
    resampled = np.zeros(t1, dtype=bool)
    uniform = np.full(n, -math.log(n))
    identity = np.arange(n)
    total = 0.0
    x = m.sample_initial(n, rng)
    for t in range(t1):
        if t == 0:
            prior_lw = uniform
            anc[0] = identity
        else:
            if threshold >= 1.0 or ess[t - 1] < threshold * n:
                a = systematic_resample(logw[t - 1], rng)
                prior_lw = uniform
                resampled[t] = True
            else:
                a = identity
                prior_lw = logw[t - 1]
            anc[t] = a
            x = m.propagate(x[a], t, rng)
        parts[t] = x
        lw = prior_lw + gauss_loglik(_predict(h, x), m.depths[t], m.variances[t])
        c = float(logsumexp(lw))
        if not math.isfinite(c):
            msg = f'particle filter: weights are not finite at step {t} (check measurement_fn)'
            raise EstimatorError(msg)
        total += c
        logw[t] = lw - c
        ess[t] = effective_sample_size(np.exp(logw[t]))
    return ParticleFilterOutput(parts, logw, anc, total, ess, resampled)


def bootstrap_particle_filter(basis: MapModel | None, record: Record, theta: object,
                              x0_mean: object, x0_cov: object, process_noise: object,
                              n_particles: int, rng: np.random.Generator, *,
                              resample_threshold: float = 1.0,
                              measurement_fn: MeasurementFn | None = None) -> ParticleFilterOutput:
    """Bootstrap particle filter for ``x_0..x_T`` at fixed θ (thesis Algorithm 7, docs/model.md §5).

    Particles are drawn from ``N(μx0 + d_0, Σx0 + Q·dt_0)``, propagated with the random-walk prior
    ``x_t = x_{t-1} + d_t + w_t`` and weighted by ``N(y_t; θᵀφ(x_t), σv²_t)``. Resampling is
    systematic (lower variance than the multinomial draw of Algorithm 7, same expectation). With
    the default ``resample_threshold = 1`` it happens before every propagation, as in the thesis;
    a threshold ``τ < 1`` resamples only when ``ESS < τ·N_f`` and otherwise carries the weights
    forward. The log-likelihood estimate is ``Σ_t log Σ_i ν̄_{t-1}^{(i)} p(y_t | x_t^i)`` with the
    pre-propagation weights ``ν̄`` (uniform after resampling), computed by log-sum-exp.

    Cost ``O(T·N_f·K)`` time, ``O(T·N_f)`` memory (every time step is stored for smoothing).

    Args:
        basis: seabed basis (K terms); unused (may be None) when ``measurement_fn`` is given.
        record: displacements, step lengths, depths (m) and noise variances (m²).
        theta: ``(K,)`` seabed coefficients; unused with ``measurement_fn``.
        x0_mean: ``(2,)`` prior mean of the position before ``d_0`` (metres).
        x0_cov: prior covariance (m²; scalar, diagonal or 2×2; may be zero).
        process_noise: density ``Q`` in m²/s (``Cov(w_t) = Q·dt_t``; scalar, diagonal or 2×2).
        n_particles: ``N_f ≥ 1``.
        rng: random generator.
        resample_threshold: ESS fraction in ``[0, 1]``; 1 resamples at every step, 0 never.
        measurement_fn: optional ``h(x)`` replacing ``θᵀφ(x)`` (maps ``(N, 2)`` to ``(N,)``).

    Returns:
        A :class:`ParticleFilterOutput`.
    """
    h = measurement(basis, theta, measurement_fn)
    m = state_space(record, x0_mean, x0_cov, process_noise)
    n = as_count(n_particles, 'n_particles')
    return run_bpf(h, m, n, check_rng(rng), as_fraction(resample_threshold, 'resample_threshold'))


def ffbsi(pf_output: ParticleFilterOutput, record: Record, process_noise: object,
          n_trajectories: int, rng: np.random.Generator, *,
          max_rejection_trials: int = 16) -> np.ndarray:
    """Forward-filtering backward-simulation of whole trajectories (thesis Appendix A-3, docs/model.md §5).

    Draws ``b_T ~ ν̄_T``, then for ``t = T-1..0`` and each trajectory independently
    ``b_t = i`` with probability ``∝ ν̄_t^i N(x_{t+1}^{b_{t+1}}; x_t^i + d_{t+1}, Q·dt_{t+1})``.
    Each output trajectory is a draw from the particle approximation of ``p(x_{0:T} | ȳ)``; the
    ``N_s`` draws are conditionally independent given the forward pass, so they do not share the
    forward filter's collapsed ancestry. Where a step covariance ``Q·dt_{t+1}`` is singular (e.g.
    ``dt = 0``) the transition is a point mass and the only consistent predecessor of a particle is
    its own forward ancestor, which is then taken (the backward kernel given the forward particles
    is exactly that ancestor's conditional law).

    Each backward draw is first attempted by rejection sampling (Douc et al. 2011): propose
    ``i ~ ν̄_t``, accept with probability ``exp(-½‖L⁻¹(x* - x_t^i - d_{t+1})‖²)`` (the transition
    density over its maximum), up to ``max_rejection_trials`` times. Trajectories still without a
    draw use the exact categorical draw over all ``N_f`` backward weights, formed with one matrix
    product on Cholesky-whitened, centred positions. An accepted proposal is an exact draw from the
    backward kernel and so is the fallback, so the mixture is exact too (adaptive stopping, Taghavi
    et al. 2013). Cost per step is ``O(N_s·trials)`` when the transition is wide compared with
    the filter cloud (the usual case with precise depths) and at most ``O(N_s·N_f)``;
    ``max_rejection_trials = 0`` always uses the exact ``O(N_s·N_f)`` draw.

    Args:
        pf_output: forward pass from :func:`bootstrap_particle_filter` on ``record``.
        record: the same record (its displacements and step lengths define the transitions).
        process_noise: the same density ``Q`` (m²/s) as in the forward pass.
        n_trajectories: ``N_s ≥ 1``.
        rng: random generator.
        max_rejection_trials: rejection-sampling rounds per step before the exact fallback (≥ 0).

    Returns:
        ``(N_s, T+1, 2)`` smoothed trajectories (metres), equally weighted.
    """
    rec = check_record(record)
    if not isinstance(pf_output, ParticleFilterOutput):
        msg = f'pf_output: expected a ParticleFilterOutput, got {type(pf_output).__name__}'
        raise ValidationError(msg)
    parts, logw, anc = pf_output.particles, pf_output.log_weights, pf_output.ancestors
    t1, nf = logw.shape
    if t1 != len(rec):
        msg = f'pf_output: has {t1} time steps, the record {len(rec)}'
        raise ValidationError(msg)
    q = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
    ns = as_count(n_trajectories, 'n_trajectories')
    rng = check_rng(rng)
    trials = as_count(max_rejection_trials, 'max_rejection_trials', minimum=0)
    out = np.empty((ns, t1, 2))
    idx = multinomial(logw[-1], ns, rng)
    out[:, -1] = parts[-1, idx]
    block = max(1, _FFBSI_BLOCK // nf)
    m = StateSpace(rec.displacements, rec.dts, rec.depths, rec.variances, q, psd_sqrt(q),
               np.zeros(2), np.zeros((2, 2)))
    for t in range(t1 - 2, -1, -1):
        wh = m.step_whitener(t + 1)
        if wh is None:
            idx = anc[t + 1, idx]
            out[:, t] = parts[t, idx]
            continue
        inv = wh[0]
        pred = parts[t] + rec.displacements[t + 1]                 # means of x_{t+1} | x_t^i
        target = out[:, t + 1]
        new = np.empty(ns, dtype=np.intp)
        pending = np.arange(ns)
        if trials:
            cum = np.cumsum(np.exp(logw[t]))
            for _ in range(trials):
                prop = inverse_cdf(cum, rng.random(pending.size))
                z = (target[pending] - pred[prop]) @ inv.T
                ok = rng.random(pending.size) < np.exp(-0.5 * np.einsum('ij,ij->i', z, z))
                new[pending[ok]] = prop[ok]
                pending = pending[~ok]
                if pending.size == 0:
                    break
        if pending.size:
            centre = pred.mean(axis=0)
            # whitened, centred: |L⁻¹(x* - pred_i)|² = |v|² + |u_i|² - 2 v·u_i without cancellation
            u = (pred - centre) @ inv.T                            # (N_f, 2)
            v = (target[pending] - centre) @ inv.T                 # (n_pending, 2)
            base = logw[t] - 0.5 * np.einsum('ij,ij->i', u, u)
            vv = 0.5 * np.einsum('ij,ij->i', v, v)
            for s0 in range(0, pending.size, block):
                s1 = min(pending.size, s0 + block)
                lb = v[s0:s1] @ u.T
                lb += base
                lb -= vv[s0:s1, None]
                new[pending[s0:s1]] = categorical_rows(lb, rng)
        idx = new
        out[:, t] = parts[t, idx]
    return out


@dataclass(frozen=True)
class CPFOutput:
    """Output of :func:`conditional_pf_ancestor_sampling`.

    Attributes:
        trajectory: ``(T+1, 2)`` the new trajectory ``x̄*`` (a lineage drawn ``∝ ν̄_T``).
        particles: ``(T+1, N_f, 2)``; the last particle (index ``N_f - 1``) is the reference.
        log_weights: ``(T+1, N_f)`` normalized log-weights.
        ancestors: ``(T+1, N_f)`` parent indices (``ancestors[0] = arange``).
    """

    trajectory: np.ndarray
    particles: np.ndarray = field(repr=False)
    log_weights: np.ndarray = field(repr=False)
    ancestors: np.ndarray = field(repr=False)


def run_cpf(h: MeasurementFn, m: StateSpace, ref: np.ndarray, n: int, rng: np.random.Generator,
            ancestor_sampling: bool) -> CPFOutput:
    """:func:`conditional_pf_ancestor_sampling` on checked arguments."""
    t1 = m.length
    parts = np.empty((t1, n, 2))
    logw = np.empty((t1, n))
    anc = np.empty((t1, n), dtype=np.intp)
    free = n - 1                                     # particles 0..N-2 are free, N-1 is the reference
    x = np.empty((n, 2))
    x[:free] = m.sample_initial(free, rng)
    x[free] = ref[0]
    anc[0] = np.arange(n)
    for t in range(t1):
        if t > 0:
            a = np.empty(n, dtype=np.intp)
            a[:free] = multinomial(logw[t - 1], free, rng)
            wh = m.step_whitener(t) if ancestor_sampling else None
            if wh is None:
                a[free] = free       # plain CPF; also the only choice for a point-mass transition
            else:
                # ancestor sampling: P(a = j) ∝ ν̄_{t-1}^j p(x'_t | x_{t-1}^j)
                las = logw[t - 1] + m.transition_logpdf(ref[t], x, t, wh)
                a[free] = categorical_rows(las[None, :], rng)[0]
            anc[t] = a
            xn = np.empty((n, 2))
            xn[:free] = m.propagate(x[a[:free]], t, rng)
            xn[free] = ref[t]
            x = xn
        parts[t] = x
        lw = gauss_loglik(_predict(h, x), m.depths[t], m.variances[t])
        c = float(logsumexp(lw))
        if not math.isfinite(c):
            msg = f'conditional particle filter: weights are not finite at step {t}'
            raise EstimatorError(msg)
        logw[t] = lw - c
    k = int(multinomial(logw[-1], 1, rng)[0])
    traj = trace_lineages(parts, anc, np.array([k], dtype=np.intp))[0]
    return CPFOutput(traj, parts, logw, anc)


def conditional_pf_ancestor_sampling(basis: MapModel | None, record: Record, theta: object,
                                     reference: object, x0_mean: object, x0_cov: object,
                                     process_noise: object, n_particles: int,
                                     rng: np.random.Generator, *, ancestor_sampling: bool = True,
                                     measurement_fn: MeasurementFn | None = None) -> CPFOutput:
    """Conditional particle filter with ancestor sampling, CPF-AS (thesis Algorithm 8 + AS, docs/model.md §5).

    Particles ``0..N_f-2`` follow the bootstrap filter with multinomial resampling (the CPF's
    invariance argument needs i.i.d. ancestor draws); particle ``N_f-1`` is pinned to the reference
    ``x'_t`` at every t. With ancestor sampling its parent is redrawn with probability
    ``∝ ν̄_{t-1}^j N(x'_t; x_{t-1}^j + d_t, Q·dt_t)`` (Lindsten, Jordan & Schön 2014), which lets
    the new trajectory leave the reference's past and greatly improves mixing; without it (or for
    a point-mass transition) the reference keeps its own parent. The output trajectory is the
    lineage of one particle drawn ``∝ ν̄_T``. For fixed θ the map ``x' → x̄*`` is a Markov kernel
    leaving ``p(x̄ | θ, ȳ)`` invariant for any ``N_f ≥ 1``. Cost ``O(T·N_f·K)``.

    Args:
        basis: seabed basis; unused (may be None) when ``measurement_fn`` is given.
        record: the survey record.
        theta: ``(K,)`` coefficients; unused with ``measurement_fn``.
        reference: ``(T+1, 2)`` reference trajectory ``x̄'`` (metres).
        x0_mean, x0_cov: prior of the first position.
        process_noise: density ``Q`` in m²/s.
        n_particles: ``N_f ≥ 1`` including the reference.
        rng: random generator.
        ancestor_sampling: redraw the reference's ancestors (CPF-AS); False gives the plain CPF.
        measurement_fn: optional ``h(x)`` replacing ``θᵀφ(x)``.

    Returns:
        A :class:`CPFOutput`.
    """
    h = measurement(basis, theta, measurement_fn)
    m = state_space(record, x0_mean, x0_cov, process_noise)
    ref = as_float_array(reference, 'reference', shape=(m.length, 2))
    n = as_count(n_particles, 'n_particles')
    return run_cpf(h, m, ref, n, check_rng(rng), bool(ancestor_sampling))


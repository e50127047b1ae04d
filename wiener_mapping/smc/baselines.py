"""Sequential Monte Carlo baselines the thesis compares against (docs/model.md §5, thesis Chapter 4,
Section 6-2 and Appendix A).

Model (docs/model.md §1, ``A = I``, record convention of :mod:`wiener_mapping.record`)::

    x_{-1} ~ N(μx0, Σx0),   x_t = x_{t-1} + d_t + w_t,   w_t ~ N(0, Q·dt_t)
    y_t = θᵀφ(x_t) + v_t,   v_t ~ N(0, σv²_t),           θ ~ U[a, b]   (per-coefficient box)

so ``x_0 ~ N(μx0 + d_0, Σx0 + Q·dt_0)``; with the usual ``d_0 = 0, dt_0 = 0`` the x₀ prior applies
to the first depth ``y_0``.

Methods:

* :func:`bootstrap_particle_filter` — BPF, thesis Algorithm 7 (systematic resampling, every step
  by default or when the effective sample size drops below a threshold).
* :func:`ffbsi` — forward-filtering backward-simulation of whole trajectories (the FFBS smoother of
  Appendix A-3 in its backward-simulation form), ``O(N_s·N_f)`` per step.
* :func:`psem` — particle smoothing EM, thesis Algorithm 5; the M-step is the bounded linear
  least-squares problem of docs/model.md §5 (:func:`psem_m_step`).
* :func:`conditional_pf_ancestor_sampling` and :func:`pgas` — particle Gibbs with ancestor
  sampling, thesis Algorithm 3 with the CPF of Algorithm 8 extended by ancestor sampling
  (Lindsten, Jordan & Schön 2014). θ | x̄, ȳ is a Gaussian truncated to the prior box, updated
  with an exact-conditional Gibbs kernel (:func:`truncated_gaussian_gibbs`).
* :func:`dual_bpf_kf` — the online dual BPF-KF benchmark of Section 6-2: a BPF for x_t driven by
  the current θ̂ and a Kalman filter for θ with ``H_t`` the particle-weighted mean of ``φ(x_t)``.

Every random function takes a :class:`numpy.random.Generator`. All filters work in the log domain
(log-sum-exp normalisation), so weights never underflow even when θ̂ is far from the truth.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import lsq_linear
from scipy.special import log_ndtr, ndtri_exp

from wiener_mapping.models.fourier import FourierBasis, UniformPrior, check_basis
from wiener_mapping.errors import EstimatorError, ValidationError
from wiener_mapping.record import Record
from wiener_mapping.validation import as_count, as_covariance, as_float_array, as_fraction

#: ``measurement_fn(x)`` maps particles ``(..., 2)`` to predicted depths ``(...)`` (metres). The
#: default is ``θᵀφ(x)``; a custom function (e.g. a linear ``Hx``) lets the SMC machinery be
#: checked against the Kalman filter.
MeasurementFn = Callable[[np.ndarray], np.ndarray]

#: Largest ``(N_s × N_f)`` block of backward weights formed at once by :func:`ffbsi` (16 MB).
_FFBSI_BLOCK = 1 << 21

_LOG_2PI = math.log(2.0 * math.pi)


# ============================================================================ argument checks
def _check_record(record: object, name: str = 'record') -> Record:
    if not isinstance(record, Record):
        msg = f'{name}: expected a Record, got {type(record).__name__}'
        raise ValidationError(msg)
    return record


def _check_rng(rng: object, name: str = 'rng') -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        msg = f'{name}: expected a numpy.random.Generator, got {type(rng).__name__}'
        raise ValidationError(msg)
    return rng


def _prior_bounds(bounds: object, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` arrays of length K from a UniformPrior or a ``(lower, upper)`` pair."""
    if isinstance(bounds, UniformPrior):
        prior = bounds
    else:
        try:
            lo, hi = bounds  # type: ignore[misc]
        except (TypeError, ValueError):
            msg = ('theta_prior_bounds: expected a UniformPrior or a (lower, upper) pair of scalars '
                   f'or length-{k} vectors, got {bounds!r}')
            raise ValidationError(msg) from None
        prior = UniformPrior.from_bounds(lo, hi, k)
    if prior.size != k:
        msg = f'theta_prior_bounds: the prior has {prior.size} coefficients, the basis {k}'
        raise ValidationError(msg)
    return prior.lower, prior.upper


def psd_sqrt(c: np.ndarray) -> np.ndarray:
    """A factor ``L`` with ``L Lᵀ = c`` for a symmetric PSD ``c`` (Cholesky when it exists)."""
    try:
        return np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        lam, vec = np.linalg.eigh(c)
        return vec * np.sqrt(np.clip(lam, 0.0, None))


def _scale_noise(z: np.ndarray, factor: np.ndarray) -> np.ndarray:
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
class _Model:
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
        return self.init_mean + _scale_noise(rng.standard_normal((n, 2)), self.init_sqrt)

    def propagate(self, x: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:
        """``x + d_t + w_t`` with ``w_t ~ N(0, Q·dt_t)``, for particles ``(n, 2)``."""
        out = x + self.disp[t]
        dt = self.dts[t]
        if dt > 0.0:
            out += _scale_noise(rng.standard_normal(x.shape), self.q_sqrt * math.sqrt(dt))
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


def _model(record: object, x0_mean: object, x0_cov: object, process_noise: object) -> _Model:
    rec = _check_record(record)
    mx0 = as_float_array(x0_mean, 'x0_mean', shape=(2,))
    px0 = as_covariance(x0_cov, 'x0_cov', 2, allow_singular=True)
    q = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
    init_cov = px0 + q * rec.dts[0]
    return _Model(rec.displacements, rec.dts, rec.depths, rec.variances, q, psd_sqrt(q),
                  mx0 + rec.displacements[0], psd_sqrt(init_cov))


def _measurement(basis: FourierBasis | None, theta: object,
                 measurement_fn: MeasurementFn | None) -> MeasurementFn:
    if measurement_fn is not None:
        if not callable(measurement_fn):
            msg = 'measurement_fn: expected a callable mapping (n, 2) particles to (n,) depths'
            raise ValidationError(msg)
        return measurement_fn
    basis = check_basis(basis)
    th = basis.check_theta(theta)
    freq = basis.frequencies
    return lambda x: _features(freq, x) @ th


def _predict(h: MeasurementFn, x: np.ndarray) -> np.ndarray:
    pred = np.asarray(h(x), dtype=float)
    if pred.shape != x.shape[:1]:
        msg = f'measurement_fn: must map ({x.shape[0]}, 2) particles to ({x.shape[0]},), got {pred.shape}'
        raise ValidationError(msg)
    return pred


def _features(freq: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``φ(x)`` without argument checks (hot loops): ``(..., 2) → (..., K)``."""
    phi = np.cos(x @ freq.T)
    phi *= 2.0
    phi[..., 0] = 1.0
    return phi


def _gauss_loglik(pred: np.ndarray, y: float, var: float) -> np.ndarray:
    r = y - pred
    return -0.5 * (r * r / var + math.log(var) + _LOG_2PI)


# ============================================================================ resampling
def systematic_resample(log_weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling (one uniform, ``N`` evenly spaced positions) of normalized log-weights.

    Batched: ``log_weights`` of shape ``(..., N)`` gives ancestor indices ``(..., N)``, one uniform
    per row. A particle of zero weight is never selected (``searchsorted`` on the right side).

    Args:
        log_weights: ``(..., N)`` log-weights (need not be normalized).
        rng: random generator.
    """
    lw = np.asarray(log_weights, dtype=float)
    n = lw.shape[-1]
    rows = lw.reshape(-1, n)
    w = np.exp(rows - rows.max(axis=1, keepdims=True))
    cum = np.cumsum(w, axis=1)
    cum /= cum[:, -1:]                                   # x/x == 1 exactly: each row ends at 1
    r = rows.shape[0]
    u = rng.random(r)
    pos = (u[:, None] + np.arange(n)) / n                # [0, 1)
    if r == 1:
        idx = np.searchsorted(cum[0], pos[0], side='right')[None, :]
    else:
        # one searchsorted over all rows: offset row r by r so the concatenation stays sorted
        off = np.arange(r, dtype=float)[:, None]
        idx = np.searchsorted((cum + off).ravel(), (pos + off).ravel(), side='right').reshape(r, n)
        idx -= np.arange(r)[:, None] * n
    np.clip(idx, 0, n - 1, out=idx)
    return idx.reshape(lw.shape)


def _categorical_rows(log_weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One independent index per row of ``(R, N)`` unnormalized log-weights (inverse CDF)."""
    w = np.exp(log_weights - log_weights.max(axis=1, keepdims=True))
    cum = np.cumsum(w, axis=1)
    u = rng.random(w.shape[0]) * cum[:, -1]
    idx = (cum <= u[:, None]).sum(axis=1)
    return np.minimum(idx, w.shape[1] - 1)


def _multinomial(log_weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` i.i.d. indices from normalized-or-not log-weights ``(N,)`` (multinomial resampling)."""
    w = np.exp(log_weights - log_weights.max())
    cum = np.cumsum(w)
    idx = np.searchsorted(cum, rng.random(n) * cum[-1], side='right')
    return np.minimum(idx, w.shape[0] - 1)


def logsumexp(a: np.ndarray) -> float:
    """``log Σ exp(a)`` of a 1-D array without overflow (−inf if every entry is −inf)."""
    top = float(np.max(a))
    if not math.isfinite(top):
        return top
    return top + math.log(float(np.sum(np.exp(a - top))))


def _ess(log_weights: np.ndarray) -> float:
    return float(np.exp(-logsumexp(2.0 * log_weights)))


# ============================================================================ particle filter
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
        return _trace(self.particles, self.ancestors, np.asarray(indices, dtype=np.intp))


def _trace(particles: np.ndarray, ancestors: np.ndarray, idx: np.ndarray) -> np.ndarray:
    t1 = particles.shape[0]
    out = np.empty((idx.shape[0], t1, 2))
    for t in range(t1 - 1, -1, -1):
        out[:, t] = particles[t, idx]
        idx = ancestors[t, idx]
    return out


def _bpf(h: MeasurementFn, m: _Model, n: int, rng: np.random.Generator,
         threshold: float) -> ParticleFilterOutput:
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
        lw = prior_lw + _gauss_loglik(_predict(h, x), m.depths[t], m.variances[t])
        c = float(logsumexp(lw))
        if not math.isfinite(c):
            msg = f'particle filter: weights are not finite at step {t} (check measurement_fn)'
            raise EstimatorError(msg)
        total += c
        logw[t] = lw - c
        ess[t] = _ess(logw[t])
    return ParticleFilterOutput(parts, logw, anc, total, ess, resampled)


def bootstrap_particle_filter(basis: FourierBasis | None, record: Record, theta: object,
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
    h = _measurement(basis, theta, measurement_fn)
    m = _model(record, x0_mean, x0_cov, process_noise)
    n = as_count(n_particles, 'n_particles')
    return _bpf(h, m, n, _check_rng(rng), as_fraction(resample_threshold, 'resample_threshold'))


# ============================================================================ FFBSi smoother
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
    rec = _check_record(record)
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
    rng = _check_rng(rng)
    trials = as_count(max_rejection_trials, 'max_rejection_trials', minimum=0)
    out = np.empty((ns, t1, 2))
    idx = _multinomial(logw[-1], ns, rng)
    out[:, -1] = parts[-1, idx]
    block = max(1, _FFBSI_BLOCK // nf)
    m = _Model(rec.displacements, rec.dts, rec.depths, rec.variances, q, psd_sqrt(q),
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
                prop = np.searchsorted(cum, rng.random(pending.size) * cum[-1], side='right')
                np.minimum(prop, nf - 1, out=prop)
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
                new[pending[s0:s1]] = _categorical_rows(lb, rng)
        idx = new
        out[:, t] = parts[t, idx]
    return out


# ============================================================================ PSEM
def psem_m_step(features: object, depths: object, variances: object, lower: object,
                upper: object) -> np.ndarray:
    """PSEM M-step (thesis eq. 4-13, docs/model.md §5): bounded weighted linear least squares.

    ``θ̂ = argmin Σ_s Σ_t (y_t - θᵀφ_{s,t})² / σv²_t`` subject to ``lower ≤ θ ≤ upper``, which
    maximizes ``Σ_t Σ_s ν log N(y_t; θᵀφ(x_t^s), σv²_t)`` with equal smoothing weights ``ν``. The
    normal equations ``G = Σ φφᵀ/σv²``, ``g = Σ φy/σv²`` are reduced to an equivalent ``K × K``
    problem ``min ‖Rθ - c‖²`` with ``RᵀR = G`` (Cholesky; an eigen square root if ``G`` is singular)
    and ``Rᵀc = g``, solved with ``scipy.optimize.lsq_linear`` (bounded-variable least squares).

    Args:
        features: ``(N_s, T+1, K)`` or ``(T+1, K)`` basis values ``φ(x_t^s)`` of the smoothed
            trajectories.
        depths: ``(T+1,)`` measurements (m).
        variances: ``(T+1,)`` or scalar measurement-noise variances (m²).
        lower, upper: scalar or ``(K,)`` bounds of the prior box.

    Returns:
        ``(K,)`` the constrained minimizer.
    """
    phi = as_float_array(features, 'features', ndim=None)
    if phi.ndim == 2:
        phi = phi[None]
    if phi.ndim != 3:
        msg = f'features: expected shape (N_s, T+1, K) or (T+1, K), got {phi.shape}'
        raise ValidationError(msg)
    _, t1, k = phi.shape
    y = as_float_array(depths, 'depths', shape=(t1,))
    var = np.broadcast_to(as_float_array(variances, 'variances', ndim=None), (t1,))
    if np.any(var <= 0):
        msg = 'variances: measurement variances must be positive'
        raise ValidationError(msg)
    lo, hi = _prior_bounds((lower, upper), k)
    w = 1.0 / var
    gram = np.einsum('stk,t,stl->kl', phi, w, phi)
    gvec = np.einsum('stk,t->k', phi, w * y)
    gram = 0.5 * (gram + gram.T)
    try:
        r = np.linalg.cholesky(gram).T                     # RᵀR = G, R upper
        c = solve_triangular(r, gvec, trans="T", lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        lam, vec = np.linalg.eigh(gram)
        keep = lam > 1e-12 * max(float(lam[-1]), np.finfo(float).tiny)
        r = np.sqrt(lam[keep])[:, None] * vec[:, keep].T   # rows span range(G)
        c = (vec[:, keep].T @ gvec) / np.sqrt(lam[keep])
        if r.shape[0] == 0:
            return np.clip(0.5 * (lo + hi), lo, hi)
    res = lsq_linear(r, c, bounds=(lo, hi), method='bvls', tol=1e-12)
    return np.clip(res.x, lo, hi)


@dataclass(frozen=True)
class PSEMResult:
    """Output of :func:`psem`.

    Attributes:
        theta: ``(K,)`` final estimate θ̂_K.
        history: ``(K_iter+1, K)`` θ̂_0 … θ̂_K.
        log_likelihoods: ``(K_iter,)`` BPF log-likelihood estimate at θ̂_{k-1} in iteration k.
        seconds: wall time.
    """

    theta: np.ndarray
    history: np.ndarray = field(repr=False)
    log_likelihoods: np.ndarray = field(repr=False)
    seconds: float = 0.0


def psem(basis: FourierBasis, record: Record, x0_mean: object, x0_cov: object,
         theta_prior_bounds: object, process_noise: object, n_particles: int, n_smooth: int,
         n_iterations: int, rng: np.random.Generator, theta_init: object | None = None, *,
         resample_threshold: float = 1.0) -> PSEMResult:
    """Particle smoothing EM for the MAP estimate of θ (thesis Algorithm 5, docs/model.md §5).

    Iteration k: BPF with ``N_f`` particles at θ̂_{k-1} (:func:`bootstrap_particle_filter`),
    ``N_s`` FFBSi trajectories (:func:`ffbsi`), then the bounded least-squares M-step
    (:func:`psem_m_step`). Under the uniform prior the MAP objective is the expected
    log-likelihood inside the box, so the M-step needs no prior term. Thesis settings:
    ``N_f = 7000``, ``N_s = 750``, ``K = 1000`` iterations, ``θ̂_0 = μθ``.

    Cost per iteration ``O(T·N_f·K) + O(T·N_s·N_f)``.

    Args:
        basis: seabed basis (K terms).
        record: the survey record.
        x0_mean, x0_cov: prior of the first position (m, m²).
        theta_prior_bounds: a :class:`UniformPrior` or ``(lower, upper)`` (scalars or ``(K,)``).
        process_noise: density ``Q`` in m²/s.
        n_particles: forward particles ``N_f ≥ 1``.
        n_smooth: smoothed trajectories ``N_s ≥ 1``.
        n_iterations: EM iterations ``≥ 1``.
        rng: random generator.
        theta_init: starting θ̂_0 inside the box (default: the box centre μθ).
        resample_threshold: forwarded to the BPF.

    Returns:
        A :class:`PSEMResult`.
    """
    t_start = time.perf_counter()
    basis = check_basis(basis)
    k = basis.size
    lo, hi = _prior_bounds(theta_prior_bounds, k)
    m = _model(record, x0_mean, x0_cov, process_noise)
    nf = as_count(n_particles, 'n_particles')
    ns = as_count(n_smooth, 'n_smooth')
    iters = as_count(n_iterations, 'n_iterations')
    rng = _check_rng(rng)
    thr = as_fraction(resample_threshold, 'resample_threshold')
    theta = _theta_start(theta_init, lo, hi, k) if theta_init is not None else 0.5 * (lo + hi)
    freq = basis.frequencies
    hist = np.empty((iters + 1, k))
    hist[0] = theta
    lls = np.empty(iters)
    for it in range(iters):
        th = theta
        pf = _bpf(lambda x, th=th: _features(freq, x) @ th, m, nf, rng, thr)
        lls[it] = pf.log_likelihood
        trajs = ffbsi(pf, record, m.q, ns, rng)
        theta = psem_m_step(_features(freq, trajs), m.depths, m.variances, lo, hi)
        hist[it + 1] = theta
    return PSEMResult(theta, hist, lls, time.perf_counter() - t_start)


def _theta_start(theta_init: object, lo: np.ndarray, hi: np.ndarray, k: int,
                 name: str = 'theta_init') -> np.ndarray:
    th = as_float_array(theta_init, name, shape=(k,))
    if np.any(th < lo) or np.any(th > hi):
        idx = int(np.flatnonzero((th < lo) | (th > hi))[0])
        msg = f'{name}: coefficient {idx} ({th[idx]}) lies outside the prior box [{lo[idx]}, {hi[idx]}]'
        raise ValidationError(msg)
    return th.copy()


# ============================================================================ truncated Gaussian
def truncated_normal(mean: object, std: object, lower: object, upper: object,
                     rng: np.random.Generator) -> np.ndarray:
    """Exact draws from ``N(mean, std²)`` truncated to ``[lower, upper]`` (broadcasting arrays).

    Inverse-CDF sampling, stable in the tails: with ``α = (lower-mean)/std``, ``β = (upper-mean)/
    std``, an interval entirely right of the mean is mirrored to the left, where ``log Φ`` is
    accurate; then ``log p = log Φ(β) + log1p(-(1-U)(1 - Φ(α)/Φ(β)))`` with ``U ∈ (0, 1]`` and
    ``z = Φ⁻¹(exp(log p))`` via ``scipy.special.ndtri_exp``. Works for intervals 40σ into the tail
    and for infinite bounds; results are clipped into the interval against last-bit rounding.

    Args:
        mean, std: location and scale (``std > 0``).
        lower, upper: bounds with ``lower ≤ upper`` (may be ±inf).
        rng: random generator (one uniform per output element).
    """
    mu, sd, lo, hi = np.broadcast_arrays(*(np.asarray(v, dtype=float)
                                           for v in (mean, std, lower, upper)))
    if np.any(~(sd > 0)) or np.any(~(lo <= hi)):
        msg = 'truncated_normal: need std > 0 and lower ≤ upper'
        raise ValidationError(msg)
    a = (lo - mu) / sd
    b = (hi - mu) / sd
    flip = a > 0.0
    a2 = np.where(flip, -b, a)
    b2 = np.where(flip, -a, b)
    la = log_ndtr(a2)
    lb = log_ndtr(b2)
    q = -np.expm1(la - lb)                                # 1 - Φ(α)/Φ(β), accurate when tiny
    u = 1.0 - rng.random(mu.shape)                        # (0, 1]: never log(0)
    z = ndtri_exp(lb + np.log1p(-(1.0 - u) * q))
    z = np.clip(z, a2, b2)
    z = np.where(flip, -z, z)
    return mu + sd * z


def theta_conditional(features: object, depths: object, variances: object
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Precision and linear term of θ | x̄, ȳ under a flat prior (before truncation to the box).

    ``p(θ | x̄, ȳ) ∝ exp(-½ θᵀGθ + gᵀθ)`` on the box, with ``G = Σ_t φ_t φ_tᵀ/σv²_t`` and
    ``g = Σ_t φ_t y_t/σv²_t`` (Bayesian linear regression; docs/model.md §5).

    Args:
        features: ``(T+1, K)`` basis values along the trajectory.
        depths: ``(T+1,)`` measurements (m).
        variances: ``(T+1,)`` or scalar noise variances (m²).

    Returns:
        ``(G, g)`` of shapes ``(K, K)`` and ``(K,)``.
    """
    phi = as_float_array(features, 'features', shape=(None, None))
    y = as_float_array(depths, 'depths', shape=(phi.shape[0],))
    var = np.broadcast_to(as_float_array(variances, 'variances', ndim=None), y.shape)
    w = 1.0 / var
    gram = (phi.T * w) @ phi
    return 0.5 * (gram + gram.T), phi.T @ (w * y)


def truncated_gaussian_gibbs(theta: object, precision: object, linear: object, lower: object,
                             upper: object, rng: np.random.Generator, *, n_sweeps: int = 1,
                             directions: object | None = None) -> np.ndarray:
    """MCMC kernel for ``π(θ) ∝ exp(-½θᵀGθ + gᵀθ)·1[lower ≤ θ ≤ upper]`` (θ | x̄, ȳ of PGAS).

    One sweep visits each direction ``v`` of a fixed set and replaces θ by ``θ + s·v`` with ``s``
    drawn *exactly* from π restricted to that line: a 1-D Gaussian (precision ``vᵀGv``, mean
    ``vᵀ(g - Gθ)/vᵀGv``) truncated to the interval where the line is inside the box
    (:func:`truncated_normal`; uniform when ``vᵀGv = 0``). Each such update is a Gibbs update in
    the coordinates of a basis containing ``v``, so it leaves π invariant; a sweep, a composition of
    π-invariant kernels, does too. Inside PGAS the sweep therefore targets the exact conditional and
    the particle Gibbs chain keeps ``p(x̄, θ | ȳ)`` invariant. A sweep is not an independent draw
    from π, only a valid Markov step.

    The default directions are the eigenvectors of ``G`` followed by the coordinate axes. Without
    truncation a pass over the eigenvectors is an exact independent draw (the Gaussian factorizes
    along them), so the chain mixes well even for strongly correlated θ; the axes help near the
    corners of the box. Rejection from the untruncated Gaussian is never used (it can be hopeless
    in 11-D). Cost ``O(D·K)`` per sweep for ``D`` directions.

    Args:
        theta: ``(K,)`` current state, inside the box.
        precision: ``(K, K)`` symmetric PSD ``G``.
        linear: ``(K,)`` ``g``.
        lower, upper: scalar or ``(K,)`` bounds.
        rng: random generator.
        n_sweeps: number of sweeps ``≥ 1``.
        directions: optional ``(K, D)`` direction columns (default: eigenvectors of G and axes).

    Returns:
        ``(K,)`` the new state, inside the box.
    """
    th = as_float_array(theta, 'theta', shape=(None,))
    k = th.shape[0]
    gram = as_float_array(precision, 'precision', shape=(k, k))
    gvec = as_float_array(linear, 'linear', shape=(k,))
    lo, hi = _prior_bounds((lower, upper), k)
    th = _theta_start(th, lo, hi, k, 'theta')
    sweeps = as_count(n_sweeps, 'n_sweeps')
    rng = _check_rng(rng)
    if directions is None:
        _, vec = np.linalg.eigh(0.5 * (gram + gram.T))
        dirs = np.concatenate([vec, np.eye(k)], axis=1)
    else:
        dirs = as_float_array(directions, 'directions', shape=(k, None))
        if np.any(np.linalg.norm(dirs, axis=0) == 0):
            msg = 'directions: every direction must be non-zero'
            raise ValidationError(msg)
    return _gibbs(th, gram, gvec, lo, hi, dirs, sweeps, rng)


def _gibbs(th: np.ndarray, gram: np.ndarray, gvec: np.ndarray, lo: np.ndarray, hi: np.ndarray,
           dirs: np.ndarray, sweeps: int, rng: np.random.Generator) -> np.ndarray:
    gd = gram @ dirs                                       # (K, D): G v for each direction
    prec = np.einsum('kd,kd->d', dirs, gd)                 # vᵀ G v
    lin = dirs.T @ gvec                                    # vᵀ g
    tiny = 1e-300
    th = th.copy()
    for _ in range(sweeps):
        for d in range(dirs.shape[1]):
            v = dirs[:, d]
            nz = v != 0.0
            vn = v[nz]
            s_a = (lo[nz] - th[nz]) / vn
            s_b = (hi[nz] - th[nz]) / vn
            s_lo = float(np.max(np.minimum(s_a, s_b)))
            s_hi = float(np.min(np.maximum(s_a, s_b)))
            if s_lo > 0.0:                                 # rounding: θ is inside, so 0 is allowed
                s_lo = 0.0
            if s_hi < 0.0:
                s_hi = 0.0
            p = float(prec[d])
            if p > tiny:
                mean = (float(lin[d]) - float(gd[:, d] @ th)) / p
                sd = 1.0 / math.sqrt(p)
                s = float(truncated_normal(mean, sd, s_lo, s_hi, rng))
            else:                                          # flat along v: uniform on the chord
                s = s_lo + (s_hi - s_lo) * float(rng.random())
            th += s * v
            np.clip(th, lo, hi, out=th)                    # last-bit rounding only
    return th


# ============================================================================ CPF-AS and PGAS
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


def _cpf(h: MeasurementFn, m: _Model, ref: np.ndarray, n: int, rng: np.random.Generator,
         ancestor_sampling: bool) -> CPFOutput:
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
            a[:free] = _multinomial(logw[t - 1], free, rng)
            wh = m.step_whitener(t) if ancestor_sampling else None
            if wh is None:
                a[free] = free       # plain CPF; also the only choice for a point-mass transition
            else:
                # ancestor sampling: P(a = j) ∝ ν̄_{t-1}^j p(x'_t | x_{t-1}^j)
                las = logw[t - 1] + m.transition_logpdf(ref[t], x, t, wh)
                a[free] = _categorical_rows(las[None, :], rng)[0]
            anc[t] = a
            xn = np.empty((n, 2))
            xn[:free] = m.propagate(x[a[:free]], t, rng)
            xn[free] = ref[t]
            x = xn
        parts[t] = x
        lw = _gauss_loglik(_predict(h, x), m.depths[t], m.variances[t])
        c = float(logsumexp(lw))
        if not math.isfinite(c):
            msg = f'conditional particle filter: weights are not finite at step {t}'
            raise EstimatorError(msg)
        logw[t] = lw - c
    k = int(_multinomial(logw[-1], 1, rng)[0])
    traj = _trace(parts, anc, np.array([k], dtype=np.intp))[0]
    return CPFOutput(traj, parts, logw, anc)


def conditional_pf_ancestor_sampling(basis: FourierBasis | None, record: Record, theta: object,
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
    h = _measurement(basis, theta, measurement_fn)
    m = _model(record, x0_mean, x0_cov, process_noise)
    ref = as_float_array(reference, 'reference', shape=(m.length, 2))
    n = as_count(n_particles, 'n_particles')
    return _cpf(h, m, ref, n, _check_rng(rng), bool(ancestor_sampling))


@dataclass(frozen=True)
class PGASResult:
    """Output of :func:`pgas`.

    Attributes:
        theta: ``(K,)`` posterior-mean estimate, the mean of θ⁽ᴸ⁺¹⁾ … θ⁽ᴷ⁾ (thesis eq. 4-1).
        samples: ``(K_iter, K)`` θ⁽¹⁾ … θ⁽ᴷ⁾ (burn-in included).
        theta_init: ``(K,)`` θ⁽⁰⁾.
        states_mean: ``(T+1, 2)`` posterior-mean trajectory over the kept iterations.
        trajectory: ``(T+1, 2)`` the last sampled trajectory.
        update_rate: ``(T+1,)`` fraction of iterations in which ``x_t`` changed (path degeneracy
            diagnostic: values near 0 at early t mean the chain barely moves there).
        seconds: wall time.
    """

    theta: np.ndarray
    samples: np.ndarray = field(repr=False)
    theta_init: np.ndarray = field(repr=False)
    states_mean: np.ndarray = field(repr=False)
    trajectory: np.ndarray = field(repr=False)
    update_rate: np.ndarray = field(repr=False)
    seconds: float = 0.0


def pgas(basis: FourierBasis, record: Record, x0_mean: object, x0_cov: object,
         theta_prior_bounds: object, process_noise: object, n_particles: int, n_iterations: int,
         burn_in: int, rng: np.random.Generator, theta_init: object | None = None, *,
         n_sweeps: int = 1) -> PGASResult:
    """Particle Gibbs with ancestor sampling for the posterior mean of θ (thesis Algorithm 3, docs/model.md §5).

    ``θ⁽⁰⁾ ~ U[a, b]`` (or ``theta_init``); ``x̄⁽⁰⁾`` is a lineage of a BPF at θ⁽⁰⁾ drawn ``∝ ν̄_T``;
    then for ``k = 1..K``: ``θ⁽ᵏ⁾`` by ``n_sweeps`` sweeps of :func:`truncated_gaussian_gibbs`
    targeting the truncated Gaussian ``p(θ | x̄⁽ᵏ⁻¹⁾, ȳ)`` (flat prior inside the box), and
    ``x̄⁽ᵏ⁾ = CPF-AS(θ⁽ᵏ⁾, x̄⁽ᵏ⁻¹⁾)``. Both updates leave ``p(x̄, θ | ȳ)`` invariant, hence so does
    the chain. The estimate is the mean over ``k = L+1..K``. Thesis settings: ``N_f = 7000``,
    ``K = 1000``, ``L = 500``.

    Cost per iteration ``O(T·N_f·K) + O(T·K²)``.

    Args:
        basis: seabed basis (K terms).
        record: the survey record.
        x0_mean, x0_cov: prior of the first position.
        theta_prior_bounds: a :class:`UniformPrior` or ``(lower, upper)``.
        process_noise: density ``Q`` in m²/s.
        n_particles: ``N_f ≥ 1``.
        n_iterations: ``K ≥ 1``.
        burn_in: ``L``, ``0 ≤ L < K``.
        rng: random generator.
        theta_init: optional θ⁽⁰⁾ inside the box (default: a prior draw, as the thesis).
        n_sweeps: Gibbs sweeps per θ update.

    Returns:
        A :class:`PGASResult`.
    """
    t_start = time.perf_counter()
    basis = check_basis(basis)
    k = basis.size
    lo, hi = _prior_bounds(theta_prior_bounds, k)
    m = _model(record, x0_mean, x0_cov, process_noise)
    nf = as_count(n_particles, 'n_particles')
    iters = as_count(n_iterations, 'n_iterations')
    burn = as_count(burn_in, 'burn_in', minimum=0)
    if burn >= iters:
        msg = f'burn_in: must be below n_iterations ({iters}), got {burn}'
        raise ValidationError(msg)
    sweeps = as_count(n_sweeps, 'n_sweeps')
    rng = _check_rng(rng)
    theta = _theta_start(theta_init, lo, hi, k) if theta_init is not None else rng.uniform(lo, hi)
    theta0 = theta.copy()
    freq = basis.frequencies
    y, var = m.depths, m.variances
    eye = np.eye(k)

    th0 = theta
    pf = _bpf(lambda x: _features(freq, x) @ th0, m, nf, rng, 1.0)
    traj = pf.trace(_multinomial(pf.log_weights[-1], 1, rng))[0]

    samples = np.empty((iters, k))
    states_sum = np.zeros((m.length, 2))
    changed = np.zeros(m.length)
    for it in range(iters):
        gram, gvec = theta_conditional(_features(freq, traj), y, var)
        _, vec = np.linalg.eigh(gram)
        theta = _gibbs(theta, gram, gvec, lo, hi, np.concatenate([vec, eye], axis=1), sweeps, rng)
        samples[it] = theta
        th = theta
        new = _cpf(lambda x, th=th: _features(freq, x) @ th, m, traj, nf, rng, True).trajectory
        changed += np.any(new != traj, axis=1)
        traj = new
        if it >= burn:
            states_sum += traj
    kept = iters - burn
    return PGASResult(samples[burn:].mean(axis=0), samples, theta0, states_sum / kept, traj,
                      changed / iters, time.perf_counter() - t_start)


# ============================================================================ dual BPF-KF
@dataclass(frozen=True)
class DualBPFKFResult:
    """Output of :func:`dual_bpf_kf` (leading batch axis ``R`` only for a batch of records).

    Attributes:
        theta: ``([R,] K)`` final θ̂.
        theta_cov: ``([R,] K, K)`` final Σθ.
        theta_history: ``(S, [R,] K)`` θ̂ after the steps in ``history_steps``.
        position_history: ``(S, [R,] 2)`` filtered position means at those steps (metres).
        history_steps: ``(S,)`` step indices t (the last one is T).
        seconds: wall time.
    """

    theta: np.ndarray
    theta_cov: np.ndarray
    theta_history: np.ndarray = field(repr=False)
    position_history: np.ndarray = field(repr=False)
    history_steps: np.ndarray = field(repr=False)
    seconds: float = 0.0


def _batch_records(record: Record | Sequence[Record]) -> tuple[list[Record], bool]:
    if isinstance(record, Record):
        return [record], False
    try:
        recs = list(record)
    except TypeError:
        msg = f'record: expected a Record or a sequence of Records, got {type(record).__name__}'
        raise ValidationError(msg) from None
    if not recs:
        msg = 'record: the sequence of records is empty'
        raise ValidationError(msg)
    for i, r in enumerate(recs):
        _check_record(r, f'record[{i}]')
        if len(r) != len(recs[0]):
            msg = f'record[{i}]: has {len(r)} steps, record[0] has {len(recs[0])}'
            raise ValidationError(msg)
    return recs, True


def _batched(value: object, name: str, core: tuple[int, ...], r: int, batched: bool) -> np.ndarray:
    arr = as_float_array(value, name, ndim=None)
    if arr.shape == core:
        return np.broadcast_to(arr, (r, *core)).copy()
    if batched and arr.shape == (r, *core):
        return arr.copy()
    want = f'{core} or {(r, *core)}' if batched else f'{core}'
    msg = f'{name}: expected shape {want}, got {arr.shape}'
    raise ValidationError(msg)


def dual_bpf_kf(basis: FourierBasis, record: Record | Sequence[Record], x0_mean: object,
                x0_cov: object, theta_mean: object, theta_cov: object, process_noise: object,
                n_particles: int, rng: np.random.Generator | Sequence[np.random.Generator], *,
                h_weights: Literal['predicted', 'filtered'] = 'predicted',
                history_every: int = 1) -> DualBPFKFResult:
    """Online dual BPF-KF (thesis Section 6-2, docs/model.md §5): a BPF for x_t and a Kalman filter for θ.

    Per measurement ``y_t``: systematic resampling (every step) and propagation of the ``N_f``
    particles; ``H_t`` = particle-weighted mean of ``φ(x_t^i)``; weights
    ``ν̄_t^i ∝ N(y_t; θ̂_{t-1}ᵀφ(x_t^i), σv²_t)`` with the current θ̂; then the Kalman measurement
    update of the static parameter ``y_t = H_tᵀθ + v_t``::

        s = H_tᵀ Σθ H_t + σv²_t,   θ̂ += Σθ H_t (y_t - H_tᵀθ̂)/s,   Σθ -= (Σθ H_t)(Σθ H_t)ᵀ/s

    With ``h_weights='predicted'`` (default) ``H_t`` uses the particle weights before ``y_t``
    (equal after resampling): ``H_t ≈ E[φ(x_t) | y_0..y_{t-1}]``, the particle counterpart of the
    point filter's ``μφ`` at the predicted state (docs/model.md §3) and of the a-priori state of the dual
    EKF. ``'filtered'`` uses the weights after ``y_t``, ``H_t ≈ E[φ(x_t) | y_0..y_t]``; those
    weights were chosen to fit ``y_t`` under the current, wrong θ̂, which shrinks the innovation
    and stalls learning (three thesis-design records, σw² = 0.001, T = 10⁴, N_f = 1000: final
    errors 30-300x larger than with ``'predicted'``).
    The downdate is exactly symmetric and stays positive definite because ``s > H_tᵀΣθH_t``.
    Cost ``O(N_f·K + K²)`` per step, memory ``O(N_f + K²)`` (only every ``history_every``-th
    estimate is stored). Thesis setting: ``N_f = 6000``.

    A sequence of equally long records runs as one vectorized batch of independent filters
    (leading axis ``R`` on every output). Pass one generator per record to make each run's random
    stream, and so its result, independent of the batch it runs in.

    Args:
        basis: seabed basis (K terms).
        record: a Record or a sequence of R Records of equal length.
        x0_mean: ``(2,)`` or ``(R, 2)`` prior mean of the first position (m).
        x0_cov: prior covariance of the first position (m², shared by the batch).
        theta_mean: ``(K,)`` or ``(R, K)`` prior mean μθ.
        theta_cov: ``(K, K)`` or ``(R, K, K)`` prior covariance Σθ (positive definite).
        process_noise: density ``Q`` in m²/s.
        n_particles: ``N_f ≥ 1``.
        rng: a generator, or a sequence of R generators (one per record).
        h_weights: ``'predicted'`` (before ``y_t``) or ``'filtered'`` (after) weights for ``H_t``.
        history_every: store θ̂ and the position mean every this many steps (and at the end).

    Returns:
        A :class:`DualBPFKFResult`.
    """
    t_start = time.perf_counter()
    basis = check_basis(basis)
    k = basis.size
    recs, batched = _batch_records(record)
    r = len(recs)
    if isinstance(rng, np.random.Generator):
        gens: list[np.random.Generator] | None = None
        rng0: np.random.Generator | None = rng
    else:
        try:
            gens = [_check_rng(g, f'rng[{i}]') for i, g in enumerate(rng)]  # type: ignore[union-attr]
        except TypeError:
            msg = f'rng: expected a Generator or a sequence of Generators, got {type(rng).__name__}'
            raise ValidationError(msg) from None
        if len(gens) != r:
            msg = f'rng: got {len(gens)} generators for {r} records'
            raise ValidationError(msg)
        rng0 = None
    mx0 = _batched(x0_mean, 'x0_mean', (2,), r, batched)
    px0 = as_covariance(x0_cov, 'x0_cov', 2, allow_singular=True)
    theta = _batched(theta_mean, 'theta_mean', (k,), r, batched)
    sig = _batched(theta_cov, 'theta_cov', (k, k), r, batched)
    for i in range(r):
        as_covariance(sig[i], 'theta_cov', k, allow_scalar=False)
    q = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
    n = as_count(n_particles, 'n_particles')
    every = as_count(history_every, 'history_every')
    if h_weights not in ('predicted', 'filtered'):
        msg = f"h_weights: expected 'predicted' or 'filtered', got {h_weights!r}"
        raise ValidationError(msg)
    filtered = h_weights == 'filtered'

    t1 = len(recs[0])
    disp = np.stack([rc.displacements for rc in recs], axis=1)     # (T+1, R, 2)
    sdt = np.sqrt(np.stack([rc.dts for rc in recs], axis=1))        # (T+1, R)
    ys = np.stack([rc.depths for rc in recs], axis=1)               # (T+1, R)
    var = np.stack([rc.variances for rc in recs], axis=1)           # (T+1, R)
    lq = psd_sqrt(q)
    freq_t1 = np.ascontiguousarray(basis.frequencies[1:].T)         # (2, K-1)
    phi = np.ones((r, n, k))

    def normals() -> np.ndarray:
        if gens is None:
            return rng0.standard_normal((r, n, 2))  # type: ignore[union-attr]
        return np.stack([g.standard_normal((n, 2)) for g in gens])

    def uniforms() -> np.ndarray:
        if gens is None:
            return rng0.random(r)  # type: ignore[union-attr]
        return np.array([g.random() for g in gens])

    steps = list(range(every - 1, t1, every))
    if not steps or steps[-1] != t1 - 1:
        steps.append(t1 - 1)
    hist_theta = np.empty((len(steps), r, k))
    hist_pos = np.empty((len(steps), r, 2))
    slot = 0

    # x_0 ~ N(μx0 + d_0, Σx0 + Q·dt_0)
    l0s = np.stack([psd_sqrt(px0 + q * rc.dts[0]) for rc in recs])  # (R, 2, 2)
    x = mx0[:, None, :] + disp[0][:, None, :] + np.einsum('rnj,rij->rni', normals(), l0s)
    rows = np.arange(r)[:, None]
    offsets = np.arange(r)[:, None] * n
    inv_n = 1.0 / n
    ramp = np.arange(n) * inv_n
    w = None
    for t in range(t1):
        if t > 0:
            # systematic resampling of every run with one searchsorted (rows offset by their index)
            cum = np.cumsum(w, axis=1)
            cum /= cum[:, -1:]
            pos = uniforms()[:, None] * inv_n + ramp
            if r == 1:
                idx = np.searchsorted(cum[0], pos[0], side='right')[None, :]
            else:
                idx = np.searchsorted((cum + rows).ravel(), (pos + rows).ravel(),
                                      side='right').reshape(r, n) - offsets
            np.minimum(idx, n - 1, out=idx)                         # idx ≥ 0 already
            x = x[:, idx[0]] if r == 1 else x[rows, idx]
            x += disp[t][:, None, :]
            zt = _scale_noise(normals(), lq)
            zt *= sdt[t][:, None, None]
            x += zt
        np.cos(np.matmul(x, freq_t1, out=phi[..., 1:]), out=phi[..., 1:])
        phi[..., 1:] *= 2.0                                         # (R, N, K), φ_0 = 1 stays
        pred = np.matmul(phi, theta[:, :, None])[..., 0]            # (R, N)
        res = ys[t][:, None] - pred
        lw = res * res
        lw *= -0.5 / var[t][:, None]
        lw -= lw.max(axis=1, keepdims=True)
        w = np.exp(lw)
        w /= w.sum(axis=1, keepdims=True)
        if filtered:
            hvec = np.matmul(w[:, None, :], phi)[:, 0, :]           # (R, K)
        else:
            hvec = phi.mean(axis=1)                                 # equal weights after resampling
        v = np.matmul(sig, hvec[:, :, None])[..., 0]                # Σθ H, (R, K)
        s = np.einsum('rk,rk->r', hvec, v) + var[t]
        e = ys[t] - np.einsum('rk,rk->r', hvec, theta)
        theta += v * (e / s)[:, None]
        vs = v / np.sqrt(s)[:, None]
        sig -= vs[:, :, None] * vs[:, None, :]                      # exactly symmetric
        if t == steps[slot]:
            hist_theta[slot] = theta
            hist_pos[slot] = np.matmul(w[:, None, :], x)[:, 0, :]
            slot += 1
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(sig))):
        msg = 'dual BPF-KF produced a non-finite estimate'
        raise EstimatorError(msg)
    out_steps = np.array(steps)
    if not batched:
        return DualBPFKFResult(theta[0], sig[0], hist_theta[:, 0], hist_pos[:, 0], out_steps,
                               time.perf_counter() - t_start)
    return DualBPFKFResult(theta, sig, hist_theta, hist_pos, out_steps,
                           time.perf_counter() - t_start)

"""Rao-Blackwellized particle filter (RBPF) for the Wiener seabed model (docs/model.md §1).

Model (docs/model.md §1 with ``A = I`` and caller-supplied displacements, as in docs/model.md §3)::

    x_t = x_{t-1} + d_t + w_t,   w_t ~ N(0, Q·dt_t)        (planar position, metres)
    y_t = φ(x_t)ᵀθ + v_t,        v_t ~ N(0, σv²)           (depth, metres)

Given the trajectory, ``y`` is linear-Gaussian in θ, so ``p(x̄, θ | ȳ) = p(θ | x̄, ȳ) p(x̄ | ȳ)``:
the position is carried by ``N`` weighted particles ``x⁽ⁱ⁾`` and θ, for each particle, by an exact
Kalman filter ``N(μᵢ, Σᵢ)`` (θ is marginalised analytically; Monte Carlo covers only the two
position dimensions). The x₀ prior ``N(μx0, Σx0)`` is sampled by
:meth:`~RaoBlackwellizedFilter.initial` and applies at the first depth after the first displacement
(usually zero), as in the other filters. Every array of the state carries leading batch axes
(independent runs, each with its own random stream: :mod:`wiener_mapping.filters.streams`).

Time update. :meth:`~RaoBlackwellizedFilter.predict` moves every particle by the displacement and
adds ``Q·dt`` (and ``extra_variance·I``) to a *pending* process-noise covariance ``Pw`` shared by
all particles of a run; the draw of the noise is made at the next measurement update, where the
proposal may use the depth. Until then the reported position covariance includes ``Pw``, so the
moments are those of the predicted cloud.

Measurement update (one depth y), vectorized over the particles:

1. Proposal. ``'bootstrap'``: ``xᵢ' = xᵢ + Pw^{1/2}zᵢ`` (the dynamics alone). ``'linearized'``
   (default): the locally linearized optimal proposal (Doucet, Godsill & Andrieu 2000; the
   FastSLAM 2.0 proposal). With ``ŷᵢ = φ(xᵢ)ᵀμᵢ``, ``gᵢ = ∇ₓφ(xᵢ)ᵀμᵢ``, ``s̄ᵢ = φ(xᵢ)ᵀΣᵢφ(xᵢ) + σv²``
   and ``Sᵢ = gᵢᵀPw gᵢ + s̄ᵢ``, the Gaussian ``N(xᵢ + Pw gᵢ eᵢ/Sᵢ, Pw − Pw gᵢgᵢᵀPw/Sᵢ)`` (``eᵢ = y − ŷᵢ``),
   drawn by conditioning a draw of the dynamics on a perturbed depth (Matheron's rule). With
   ε > 0 the proposal is the mixture ``ρ̃ᵢ·that + (1−ρ̃ᵢ)·dynamics``, ``ρ̃ᵢ`` the inlier
   responsibility under the linearized predictive ``N(ŷᵢ, Sᵢ)``, so an outlier does not drag the
   particles. The bootstrap proposal degenerates when the likelihood is much sharper than the
   dynamics (the thesis's steep seabed with σv² = 0.01: about one surviving particle per step).
   The linearized one costs about 1.7× per particle (two more trigonometric passes and a second
   ``Σᵢφᵢ``) but is the default: at equal CPU time (200 linearized against 400 bootstrap
   particles, multisine input, σw² = 0.01, 3000 steps, 8 runs) it lost the position in 0 against
   4 runs on a medium relief (θₙ ∈ [0.5, 2] m) and in 3 against 5 on the thesis relief.
2. At the drawn positions: ``φᵢ = φ(xᵢ')``, ``ŷᵢ = φᵢᵀμᵢ``, ``vᵢ = Σᵢφᵢ``, ``sᵢ = φᵢᵀvᵢ + σv²``,
   ``eᵢ = y − ŷᵢ``; contaminated likelihood ``ℓᵢ = (1−ε)·N(y; ŷᵢ, sᵢ) + ε/L`` (ε the outlier
   probability, L the outlier span in metres: the outlier density is flat, ``1/L``).
3. Importance weights in log space (normalised with log-sum-exp, so nothing underflows to 0/0):
   ``log wᵢ += log ℓᵢ`` for the bootstrap; for the linearized proposal the exact ratio
   ``p(y|xᵢ')p(xᵢ'|xᵢ)/q(xᵢ')``, which for the linear-Gaussian proposal is
   ``ℓᵢ · ℓ̃ᵢ(pred) / ℓ̃ᵢ(xᵢ')`` with ``ℓ̃ᵢ(pred) = (1−ε)N(y; ŷᵢ, Sᵢ) + ε/L`` and
   ``ℓ̃ᵢ(x') = (1−ε)N(y; ŷᵢ + gᵢᵀ(xᵢ' − xᵢ), s̄ᵢ) + ε/L`` (linearization at the pre-draw point). The
   weights are exact whatever the quality of the linearization: it only sets the efficiency.
4. θ update with the inlier responsibility ``ρᵢ = (1−ε)N(y; ŷᵢ, sᵢ)/ℓᵢ`` and ``kᵢ = vᵢ/sᵢ``::

       μᵢ += ρᵢ kᵢ eᵢ
       Σᵢ −= ρᵢ kᵢ sᵢ kᵢᵀ − ρᵢ(1−ρᵢ)(kᵢeᵢ)(kᵢeᵢ)ᵀ  =  cᵢ vᵢvᵢᵀ,
       cᵢ = (ρᵢ/sᵢ)(1 − (1−ρᵢ) eᵢ²/sᵢ)

   With ε = 0 (ρ = 1) this is the exact Kalman update.
5. Effective sample size ``ESS = 1/Σwᵢ²``; when ``ESS < resample_threshold·N``, systematic
   resampling (one uniform, ``N`` evenly spaced positions on the weight CDF, one ``searchsorted``)
   copies ``xᵢ, μᵢ, Σᵢ`` of the ancestors and resets the weights to ``1/N``. Each particle is
   copied ``⌊Nwᵢ⌋`` or ``⌈Nwᵢ⌉`` times.

The reported estimate (:meth:`RaoBlackwellizedFilter.summary`) is the Gaussian summary of the
mixture: ``θ̄ = Σwᵢμᵢ``, ``Σθ = Σwᵢ(Σᵢ + (μᵢ−θ̄)(μᵢ−θ̄)ᵀ)``, ``x̄ = Σwᵢxᵢ``,
``P = Σwᵢ(xᵢ−x̄)(xᵢ−x̄)ᵀ + Pw + 10⁻¹² m²·I`` and ``Pxθ = Σwᵢ(xᵢ−x̄)(μᵢ−θ̄)ᵀ``.

The innovation reported by :meth:`RaoBlackwellizedFilter.update` is that of the inlier predictive
mixture ``Σwᵢ N(ŷᵢ, sᵢ)`` before the update: ``e = y − Σwᵢŷᵢ``, ``s = Σwᵢ(sᵢ + (ŷᵢ − Σwⱼŷⱼ)²)``,
so ``e/√s`` is a normalized innovation comparable with the moment filters'; the optional gate
tests it. For the bootstrap proposal the ``ŷᵢ, sᵢ`` are those at the drawn positions; for the
linearized one they are ``ŷᵢ`` and ``Sᵢ`` (first order in the pending noise, like docs/model.md §8).
A gated depth leaves the state as it was (the linearized proposal gates before its draw, the
bootstrap one after; either way the returned state is the input state).

Approximations, stated so that they can be measured:

* **Moment matching.** With ε > 0 the exact per-particle posterior of θ is a two-component mixture
  (the Kalman posterior with weight ρᵢ, the unchanged prior with 1−ρᵢ); step 4 replaces it by the
  Gaussian with the same mean and covariance (assumed-density filtering). The particle weights
  use the exact contaminated likelihood. Exact for ε = 0.
* **Flat outlier density.** ``ε/L`` is a constant, not a proper density of y; it only sets the
  innovation at which a depth stops counting (about ``√(2 ln((1−ε)L/(ε√(2πs))))`` standard
  deviations: 4.6σ for the defaults and s = 0.01 m²).
* **No particle jitter.** With ``Q = 0`` duplicated particles stay duplicates.
* **Finite N.** The mixture moments carry Monte Carlo error of order ``1/√ESS``; a multimodal
  position posterior (e.g. one period of a periodic seabed away, docs/model.md §7) is summarised by one
  Gaussian. θ is static, so the per-particle sufficient statistics depend on whole paths and
  resampling thins the early path history (path degeneracy): early position errors are frozen
  into every surviving particle's θ, which later data can no longer undo. Measured: with 200
  particles θ learns well on a mild relief (θₙ ∈ [0.2, 0.8] m) but not on the thesis relief
  (θ ∈ [2, 8]¹¹, σv² = 0.01), where the error stays near the prior's; on a lawnmower survey with
  dead-reckoning drift one seed that 200 particles lose is tracked with 1000.

Positive definiteness of Σᵢ: ``cᵢ ≤ ρᵢ/sᵢ ≤ 1/sᵢ`` holds by construction (``(1−ρᵢ)eᵢ²/sᵢ ≥ 0``),
so ``Σᵢ − cᵢvᵢvᵢᵀ ⪰ Σᵢ − vᵢvᵢᵀ/sᵢ = (Σᵢ⁻¹ + φᵢφᵢᵀ/σv²)⁻¹ ≻ 0`` in exact arithmetic, and along φᵢ the
new variance is at least ``φᵢᵀΣᵢφᵢ·σv²/sᵢ``: no cancellation beyond the factor ``sᵢ/σv²``.
The downdate is written as ``Σᵢ −= sign(cᵢ)·aᵢaᵢᵀ`` with ``aᵢ = √|cᵢ|·vᵢ``, whose entries
``aᵢₘ·(±aᵢₙ)`` are exactly symmetric in floating point. A Joseph-form update would cost a K×K
matrix product per particle (several times this filter's whole step) to guard against a rounding
loss that the bound above keeps at ``O(ε_mach·sᵢ/σv²)`` relative; the tests check positive
definiteness of every Σᵢ over long runs instead.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import ClassVar

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.points import SequentialPoints
from wiener_mapping.filters.base import FilterPrior, Gaussian, UpdateInfo, check_prior, readonly
from wiener_mapping.filters.inputs import (check_depth, check_displacement, check_extra_variance,
                                           check_step, check_variance, column)
from wiener_mapping.filters.streams import generators, initial_streams, snapshot
from wiener_mapping.models.base import MapModel, check_model
from wiener_mapping.smc.particle_filter import psd_sqrt
from wiener_mapping.smc.resampling import normalize_log_weights, systematic_indices
from wiener_mapping.validation import as_count, as_covariance, as_fraction, as_positive

#: Default width L (metres) of the flat outlier density ``1/L`` of the contaminated likelihood:
#: a ping that is an outlier is taken to land anywhere in a 100 m window (the thesis seabed swings
#: over about ±100 m, docs/model.md §7; a survey's sonar window is of that order).
DEFAULT_OUTLIER_SPAN = 100.0

#: Floor (m²) added to the diagonal of the reported position covariance, so that a collapsed
#: cloud (all particles at one point, e.g. ``x0_cov = 0`` at the first update) still reports a
#: positive-definite covariance. Far below any position uncertainty of interest (1 µm std).
POSITION_COV_FLOOR = 1e-12

#: Proposals accepted by :class:`RaoBlackwellizedFilter` (module docstring, step 1).
PROPOSALS = ('linearized', 'bootstrap')

_LOG_2PI = math.log(2.0 * math.pi)

#: The pending noise of one run right after an update (shared: state arrays are read-only).
_NO_PENDING = np.zeros((2, 2))
_NO_PENDING.setflags(write=False)


def _probability(value: object, name: str) -> float:
    """A probability in [0, 1)."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        x = math.nan
    if not 0.0 <= x < 1.0:
        msg = f'{name}: expected a probability in [0, 1), got {value!r}'
        raise ValidationError(msg)
    return x


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``Σ_i a_i b_i`` over the last axis, row by row with the 1-D product, so that a run's
    figures do not depend on the batch it is in (``a @ b`` for one run)."""
    if a.ndim == 1:
        return a @ b
    a2, b2 = a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1])
    return np.array([x @ y for x, y in zip(a2, b2)]).reshape(a.shape[:-1])


def _per_run(rows: list[np.ndarray], batch_shape: tuple[int, ...]) -> np.ndarray:
    """Stack per-run draws (flat batch order) into ``(*batch_shape, …)``."""
    if not batch_shape:
        return rows[0]
    return np.stack(rows).reshape(*batch_shape, *rows[0].shape)


@dataclass(frozen=True, eq=False, slots=True)
class RbpfState:
    """State of a :class:`RaoBlackwellizedFilter` (read-only arrays; ``...`` = batch axes).

    Attributes:
        positions: ``(..., N, 2)`` particle positions (m; the pending noise not drawn yet).
        theta: ``(..., N, K)`` per-particle θ means μᵢ (m).
        theta_cov: ``(..., N, K, K)`` per-particle θ covariances Σᵢ (m²).
        log_weights: ``(..., N)`` normalized log-weights.
        weights: ``(..., N)`` normalized weights.
        pending: ``(..., 2, 2)`` process-noise covariance ``Pw`` (m²) added since the last
            update, not drawn yet.
        rng: ``(...)`` object array: each run's bit-generator state (:mod:`~wiener_mapping.filters.streams`).
        resamples: ``(...)`` resamplings so far (int).
    """

    positions: np.ndarray
    theta: np.ndarray
    theta_cov: np.ndarray
    log_weights: np.ndarray
    weights: np.ndarray
    pending: np.ndarray
    rng: np.ndarray
    resamples: np.ndarray

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch axes (``()`` for one run)."""
        return self.weights.shape[:-1]

    @property
    def particles(self) -> int:
        """Number of particles N."""
        return int(self.weights.shape[-1])

    @property
    def effective_sample_size(self) -> float | np.ndarray:
        """``ESS = 1/Σwᵢ²`` per run (N right after a resampling)."""
        return 1.0 / _rowdot(self.weights, self.weights)


class RaoBlackwellizedFilter(SequentialPoints):
    """Rao-Blackwellized particle filter: particles for x, an exact Kalman filter on θ per particle.

    See the module docstring for the algorithm and its approximations.

    Args:
        model: the map model (K features, docs/model.md §1).
        process_noise: density ``Q`` in m²/s; a step of ``dt`` seconds adds ``N(0, Q·dt)``.
        measurement_variance: default σv² in m² (an update may pass its own).
        particles: number of particles N per run (≥ 1).
        resample_threshold: resample when ``ESS < resample_threshold·N`` (0 never, in [0, 1]).
        outlier_probability: ε in [0, 1), the prior probability that a depth is an outlier
            (0: the plain Gaussian likelihood and the exact Kalman update).
        outlier_span: L in metres; the outlier density is ``1/L``.
        seed: non-negative integer seed of the random streams when :meth:`initial` gets no
            ``rng``; the same seed gives bit-identical results.
        gate: optional innovation gate in standard deviations of the predictive mixture; a depth
            with ``|e| > gate·√s`` is rejected (``accepted = False``) and changes nothing.
        proposal: ``'linearized'`` (locally linearized optimal proposal) or ``'bootstrap'``
            (the dynamics); module docstring, step 1.
    """

    name: ClassVar[str] = 'rbpf'
    stochastic: ClassVar[bool] = True

    def __init__(self, model: MapModel, process_noise: object, measurement_variance: float, *,
                 particles: int = 200, resample_threshold: float = 0.5,
                 outlier_probability: float = 0.01, outlier_span: float = DEFAULT_OUTLIER_SPAN,
                 seed: int = 0, gate: float | None = None,
                 proposal: str = 'linearized') -> None:
        self.model = check_model(model)
        self.process_noise = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
        readonly(self.process_noise)
        self.measurement_variance = as_positive(measurement_variance, 'measurement_variance')
        self.particles = as_count(particles, 'particles')
        self.resample_threshold = as_fraction(resample_threshold, 'resample_threshold')
        self.outlier_probability = _probability(outlier_probability, 'outlier_probability')
        self.outlier_span = as_positive(outlier_span, 'outlier_span')
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            msg = f'seed: expected a non-negative integer, got {seed!r}'
            raise ValidationError(msg)
        self.seed = int(seed)
        self.gate = None if gate is None else as_positive(gate, 'gate')
        if proposal not in PROPOSALS:
            msg = f'proposal: expected one of {", ".join(PROPOSALS)}, got {proposal!r}'
            raise ValidationError(msg)
        self.proposal = proposal
        eps = self.outlier_probability
        self._robust = eps > 0.0
        # log ε/L − log((1−ε)/√(2π)): the outlier density relative to the inlier normalising
        # constant, which is dropped (it is common to all particles, so the weights lose nothing)
        self._c_out = (math.log(eps / self.outlier_span) - math.log1p(-eps) + 0.5 * _LOG_2PI
                       if self._robust else -math.inf)

    def initial(self, prior: FilterPrior, batch_shape: tuple[int, ...] = (), *,
                rng: object = None) -> RbpfState:
        """Draw the x₀ cloud ``xᵢ ~ N(μx0, Σx0)`` per run (uniform weights, θ prior per particle).

        ``rng`` selects the random streams (:func:`~wiener_mapping.filters.streams.initial_streams`:
        None uses the filter's ``seed``); the generators passed are not advanced.
        """
        th, sig, mx, px = check_prior(prior, self.model.size, batch_shape)
        bs = th.shape[:-1]
        n, k = self.particles, self.model.size
        gens = generators(initial_streams(rng, bs, self.seed))
        flat_m, flat_p = mx.reshape(-1, 2), px.reshape(-1, 2, 2)
        x = _per_run([flat_m[i] + g.standard_normal((n, 2)) @ psd_sqrt(flat_p[i]).T
                      for i, g in enumerate(gens)], bs)
        mu = np.broadcast_to(th[..., None, :], (*bs, n, k)).copy()
        cov = np.broadcast_to(sig[..., None, :, :], (*bs, n, k, k))   # shared until updated
        logw = np.full((*bs, n), -math.log(n))
        w = np.full((*bs, n), 1.0 / n)
        pending = np.zeros((*bs, 2, 2))
        resamples = np.zeros(bs, dtype=np.int64)
        readonly(x, mu, logw, w, pending, resamples)
        return RbpfState(x, mu, cov, logw, w, pending, snapshot(gens, bs), resamples)

    def summary(self, state: RbpfState) -> Gaussian:
        """The Gaussian summary of the mixture (module docstring): ``θ̄ = Σwᵢμᵢ``,
        ``Σθ = Σwᵢ(Σᵢ + (μᵢ−θ̄)(μᵢ−θ̄)ᵀ)``, ``x̄ = Σwᵢxᵢ``, ``P = Σwᵢ(xᵢ−x̄)(xᵢ−x̄)ᵀ + Pw +
        10⁻¹² m²·I`` and ``Pxθ = Σwᵢ(xᵢ−x̄)(μᵢ−θ̄)ᵀ``; every covariance exactly symmetric."""
        w, x, mu, sig = state.weights, state.positions, state.theta, state.theta_cov
        n, k = state.particles, self.model.size
        wr = w[..., None, :]                                            # (..., 1, N)
        xbar = (wr @ x)[..., 0, :]
        tbar = (wr @ mu)[..., 0, :]
        dx = x - xbar[..., None, :]
        dmu = mu - tbar[..., None, :]
        wdx = np.swapaxes(dx, -1, -2) * wr                              # (..., 2, N)
        p = wdx @ dx
        p = 0.5 * (p + np.swapaxes(p, -1, -2)) + state.pending
        p[..., 0, 0] += POSITION_COV_FLOOR
        p[..., 1, 1] += POSITION_COV_FLOOR
        within = (wr @ sig.reshape(*sig.shape[:-2], k * k))[..., 0, :].reshape(*w.shape[:-1], k, k)
        c = within + (np.swapaxes(dmu, -1, -2) * wr) @ dmu
        c = 0.5 * (c + np.swapaxes(c, -1, -2))
        cross = wdx @ dmu
        del n
        readonly(xbar, p, tbar, c, cross)
        return Gaussian(xbar, p, tbar, c, cross)

    def predict(self, state: RbpfState, displacement: object, dt: object,
                extra_variance: object = 0.0) -> RbpfState:
        """Time update: every particle moves by ``displacement`` (m); ``Q·dt + extra_variance·I``
        (m²) is added to the pending noise, drawn at the next update (module docstring)."""
        bs = state.batch_shape
        d = check_displacement(displacement, bs)
        dt = check_step(dt, bs)
        extra = check_extra_variance(extra_variance, bs)
        x = state.positions + d[..., None, :]
        q = self.process_noise * dt if isinstance(dt, float) else (
            self.process_noise * dt[..., None, None])
        pending = state.pending + q
        if not isinstance(extra, float) or extra:
            pending = pending + column(column(extra)) * np.eye(2)
        readonly(x, pending)
        return RbpfState(x, state.theta, state.theta_cov, state.log_weights, state.weights,
                         pending, state.rng, state.resamples)

    def update(self, state: RbpfState, depth: object,
               variance: object | None = None) -> tuple[RbpfState, UpdateInfo]:
        """Measurement update with depth y (m) and σv² (m², default: the filter's).

        Returns the new state and the innovation and variance of the inlier predictive mixture
        (module docstring); a gated run keeps its state unchanged.
        """
        bs = state.batch_shape
        y = check_depth(depth, bs)
        r = check_variance(variance, self.measurement_variance, bs)
        yc, rc = column(y), column(r)
        x, mu, sig = state.positions, state.theta, state.theta_cov
        lt, noisy = _pending_factor(state.pending)
        gens = generators(state.rng)
        flat_noisy = np.reshape(noisy, -1)
        log_ratio = None
        innov = var = None
        ok = np.ones(bs, dtype=bool)
        if not flat_noisy.any():
            xnew = x
        elif self.proposal == 'bootstrap':
            z = self._normals(gens, flat_noisy, bs)
            xnew = np.matmul(z[..., :2], lt)
            xnew += x
        else:
            innov, var, ok, xnew, log_ratio = self._propose(state, gens, flat_noisy, y, yc, rc,
                                                            lt)
            if not ok.any():
                return state, UpdateInfo(innov, var, ok)
        phi = self.model.features(xnew, check=False)
        v = np.einsum('...ij,...j->...i', sig, phi)                     # Σᵢφᵢ
        s = np.einsum('...i,...i->...', phi, v)
        s += rc                                                         # sᵢ
        yhat = np.einsum('...i,...i->...', phi, mu)                     # ŷᵢ
        if log_ratio is None:
            ey, var = self._predictive(state.weights, yhat, s)
            innov = y - ey
            if self.gate is not None:
                ok = np.abs(innov) <= self.gate * np.sqrt(var)
                if not ok.any():
                    return state, UpdateInfo(innov, var, ok)
        e = np.subtract(yc, yhat, out=yhat)
        ll, ll_in, q = self._loglik(e, s)
        inv_s = 1.0 / s
        if self._robust:
            rho = ll_in - ll
            np.exp(rho, out=rho)                                        # ρᵢ
            gain = rho * inv_s                                          # ρᵢ/sᵢ
            c = 1.0 - rho
            c *= q
            np.subtract(1.0, c, out=c)
            c *= gain                                                   # (ρᵢ/sᵢ)(1 − (1−ρᵢ)eᵢ²/sᵢ)
            gain *= e
        else:
            c = inv_s
            gain = e * inv_s
        # the weights: log wᵢ += log ℓᵢ (+ the proposal ratio), normalized by log-sum-exp
        logw = state.log_weights + ll
        if log_ratio is not None:
            logw += log_ratio
        logw, w = normalize_log_weights(logw)
        # θ: μᵢ += ρᵢkᵢeᵢ;  Σᵢ −= cᵢvᵢvᵢᵀ as ±aᵢaᵢᵀ (exactly symmetric), aᵢ = √|cᵢ| vᵢ
        mu2 = mu + gain[..., None] * v
        a = np.sqrt(np.abs(c))
        b = np.copysign(a, c) if self._robust else a
        sig2 = np.einsum('...ni,...nj->...nij', v * a[..., None], v * b[..., None])
        np.subtract(sig, sig2, out=sig2)    # into the product's buffer: one (…, N, K, K) array
        resamples = state.resamples
        if self.resample_threshold > 0.0:
            due = np.reshape(1.0 / _rowdot(w, w) < self.resample_threshold * self.particles, -1)
            if due.any():
                xnew, mu2, sig2, logw, w = self._resample(gens, due, bs, xnew, mu2, sig2, logw, w)
                resamples = np.array(resamples + due.reshape(bs))
        pending = _NO_PENDING if not bs else np.zeros(state.pending.shape)
        new = RbpfState(xnew, mu2, sig2, logw, w, pending, snapshot(gens, bs), resamples)
        if not ok.all():
            new = _where_runs(ok, new, state)
        readonly(new.positions, new.theta, new.theta_cov, new.log_weights, new.weights,
                 new.pending, new.resamples)
        return new, UpdateInfo(innov, var, ok)

    def resample(self, state: RbpfState) -> tuple[RbpfState, np.ndarray]:
        """Systematic resampling of every run now, whatever its ESS; returns the new state and
        the ``(..., N)`` ancestor indices.

        One uniform ``u`` per run: the positions ``(j + u)/N`` on the weight CDF pick the
        ancestors, so particle i is copied ``⌊Nwᵢ⌋`` or ``⌈Nwᵢ⌉`` times; a zero-weight particle
        never is.
        """
        bs = state.batch_shape
        gens = generators(state.rng)
        due = np.ones(max(1, int(np.prod(bs))), dtype=bool)
        u = np.array([g.random() for g in gens])
        idx = systematic_indices(state.weights.reshape(-1, state.particles), u)
        x, mu, sig, logw, w = self._take(idx, due, bs, state.positions, state.theta,
                                         state.theta_cov, state.log_weights, state.weights)
        resamples = np.array(state.resamples + 1)
        readonly(x, mu, sig, logw, w, resamples)
        new = RbpfState(x, mu, sig, logw, w, state.pending, snapshot(gens, bs), resamples)
        return new, idx.reshape(*bs, state.particles)

    def _normals(self, gens: list[np.random.Generator], noisy: np.ndarray,
                 bs: tuple[int, ...]) -> np.ndarray:
        """``(..., N, 3)`` standard normals, drawn only for the runs with pending noise."""
        n = self.particles
        zero = np.zeros((n, 3))
        return _per_run([g.standard_normal((n, 3)) if d else zero
                         for g, d in zip(gens, noisy)], bs)

    def _resample(self, gens: list[np.random.Generator], due: np.ndarray, bs: tuple[int, ...],
                  *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        """Systematic resampling of the runs ``due`` (flat order): one uniform each."""
        n = self.particles
        w = arrays[-1]
        rows = np.flatnonzero(due)
        u = np.array([gens[i].random() for i in rows])
        idx = np.tile(np.arange(n), (due.shape[0], 1))
        idx[rows] = systematic_indices(w.reshape(-1, n)[rows], u)
        return self._take(idx, due, bs, *arrays)

    def _take(self, idx: np.ndarray, due: np.ndarray, bs: tuple[int, ...],
              x: np.ndarray, mu: np.ndarray, sig: np.ndarray, logw: np.ndarray,
              w: np.ndarray) -> tuple[np.ndarray, ...]:
        """The particles ``idx`` ``(R, N)`` of the runs ``due``, uniform weights there."""
        n = self.particles
        out = []
        for arr in (x, mu, sig):
            # mode='clip' (the indices are valid): 'raise' buffers the copy, three times slower
            if not bs:
                out.append(np.take(arr, idx[0], axis=0, mode='clip'))
                continue
            flat = np.array(arr.reshape(-1, *arr.shape[len(bs):]))
            for r in np.flatnonzero(due):
                flat[r] = np.take(flat[r], idx[r], axis=0, mode='clip')
            out.append(flat.reshape(arr.shape))
        if not bs:
            return out[0], out[1], out[2], np.full(n, -math.log(n)), np.full(n, 1.0 / n)
        logw = np.array(logw)
        w = np.array(w)
        logw[due.reshape(bs)] = -math.log(n)
        w[due.reshape(bs)] = 1.0 / n
        return out[0], out[1], out[2], logw, w

    def _loglik(self, e: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per particle ``log[(1−ε)N(e; 0, s) + ε/L]``, its inlier part and ``e²/s``.

        Both logs are up to the same constant ``−log((1−ε)/√(2π))`` (cancels in the weights).
        """
        q = e * e
        q /= s
        ll_in = np.log(s)
        ll_in += q
        ll_in *= -0.5
        if not self._robust:
            return ll_in, ll_in, q
        return np.logaddexp(ll_in, self._c_out), ll_in, q

    @staticmethod
    def _predictive(w: np.ndarray, yhat: np.ndarray, s: np.ndarray) -> tuple[object, object]:
        """Mean and variance of the mixture ``Σwᵢ N(ŷᵢ, sᵢ)`` per run."""
        ey = _rowdot(w, yhat)
        dev = yhat - column(ey)
        dev *= dev
        dev += s
        return ey, _rowdot(w, dev)

    def _propose(self, state: RbpfState, gens: list[np.random.Generator], noisy: np.ndarray,
                 y: float | np.ndarray, yc: np.ndarray, rc: np.ndarray, lt: np.ndarray
                 ) -> tuple[object, object, np.ndarray, np.ndarray, np.ndarray]:
        """Draw from the linearized optimal proposal (module docstring, steps 1 and 3).

        Returns the innovation and variance of the linearized predictive mixture, the gate's
        verdict per run, the drawn positions and ``log ℓ̃(pred) − log ℓ̃(x')``. Only runs with
        pending noise that pass the gate draw random numbers.
        """
        x, mu, sig = state.positions, state.theta, state.theta_cov
        bs = state.batch_shape
        phi = self.model.features(x, check=False)
        g = self.model.gradient(mu, x, check=False)                     # gᵢ = ∇ₓφ(xᵢ)ᵀμᵢ
        v = np.einsum('...ij,...j->...i', sig, phi)
        sbar = np.einsum('...i,...i->...', phi, v)
        sbar += rc                                                      # s̄ᵢ
        yhat = np.einsum('...i,...i->...', phi, mu)
        pw = state.pending
        pg = np.matmul(g, pw)                                           # Pw gᵢ
        big_s = np.einsum('...i,...i->...', g, pg)
        big_s += sbar                                                   # Sᵢ = gᵢᵀPw gᵢ + s̄ᵢ
        ey, var = self._predictive(state.weights, yhat, big_s)
        innov = y - ey
        if self.gate is not None:
            ok = np.abs(innov) <= self.gate * np.sqrt(var)
        else:
            ok = np.ones(bs, dtype=bool)
        draw = noisy & np.reshape(ok, -1)
        e = np.subtract(yc, yhat, out=yhat)
        ll_pred, ll_pred_in, _ = self._loglik(e, big_s)
        # Matheron's rule: condition a draw of the dynamics on a perturbed depth
        z = self._normals(gens, draw, bs)
        delta = np.matmul(z[..., :2], lt)                               # δᵢ ~ N(0, Pw)
        k_e = np.einsum('...i,...i->...', g, delta)
        np.subtract(e, k_e, out=k_e)
        k_e -= np.sqrt(sbar) * z[..., 2]
        k_e /= big_s                                                    # (y − ỹᵢ)/Sᵢ
        if self._robust:                                                # mixture: ρ̃ᵢ·optimal + dynamics
            rho_t = np.exp(ll_pred_in - ll_pred)
            n = self.particles
            u = _per_run([gens[i].random(n) if d else np.zeros(n)
                          for i, d in enumerate(draw)], bs)
            k_e *= u < rho_t
        delta += pg * k_e[..., None]
        e -= np.einsum('...i,...i->...', g, delta)                      # y − ŷᵢ − gᵢᵀ(xᵢ' − xᵢ)
        ll_lin, _, _ = self._loglik(e, sbar)
        ll_pred -= ll_lin
        return innov, var, ok, np.add(x, delta), ll_pred


def _pending_factor(pending: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Lᵀ, noisy)``: the upper factor with ``LLᵀ = Pw`` per run (closed-form 2×2 Cholesky,
    PSD-safe; zero where ``Pw = 0``) and whether a run has pending noise at all."""
    if pending.ndim == 2:
        # one run: the same formulas on floats (a dozen ufunc calls on 0-d arrays cost more)
        (fxx, fxy), (_, fyy) = pending.tolist()
        f11 = math.sqrt(max(fxx, 0.0))
        f21 = fxy / f11 if f11 > 0.0 else 0.0
        upper = np.array(((f11, f21), (0.0, math.sqrt(max(fyy - f21 * f21, 0.0)))))
        return upper, np.bool_(fxx > 0.0 or fyy > 0.0)
    pxx, pxy, pyy = pending[..., 0, 0], pending[..., 0, 1], pending[..., 1, 1]
    noisy = (pxx > 0.0) | (pyy > 0.0)
    l11 = np.sqrt(np.maximum(pxx, 0.0))
    l21 = np.divide(pxy, l11, out=np.zeros_like(pxy), where=l11 > 0.0)
    lt = np.zeros(pending.shape)
    lt[..., 0, 0] = l11
    lt[..., 0, 1] = l21
    lt[..., 1, 1] = np.sqrt(np.maximum(pyy - l21 * l21, 0.0))
    return lt, noisy


def _where_runs(ok: np.ndarray, new: RbpfState, old: RbpfState) -> RbpfState:
    """Per run: ``new`` where ``ok``, else ``old`` (a gated run keeps its whole state)."""
    def pick(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        mask = ok.reshape(ok.shape + (1,) * (a.ndim - ok.ndim))
        return np.where(mask, a, b)
    rng = np.where(ok, new.rng, old.rng)
    rng.flags.writeable = False
    return RbpfState(pick(new.positions, old.positions), pick(new.theta, old.theta),
                     pick(new.theta_cov, old.theta_cov), pick(new.log_weights, old.log_weights),
                     pick(new.weights, old.weights), pick(new.pending, old.pending), rng,
                     pick(new.resamples, old.resamples))

"""Rao-Blackwellized particle filter (RBPF) for the Wiener seabed model (docs/model.md §1).

Model (docs/model.md §1 with ``A = I`` and caller-supplied displacements, as in docs/model.md §3)::

    x_t = x_{t-1} + d_t + w_t,   w_t ~ N(0, Q·dt_t)        (planar position, metres)
    y_t = φ(x_t)ᵀθ + v_t,        v_t ~ N(0, σv²)           (depth, metres)

Given the trajectory, ``y`` is linear-Gaussian in θ, so ``p(x̄, θ | ȳ) = p(θ | x̄, ȳ) p(x̄ | ȳ)``:
the position is carried by ``N`` weighted particles ``x⁽ⁱ⁾`` and θ, for each particle, by an exact
Kalman filter ``N(μᵢ, Σᵢ)`` (θ is marginalised analytically; Monte Carlo covers only the two
position dimensions). The x₀ prior ``N(μx0, Σx0)`` is sampled at construction and applies at the
first depth after the first displacement (usually zero), as in the other filters.

Time update. :meth:`~RaoBlackwellizedFilter.predict` moves every particle by the displacement and
adds ``Q·dt`` to a *pending* process-noise covariance ``Pw`` shared by all particles
(:meth:`~RaoBlackwellizedFilter.inflate_position` adds ``variance·I`` to it); the draw of the noise
is made at the next measurement update, where the proposal may use the depth. Until then the
reported position covariance includes ``Pw``, so the moments are those of the predicted cloud.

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

The reported estimate (:attr:`RaoBlackwellizedFilter.state`) is the Gaussian summary of the
mixture: ``θ̄ = Σwᵢμᵢ``, ``Σθ = Σwᵢ(Σᵢ + (μᵢ−θ̄)(μᵢ−θ̄)ᵀ)``, ``x̄ = Σwᵢxᵢ``,
``P = Σwᵢ(xᵢ−x̄)(xᵢ−x̄)ᵀ + Pw + 10⁻¹² m²·I`` and ``Pxθ = Σwᵢ(xᵢ−x̄)(μᵢ−θ̄)ᵀ``.

The innovation reported by :meth:`RaoBlackwellizedFilter.update` is that of the inlier predictive
mixture ``Σwᵢ N(ŷᵢ, sᵢ)`` before the update: ``e = y − Σwᵢŷᵢ``, ``s = Σwᵢ(sᵢ + (ŷᵢ − Σwⱼŷⱼ)²)``,
so ``e/√s`` is a normalized innovation comparable with the moment filters'; the optional gate
tests it. For the bootstrap proposal the ``ŷᵢ, sᵢ`` are those at the drawn positions; for the
linearized one they are ``ŷᵢ`` and ``Sᵢ`` (first order in the pending noise, like docs/model.md §8).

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
from typing import Any

import numpy as np

from wiener_mapping.smc.baselines import psd_sqrt
from wiener_mapping.models.fourier import FourierBasis, check_basis
from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.thesis import (FilterState, UpdateInfo, depth_and_variance, displacement2,
                                         step_length)
from wiener_mapping.validation import (as_count, as_covariance, as_float_array, as_fraction,
                                       as_positive)

#: Default width L (metres) of the flat outlier density ``1/L`` of the contaminated likelihood:
#: a ping that is an outlier is taken to land anywhere in a 100 m window (the thesis seabed swings
#: over about ±100 m, docs/model.md §7; a survey's sonar window is of that order).
DEFAULT_OUTLIER_SPAN = 100.0

#: Floor (m²) added to the diagonal of the reported position covariance, so that a collapsed
#: cloud (all particles at one point, e.g. ``x0_cov = 0`` at the first update) still reports a
#: positive-definite covariance. Far below any position uncertainty of interest (1 µm std).
POSITION_COV_FLOOR = 1e-12

_LOG_2PI = math.log(2.0 * math.pi)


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


#: Proposals accepted by :class:`RaoBlackwellizedFilter` (module docstring, step 1).
PROPOSALS = ('linearized', 'bootstrap')


@dataclass(frozen=True, eq=False)
class RbpfCheckpoint:
    """Opaque snapshot of a :class:`RaoBlackwellizedFilter` (every particle array, the weights,
    the pending process noise, the random generator's state and the counters); pass it to
    :meth:`RaoBlackwellizedFilter.restore`.
    """

    positions: np.ndarray
    theta: np.ndarray
    theta_cov: np.ndarray
    log_weights: np.ndarray
    weights: np.ndarray
    pending: tuple[float, float, float]
    rng_state: dict[str, Any]
    steps: int
    time: float
    resamples: int


class RaoBlackwellizedFilter:
    """Rao-Blackwellized particle filter: particles for x, an exact Kalman filter on θ per particle.

    Same API as :class:`~wiener_mapping.filters.joint.JointPointFilter` for a single run (no batch
    axis); see the module docstring for the algorithm and its approximations.

    Args:
        basis: Seabed basis with K terms (docs/model.md §1).
        theta_mean: ``(K,)`` prior mean of θ.
        theta_cov: ``K×K`` prior covariance of θ (positive definite).
        x0_mean: ``(2,)`` prior mean of the first position (metres).
        x0_cov: ``2×2`` prior covariance of that position (scalar or diagonal accepted; may be 0).
        process_noise: density ``Q`` in m²/s; a step of ``dt`` seconds adds ``N(0, Q·dt)``.
        measurement_variance: default σv² in m² (an update may pass its own).
        particles: number of particles N (≥ 1).
        resample_threshold: resample when ``ESS < resample_threshold·N`` (0 never, in [0, 1]).
        outlier_probability: ε in [0, 1), the prior probability that a depth is an outlier
            (0: the plain Gaussian likelihood and the exact Kalman update).
        outlier_span: L in metres; the outlier density is ``1/L``.
        seed: non-negative integer seed of ``numpy.random.default_rng``; the same seed gives
            bit-identical results.
        gate: optional innovation gate in standard deviations of the predictive mixture; a depth
            with ``|e| > gate·√s`` is rejected (``accepted = False``) and changes nothing but the
            step count (the pending process noise stays pending).
        proposal: ``'linearized'`` (locally linearized optimal proposal) or ``'bootstrap'``
            (the dynamics); module docstring, step 1.
    """

    def __init__(self, basis: FourierBasis, theta_mean: object, theta_cov: object,
                 x0_mean: object, x0_cov: object, process_noise: object,
                 measurement_variance: float, *, particles: int = 200,
                 resample_threshold: float = 0.5, outlier_probability: float = 0.01,
                 outlier_span: float = DEFAULT_OUTLIER_SPAN, seed: int = 0,
                 gate: float | None = None, proposal: str = 'linearized') -> None:
        self.basis = check_basis(basis)
        k = basis.size
        self._k = k
        th = as_float_array(theta_mean, 'theta_mean', shape=(k,))
        sig = as_covariance(theta_cov, 'theta_cov', k, allow_scalar=False)
        mx = as_float_array(x0_mean, 'x0_mean', shape=(2,))
        px = as_covariance(x0_cov, 'x0_cov', 2, allow_singular=True)
        self.process_noise = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
        self.measurement_variance = as_positive(measurement_variance, 'measurement_variance')
        n = as_count(particles, 'particles')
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
        self._n = n
        self._rng = np.random.default_rng(self.seed)
        f1 = basis.frequencies[1:]
        self._grad_f = np.ascontiguousarray(-2.0 * f1)                   # ∂φₙ/∂x = −2 sin(fₙ·x) fₙ
        self._f1t = np.ascontiguousarray(f1.T)                           # (2, K-1)
        q = self.process_noise
        self._q3 = (float(q[0, 0]), float(q[0, 1]), float(q[1, 1]))
        self._pending = [0.0, 0.0, 0.0]              # Pw = (pxx, pxy, pyy), not yet drawn
        eps = self.outlier_probability
        self._robust = eps > 0.0
        # log ε/L − log((1−ε)/√(2π)): the outlier density relative to the inlier normalising
        # constant, which is dropped (it is common to all particles, so the weights lose nothing)
        self._c_out = (math.log(eps / self.outlier_span) - math.log1p(-eps) + 0.5 * _LOG_2PI
                       if self._robust else -math.inf)
        # particle arrays and persistent work buffers (each step reuses them)
        self._x = np.empty((n, 2))
        self._mu = np.empty((n, k))
        self._sig = np.empty((n, k, k))
        self._spare = (np.empty((n, 2)), np.empty((n, k)), np.empty((n, k, k)))
        self._xnew = np.empty((n, 2))
        self._logw = np.full(n, -math.log(n))
        self._w = np.full(n, 1.0 / n)
        self._z = np.empty((n, 3))
        self._u = np.empty(n)
        self._delta = np.empty((n, 2))
        self._g = np.empty((n, 2))
        self._pg = np.empty((n, 2))
        self._pw = np.zeros((2, 2))
        self._lt = np.zeros((2, 2))
        self._ticks = np.arange(n, dtype=float)
        self._cum = np.empty(n)
        self._arg = np.empty((n, k - 1))
        self._sn = np.empty((n, k - 1))
        self._phi = np.ones((n, k))
        self._phi1 = self._phi[:, 1:]
        self._v = np.empty((n, k))
        self._outer = np.empty((n, k, k))
        self._set_particles(mx, px, th, np.zeros((k, 2)), sig)
        self.steps = 0
        self.time = 0.0
        self.resamples = 0

    # ----------------------------------------------------------------------------------- state
    @property
    def particles(self) -> int:
        """Number of particles N."""
        return self._n

    @property
    def weights(self) -> np.ndarray:
        """``(N,)`` normalized particle weights (a copy)."""
        return self._w.copy()

    @property
    def particle_positions(self) -> np.ndarray:
        """``(N, 2)`` particle positions in metres (a copy; the pending process noise not drawn)."""
        return self._x.copy()

    @property
    def particle_theta(self) -> np.ndarray:
        """``(N, K)`` per-particle θ means μᵢ (a copy)."""
        return self._mu.copy()

    @property
    def particle_theta_cov(self) -> np.ndarray:
        """``(N, K, K)`` per-particle θ covariances Σᵢ (a copy)."""
        return self._sig.copy()

    @property
    def pending_noise(self) -> np.ndarray:
        """``(2, 2)`` process-noise covariance ``Pw`` (m²) added since the last update, not yet drawn."""
        pxx, pxy, pyy = self._pending
        return np.array(((pxx, pxy), (pxy, pyy)))

    @property
    def effective_sample_size(self) -> float:
        """``ESS = 1/Σwᵢ²`` of the current weights (N right after a resampling)."""
        w = self._w
        return 1.0 / float(w @ w)

    @property
    def theta(self) -> np.ndarray:
        """``(K,)`` mixture mean ``θ̄ = Σwᵢμᵢ``."""
        return self._w @ self._mu

    @property
    def theta_cov(self) -> np.ndarray:
        """``(K, K)`` mixture covariance ``Σwᵢ(Σᵢ + (μᵢ−θ̄)(μᵢ−θ̄)ᵀ)``, exactly symmetric."""
        w = self._w
        dmu = self._mu - w @ self._mu
        cov = np.tensordot(w, self._sig, axes=1) + (dmu.T * w) @ dmu
        return 0.5 * (cov + cov.T)

    @property
    def position(self) -> np.ndarray:
        """``(2,)`` weighted particle mean ``x̄ = Σwᵢxᵢ`` (metres)."""
        return self._w @ self._x

    @property
    def position_cov(self) -> np.ndarray:
        """``(2, 2)`` weighted particle covariance + pending noise + :data:`POSITION_COV_FLOOR`·I (m²)."""
        w = self._w
        dx = self._x - w @ self._x
        cov = (dx.T * w) @ dx
        cov = 0.5 * (cov + cov.T) + self.pending_noise
        cov[0, 0] += POSITION_COV_FLOOR
        cov[1, 1] += POSITION_COV_FLOOR
        return cov

    @property
    def cross_cov(self) -> np.ndarray:
        """``(2, K)`` mixture cross-covariance ``Pxθ = Σwᵢ(xᵢ−x̄)(μᵢ−θ̄)ᵀ``."""
        w = self._w
        dx = self._x - w @ self._x
        return (dx.T * w) @ (self._mu - w @ self._mu)

    @property
    def state(self) -> FilterState:
        """The Gaussian summary of the mixture (docs/model.md §8's ``[x; θ]`` moments), incl. ``cross_cov``."""
        return FilterState(self.theta, self.theta_cov, self.position, self.position_cov,
                           self.steps, self.time, self.cross_cov)

    @state.setter
    def state(self, value: FilterState) -> None:
        # Re-draws the cloud from the Gaussian N([x; θ]) of the given moments: x ~ N(position,
        # position_cov), then each particle's θ Gaussian is the conditional given its x (uniform
        # weights, no pending noise). Consumes random numbers; meant for rare re-initialisations.
        k = self._k
        cross = np.zeros((2, k)) if value.cross_cov is None else value.cross_cov
        checked = []
        for name, arr, core in (('theta', value.theta, (k,)), ('theta_cov', value.theta_cov, (k, k)),
                                ('position', value.position, (2,)),
                                ('position_cov', value.position_cov, (2, 2)),
                                ('cross_cov', cross, (2, k))):
            checked.append(as_float_array(arr, f'state.{name}', shape=core))
        th, sig, m, p, cross = checked
        sig = as_covariance(sig, 'state.theta_cov', k)
        p = as_covariance(p, 'state.position_cov', 2, allow_singular=True)
        gain = np.linalg.pinv(p) @ cross                       # (2, K): P⁻¹Pxθ
        cond = sig - cross.T @ gain                            # Σθ − PθxP⁻¹Pxθ
        cond = 0.5 * (cond + cond.T)
        try:
            np.linalg.cholesky(cond)
        except np.linalg.LinAlgError:
            msg = 'state: the joint covariance of [position; theta] is not positive definite'
            raise ValidationError(msg) from None
        self._set_particles(m, p, th, gain.T, cond)
        self.steps = int(value.steps)
        self.time = float(value.time)

    def _set_particles(self, m: np.ndarray, p: np.ndarray, theta: np.ndarray,
                       gain: np.ndarray, sig: np.ndarray) -> None:
        # xᵢ ~ N(m, P); μᵢ = θ + gain (xᵢ − m); Σᵢ = sig; uniform weights; nothing pending.
        dx = self._rng.standard_normal((self._n, 2)) @ psd_sqrt(p).T
        self._x[:] = m + dx
        self._mu[:] = theta + dx @ gain.T
        self._sig[:] = sig
        self._logw.fill(-math.log(self._n))
        self._w.fill(1.0 / self._n)
        self._pending = [0.0, 0.0, 0.0]

    def to_dict(self) -> dict[str, Any]:
        """Checkpoint of the mixture moments as :meth:`FilterState.to_dict` (incl. ``cross_cov``)."""
        return self.state.to_dict()

    def checkpoint(self) -> RbpfCheckpoint:
        """An exact snapshot (copies) of the particles, weights, RNG state and counters."""
        return RbpfCheckpoint(self._x.copy(), self._mu.copy(), self._sig.copy(), self._logw.copy(),
                              self._w.copy(), tuple(self._pending),  # type: ignore[arg-type]
                              self._rng.bit_generator.state,       # a new dict at every call
                              self.steps, self.time, self.resamples)

    def restore(self, checkpoint: RbpfCheckpoint) -> None:
        """Return exactly to a :meth:`checkpoint` of this filter (the checkpoint stays reusable)."""
        if not isinstance(checkpoint, RbpfCheckpoint):
            msg = f'checkpoint: expected an RbpfCheckpoint, got {type(checkpoint).__name__}'
            raise ValidationError(msg)
        if checkpoint.theta_cov.shape != self._sig.shape:
            msg = (f'checkpoint: holds {checkpoint.theta_cov.shape[0]} particles of '
                   f'{checkpoint.theta_cov.shape[-1]} terms, this filter {self._n} of {self._k}')
            raise ValidationError(msg)
        self._x[:] = checkpoint.positions
        self._mu[:] = checkpoint.theta
        self._sig[:] = checkpoint.theta_cov
        self._logw[:] = checkpoint.log_weights
        self._w[:] = checkpoint.weights
        self._pending = list(checkpoint.pending)
        self._rng.bit_generator.state = checkpoint.rng_state     # read, not kept
        self.steps = checkpoint.steps
        self.time = checkpoint.time
        self.resamples = checkpoint.resamples

    # ------------------------------------------------------------------------------- recursion
    def predict(self, displacement: object, dt: float) -> None:
        """Time update: every particle moves by ``displacement`` (metres); ``Q·dt`` is added to the
        pending noise, drawn at the next update (module docstring)."""
        dx, dy = displacement2(displacement)
        self._move(dx, dy, step_length(dt))

    def _move(self, dx: float, dy: float, dt: float) -> None:
        x = self._x
        x[:, 0] += dx
        x[:, 1] += dy
        if dt > 0.0:
            pend, (qxx, qxy, qyy) = self._pending, self._q3
            pend[0] += qxx * dt
            pend[1] += qxy * dt
            pend[2] += qyy * dt
        self.time += dt

    def inflate_position(self, variance: float) -> None:
        """Adds ``N(0, variance·I)`` (m²) to every particle (pending until the next update), e.g.
        over a velocity gap."""
        v = as_positive(variance, 'variance', allow_zero=True)
        self._pending[0] += v
        self._pending[2] += v

    def step(self, displacement: object, dt: float, depth: object,
             variance: object | None = None) -> UpdateInfo:
        """One (displacement, depth) pair: :meth:`predict` then :meth:`update`."""
        dx, dy = displacement2(displacement)
        dt = step_length(dt)
        y, r = depth_and_variance(depth, variance, self.measurement_variance)
        self._move(dx, dy, dt)
        return self._update(y, r)

    def update(self, depth: object, variance: object | None = None) -> UpdateInfo:
        """Measurement update with depth y (metres) and σv² (m², default: the filter's).

        Returns the innovation and variance of the inlier predictive mixture (module docstring).
        """
        return self._update(*depth_and_variance(depth, variance, self.measurement_variance))

    def resample(self) -> np.ndarray:
        """Systematic resampling now, whatever the ESS; returns the ``(N,)`` ancestor indices.

        One uniform ``u``: the positions ``(j + u)/N`` on the weight CDF pick the ancestors, so
        particle i is copied ``⌊Nwᵢ⌋`` or ``⌈Nwᵢ⌉`` times; a zero-weight particle never is.
        """
        cum = np.cumsum(self._w, out=self._cum)
        pos = self._ticks + self._rng.random()
        pos *= float(cum[-1]) / self._n
        idx = np.searchsorted(cum, pos, side='right')
        # mode='clip' maps an index N (rounding at the top of the CDF) to N − 1 and lets take
        # write straight into the spare buffers (mode='raise' would buffer: 3× slower)
        np.minimum(idx, self._n - 1, out=idx)
        spare = self._spare
        self._spare = (self._x, self._mu, self._sig)
        self._x = np.take(self._x, idx, axis=0, out=spare[0], mode='clip')
        self._mu = np.take(self._mu, idx, axis=0, out=spare[1], mode='clip')
        self._sig = np.take(self._sig, idx, axis=0, out=spare[2], mode='clip')
        self._logw.fill(-math.log(self._n))
        self._w.fill(1.0 / self._n)
        self.resamples += 1
        return idx

    # --------------------------------------------------------------------------- the maths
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

    def _features(self, x: np.ndarray) -> np.ndarray:
        """``φ(xᵢ) = [1, 2cos(f·xᵢ)]`` into the feature buffer; leaves ``f·xᵢ`` in ``_arg``."""
        np.matmul(x, self._f1t, out=self._arg)
        np.cos(self._arg, out=self._phi1)
        self._phi1 *= 2.0
        return self._phi

    def _predictive(self, yhat: np.ndarray, s: np.ndarray) -> tuple[float, float]:
        """Mean and variance of the mixture ``Σwᵢ N(ŷᵢ, sᵢ)``."""
        w = self._w
        ey = float(w @ yhat)
        dev = yhat - ey
        dev *= dev
        dev += s
        return ey, float(w @ dev)

    def _pending_sqrt(self) -> np.ndarray | None:
        """``Lᵀ`` with ``LLᵀ = Pw`` (closed-form 2×2 Cholesky, PSD-safe); None when Pw = 0."""
        pxx, pxy, pyy = self._pending
        if pxx <= 0.0 and pyy <= 0.0:
            return None
        l11 = math.sqrt(max(pxx, 0.0))
        l21 = pxy / l11 if l11 > 0.0 else 0.0
        lt = self._lt
        lt[0, 0] = l11
        lt[0, 1] = l21
        lt[1, 1] = math.sqrt(max(pyy - l21 * l21, 0.0))
        return lt

    def _update(self, y: float, r: float) -> UpdateInfo:
        mu, sig = self._mu, self._sig
        self.steps += 1
        lt = self._pending_sqrt()
        log_ratio = None
        if lt is None:
            xnew = self._x
        elif self.proposal == 'bootstrap':
            xnew = np.matmul(self._rng.standard_normal(out=self._z)[:, :2], lt, out=self._xnew)
            xnew += self._x
        else:
            innov, var, xnew, log_ratio = self._propose(y, r, lt)
            if xnew is None:                           # gated out before the draw
                return UpdateInfo(innov, var, False)
        phi = self._features(xnew)
        v = np.einsum('nij,nj->ni', sig, phi, out=self._v)              # Σᵢφᵢ
        s = np.einsum('ni,ni->n', phi, v)
        s += r                                                          # sᵢ
        yhat = np.einsum('ni,ni->n', phi, mu)                           # ŷᵢ
        if log_ratio is None:
            ey, var = self._predictive(yhat, s)
            innov = y - ey
            if self.gate is not None and abs(innov) > self.gate * math.sqrt(var):
                return UpdateInfo(innov, var, False)
        e = np.subtract(y, yhat, out=yhat)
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
        # commit the draw, then the weights: log wᵢ += log ℓᵢ (+ proposal ratio), log-sum-exp
        if xnew is not self._x:
            self._x, self._xnew = xnew, self._x
            self._pending = [0.0, 0.0, 0.0]
        logw, w = self._logw, self._w
        logw += ll
        if log_ratio is not None:
            logw += log_ratio
        logw -= logw.max()
        np.exp(logw, out=w)
        total = float(w.sum())
        w /= total
        logw -= math.log(total)
        # θ: μᵢ += ρᵢkᵢeᵢ;  Σᵢ −= cᵢvᵢvᵢᵀ as ±aᵢaᵢᵀ (exactly symmetric), aᵢ = √|cᵢ| vᵢ
        mu += gain[:, None] * v
        a = np.sqrt(np.abs(c))
        b = np.copysign(a, c) if self._robust else a
        np.einsum('ni,nj->nij', v * a[:, None], v * b[:, None], out=self._outer)
        sig -= self._outer
        if self.resample_threshold > 0.0 and 1.0 / float(w @ w) < self.resample_threshold * self._n:
            self.resample()
        return UpdateInfo(innov, var, True)

    def _propose(self, y: float, r: float, lt: np.ndarray
                 ) -> tuple[float, float, np.ndarray | None, np.ndarray | None]:
        """Draw from the linearized optimal proposal (module docstring, steps 1 and 3).

        Returns the innovation and variance of the linearized predictive mixture, the drawn
        positions and ``log ℓ̃(pred) − log ℓ̃(x')``; the last two are None when the gate rejects the
        depth (then nothing is drawn).
        """
        x, mu, sig = self._x, self._mu, self._sig
        phi = self._features(x)
        sn = np.sin(self._arg, out=self._sn)
        sn *= mu[:, 1:]
        g = np.matmul(sn, self._grad_f, out=self._g)                    # gᵢ = ∇ₓφ(xᵢ)ᵀμᵢ
        v = np.einsum('nij,nj->ni', sig, phi, out=self._v)
        sbar = np.einsum('ni,ni->n', phi, v)
        sbar += r                                                       # s̄ᵢ
        yhat = np.einsum('ni,ni->n', phi, mu)
        pw = self._pw
        pxx, pxy, pyy = self._pending
        pw[0, 0], pw[0, 1], pw[1, 0], pw[1, 1] = pxx, pxy, pxy, pyy
        pg = np.matmul(g, pw, out=self._pg)                            # Pw gᵢ
        big_s = np.einsum('ni,ni->n', g, pg)
        big_s += sbar                                                   # Sᵢ = gᵢᵀPw gᵢ + s̄ᵢ
        ey, var = self._predictive(yhat, big_s)
        innov = y - ey
        if self.gate is not None and abs(innov) > self.gate * math.sqrt(var):
            return innov, var, None, None
        e = np.subtract(y, yhat, out=yhat)
        ll_pred, ll_pred_in, _ = self._loglik(e, big_s)
        # Matheron's rule: condition a draw of the dynamics on a perturbed depth
        z = self._rng.standard_normal(out=self._z)
        delta = np.matmul(z[:, :2], lt, out=self._delta)                # δᵢ ~ N(0, Pw)
        k_e = np.einsum('ni,ni->n', g, delta)
        np.subtract(e, k_e, out=k_e)
        k_e -= np.sqrt(sbar) * z[:, 2]
        k_e /= big_s                                                    # (y − ỹᵢ)/Sᵢ
        if self._robust:                                                # mixture: ρ̃ᵢ·optimal + dynamics
            rho_t = np.exp(ll_pred_in - ll_pred)
            k_e *= self._rng.random(out=self._u) < rho_t
        delta += pg * k_e[:, None]
        e -= np.einsum('ni,ni->n', g, delta)                            # y − ŷᵢ − gᵢᵀ(xᵢ' − xᵢ)
        ll_lin, _, _ = self._loglik(e, sbar)
        ll_pred -= ll_lin
        return innov, var, np.add(x, delta, out=self._xnew), ll_pred

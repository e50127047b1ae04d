"""Survey-scale refinement: Algorithm 1's dual alternation with a smoother as its state step.

Thesis Algorithm 1 (docs/model.md §4, :mod:`wiener_mapping.batch.dual_estimator`) alternates an
affine MMSE state step over the whole trajectory with an affine MMSE parameter step, at
``O(T² K²) + O(T³)`` per iteration. Here the alternation is kept and both steps use the Markov
structure of the trajectory, ``O(T K²)`` per iteration (docs/refinement.md):

* **State step** (docs/refinement.md §2) — given the moments ``(θ̂, Σθ)``, each depth is
  statistically linearized with respect to the current posterior marginal ``N(m_t, P_t)`` of the
  position, ``y_t ≈ μφ_tᵀθ̂ + g_tᵀ(x_t − m_t) + ε_t`` with ``g_t = C_tᵀθ̂`` and
  ``Var ε_t = Ω_t = μφᵀΣθμφ + max(tr(Σφ(Σθ + θ̂θ̂ᵀ)) − g_tᵀP_t g_t, 0) + σv²``. With the
  random-walk prior the posterior precision is block tridiagonal (2 × 2 blocks): the means are
  one banded Cholesky solve and the marginals ``P_t`` a backward linear recursion solved as a
  parallel prefix scan (:func:`block_tridiagonal_marginals`). Iterating this linearization is
  the iterated posterior linearization smoother.
* **Parameter step** (§3) — the EM update of θ from the *prior* moments (as in Algorithm 1) with
  the expected sufficient statistics ``E[φ] = μφ_t``, ``E[φφᵀ] = μφ_tμφ_tᵀ + Σφ_t`` of the
  marginals: ``θ̂ = (Σθ0⁻¹ + Σ_t w_t E[φφᵀ])⁻¹ (Σθ0⁻¹μθ0 + Σ_t w_t μφ_t y_t)``.
* **Acceleration** (§4) — the two steps are taken together, as a damped Newton step of their
  stationarity conditions linearized jointly (:func:`_coupled_step`: the plain alternation
  crawls along a ridge where the path's drift and the map trade off), and Anderson
  acceleration of the resulting fixed-point map ``(θ̂, m) → (θ̂', m')``. The fixed point is the
  alternation's: convergence is ``‖θ_em − θ̂‖ < ε`` for the parameter step ``θ_em`` at θ̂.
* **Covariances** (§5) — once at the end, from the joint linearization of ``(x̄, θ)`` (an
  "arrow" precision: block tridiagonal in x with a dense θ border), so that ``Σθ`` includes the
  path's uncertainty and each ``P_t`` the map's.

Outliers are down-weighted as in the online joint filter: a depth whose normalized residual
exceeds ``saturation`` standard deviations counts as one of ``saturation`` (its variance is
raised to ``(e/κ)²``).

The model is used only through :class:`~wiener_mapping.models.base.MapModel`'s
``point_moments``, a chunk of points at a time: no ``(T+1, K, K)`` array is formed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve, cho_solve_banded, cholesky_banded

from wiener_mapping.errors import EstimatorError, ValidationError
from wiener_mapping.models.base import MapModel, check_model
from wiener_mapping.record import Record
from wiener_mapping.validation import (as_choice, as_covariance, as_float_array, as_int,
                                       as_positive)

#: Elements of the ``(chunk, K, K)`` feature covariances formed at once (8 MB: cache-sized
#: chunks were fastest on this machine, docs/refinement.md §6).
_CHUNK_ELEMENTS = 1_000_000

#: Variance floor (m²) of a step's process noise: a pair with ``dt = 0`` still has a finite
#: precision in the banded system.
_STEP_VARIANCE_FLOOR = 1e-10

#: Anderson acceleration: number of previous residuals combined (docs/refinement.md §4).
ANDERSON_MEMORY = 5

#: Fraction of the coupled Newton step taken (docs/refinement.md §4): the full step overshoots
#: (its Jacobian leaves out the residual terms), half a step measured fastest.
COUPLED_DAMPING = 0.5

#: Choices of :func:`refine_survey`'s ``acceleration``.
ACCELERATIONS = ('coupled', 'anderson', 'none')

#: Choices of :func:`refine_survey`'s ``moments`` (docs/refinement.md §6): ``'dbs'`` the
#: model's point moments (``K × K`` ``Σφ`` per depth), ``'point'`` the features and their
#: gradient at the mean with ``Σφ ≈ C P Cᵀ`` (``O(K)`` per depth plus BLAS products),
#: ``'auto'`` the first up to :data:`POINT_MOMENTS_MIN_TERMS` terms and the second above.
MOMENTS = ('auto', 'dbs', 'point')

#: ``moments='auto'`` uses the point moments for models with more terms than this (the
#: real-seabed models, hundreds of terms) and the DBS for the thesis-sized presets.
POINT_MOMENTS_MIN_TERMS = 64


class RefineCancelled(EstimatorError):
    """The refinement was cancelled (or superseded) before it finished."""


@dataclass(frozen=True, eq=False)
class SurveyEstimate:
    """Output of :func:`refine_survey`.

    Attributes:
        theta: ``(K,)`` refined θ̂ (m).
        theta_cov: ``(K, K)`` its covariance (m²), including the path's uncertainty.
        states: ``(T+1, 2)`` smoothed positions (m, map frame).
        states_cov: ``(T+1, 2, 2)`` per-pose covariances (m²), including the map's uncertainty.
        weights: ``(T+1,)`` final robust weights in (0, 1] (1: a depth used at full weight).
        iterations: alternations run.
        converged: ``‖θ_em − θ̂‖ < epsilon`` reached (θ_em: the parameter step from θ̂).
        step_norms: ``‖θ_em − θ̂‖`` per iteration (m).
        seconds: wall time (s).
        cost: the local refinement's final MAP cost ``J`` (docs/refinement.md §10; None for
            the global models).
        log_det: ``½ log det Λθθ`` (the map's precision given the path, all K features) at
            the local refinement's solution: ``J + log_det`` is the Laplace approximation of
            the path's cost with the map integrated out (None for the global models).
        stop: why the local refinement's Gauss–Newton iteration ended: ``'converged'``,
            ``'line_search'`` (no fraction of the last step decreased the cost: the result is
            the last accepted iterate, not a converged one) or ``'max_iterations'``
            (docs/refinement.md §10); ``''`` for the global models (see ``converged``).
    """

    theta: np.ndarray
    theta_cov: np.ndarray
    states: np.ndarray
    states_cov: np.ndarray
    weights: np.ndarray
    iterations: int
    converged: bool
    step_norms: np.ndarray = field(repr=False)
    seconds: float = 0.0
    cost: float | None = None
    log_det: float | None = None
    stop: str = ''

    def state_marginals(self) -> np.ndarray:
        """``(T+1, 2, 2)`` per-pose covariances (the same as :attr:`states_cov`)."""
        return self.states_cov


def _banded(diag: np.ndarray, sub: np.ndarray) -> np.ndarray:
    """Lower banded storage of the block-tridiagonal matrix with ``nb × nb`` blocks ``diag``
    ``(T+1, nb, nb)`` and ``sub`` ``(T, nb, nb)`` (``sub[t]`` is block ``(t+1, t)``)."""
    t1, nb = diag.shape[0], diag.shape[1]
    n = nb * t1
    ab = np.zeros((2 * nb, n))
    for i in range(nb):
        for j in range(i + 1):               # diagonal blocks: row i ≥ column j
            ab[i - j, j::nb] = diag[:, i, j]
        for j in range(nb):                  # sub-diagonal blocks: row nb + i, column j
            off = nb + i - j
            if off < 2 * nb and t1 > 1:
                ab[off, j:n - nb:nb] = sub[:, i, j]
    return ab


def block_tridiagonal_factor(diag: np.ndarray, sub: np.ndarray,
                             what: str = 'the smoother precision') -> np.ndarray:
    """Banded Cholesky factor of the block-tridiagonal SPD matrix (LAPACK ``pbtrf``).

    Raises:
        EstimatorError: the matrix (named ``what`` in the message) is not positive definite.
    """
    try:
        return cholesky_banded(_banded(diag, sub), lower=True, check_finite=False)
    except LinAlgError:
        msg = f'{what} is not positive definite'
        raise EstimatorError(msg) from None


def _marginals_from_factor(cb: np.ndarray) -> np.ndarray:
    """Diagonal 2×2 blocks of ``A⁻¹`` from the banded Cholesky factor ``cb`` of ``A``.

    With ``A = L Lᵀ``, ``L`` block lower bidiagonal with diagonal blocks ``D_t`` (lower
    triangular) and sub-diagonal blocks ``B_t``, Takahashi's recursion gives
    ``Σ_T = (D_T D_Tᵀ)⁻¹`` and ``Σ_t = (D_t D_tᵀ)⁻¹ + M_tᵀ Σ_{t+1} M_t`` with
    ``M_t = B_t D_t⁻¹`` (docs/refinement.md §2). That recursion is linear in Σ, so the pairs
    ``(A_t, M_t)`` compose associatively, ``(A, M)∘(A', M') = (A + MᵀA'M, M'M)``, and a suffix
    scan by recursive doubling solves it in ``⌈log₂(T+1)⌉`` vectorized passes.
    """
    n = cb.shape[1] // 2
    d00, d10, d11 = cb[0, 0::2], cb[1, 0::2], cb[0, 1::2]
    # D⁻¹ = [[i00, 0], [i10, i11]]
    i00, i11 = 1.0 / d00, 1.0 / d11
    i10 = -d10 * i00 * i11
    # A_t = D⁻ᵀ D⁻¹ (symmetric: a00, a01, a11)
    a00 = i00 * i00 + i10 * i10
    a01 = i10 * i11
    a11 = i11 * i11
    # M_t = B_t D_t⁻¹ for t < T, with B_t = L[2t+2:2t+4, 2t:2t+2]; M_T = 0
    b00 = np.zeros(n)
    b01 = np.zeros(n)
    b10 = np.zeros(n)
    b11 = np.zeros(n)
    b00[:-1] = cb[2, 0:-2:2]
    b01[:-1] = cb[1, 1:-1:2]
    b10[:-1] = cb[3, 0:-3:2] if n > 1 else 0.0
    b11[:-1] = cb[2, 1:-2:2]
    m00 = b00 * i00 + b01 * i10
    m01 = b01 * i11
    m10 = b10 * i00 + b11 * i10
    m11 = b11 * i11
    step = 1
    while step < n:
        # e_t <- e_t ∘ e_{t+step} for t + step < n (right-hand values from before this pass)
        s = slice(0, n - step)
        r = slice(step, n)
        p00, p01, p11 = a00[r], a01[r], a11[r]
        q00, q01, q10, q11 = m00[s], m01[s], m10[s], m11[s]
        # Mᵀ A' M with M = q: (A'M) then Mᵀ(A'M)
        x00 = p00 * q00 + p01 * q10
        x01 = p00 * q01 + p01 * q11
        x10 = p01 * q00 + p11 * q10
        x11 = p01 * q01 + p11 * q11
        na00 = a00[s] + (q00 * x00 + q10 * x10)
        na01 = a01[s] + 0.5 * ((q00 * x01 + q10 * x11) + (q01 * x00 + q11 * x10))
        na11 = a11[s] + (q01 * x01 + q11 * x11)
        # M'M with M' = m[r]
        r00, r01, r10, r11 = m00[r], m01[r], m10[r], m11[r]
        nm00 = r00 * q00 + r01 * q10
        nm01 = r00 * q01 + r01 * q11
        nm10 = r10 * q00 + r11 * q10
        nm11 = r10 * q01 + r11 * q11
        a00[s], a01[s], a11[s] = na00, na01, na11
        m00[s], m01[s], m10[s], m11[s] = nm00, nm01, nm10, nm11
        step *= 2
    out = np.empty((n, 2, 2))
    out[:, 0, 0] = a00
    out[:, 0, 1] = a01
    out[:, 1, 0] = a01
    out[:, 1, 1] = a11
    return out


def block_tridiagonal_marginals(diag: np.ndarray, sub: np.ndarray) -> np.ndarray:
    """Diagonal 2×2 blocks of ``A⁻¹`` for a block-tridiagonal SPD ``A``, in O(T) work.

    Args:
        diag: ``(T+1, 2, 2)`` diagonal blocks ``A_tt``.
        sub: ``(T, 2, 2)`` sub-diagonal blocks ``A_{t+1,t}``.

    Raises:
        EstimatorError: ``A`` is not positive definite.
    """
    return _marginals_from_factor(block_tridiagonal_factor(diag, sub))


@dataclass(frozen=True, eq=False)
class _Linearization:
    """Moments of every depth at the marginals ``N(m_t, P_t)`` and the current ``(θ̂, Σθ)``.

    Attributes:
        mean: ``(T+1, K)`` ``μφ_t``.
        jac: ``(T+1, K, 2)`` ``C_t``.
        relief: ``(T+1,)`` ``tr(Σφ_t (Σθ + θ̂θ̂ᵀ))`` (m²).
        weight: ``(T+1,)`` robust weights ρ_t ∈ (0, 1].
        gram: ``(K, K)`` ``Σ_t ρ_t Σφ_t / σv²_t`` (the parameter step's Σφ term).
    """

    mean: np.ndarray
    jac: np.ndarray
    relief: np.ndarray
    weight: np.ndarray
    gram: np.ndarray


def _quad2(g: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``g_tᵀ P_t g_t`` for ``(n, 2)`` vectors and ``(n, 2, 2)`` matrices."""
    g0, g1 = g[:, 0], g[:, 1]
    return g0 * g0 * P[:, 0, 0] + g0 * g1 * (P[:, 0, 1] + P[:, 1, 0]) + g1 * g1 * P[:, 1, 1]


def _quad_k(mu: np.ndarray, sig: np.ndarray) -> np.ndarray:
    """``μ_tᵀ Σ μ_t`` for ``(n, K)`` rows (a BLAS product: a three-operand einsum loops in C
    without it, ``O(n K²)`` slowly)."""
    return np.einsum('tk,tk->t', mu @ sig, mu)


def _linearize(model: MapModel, m: np.ndarray, P: np.ndarray, theta: np.ndarray,
               sig: np.ndarray, depths: np.ndarray, variances: np.ndarray,
               saturation: float | None, moments: str = 'dbs') -> _Linearization:
    """The moments the two steps need, chunk by chunk of points (no ``(T+1, K, K)`` array)."""
    if moments == 'point':
        return _linearize_point(model, m, P, theta, sig, depths, variances, saturation)
    t1, k = m.shape[0], model.size
    mean = np.empty((t1, k))
    jac = np.empty((t1, k, 2))
    relief = np.empty(t1)
    weight = np.ones(t1)
    gram = np.zeros(k * k)
    q = (sig + np.outer(theta, theta)).ravel()
    chunk = max(1, _CHUNK_ELEMENTS // (k * k))
    for a in range(0, t1, chunk):
        b = min(t1, a + chunk)
        pm = model.point_moments(m[a:b], P[a:b], check=False)
        mu, jc = pm.mean, pm.jacobian
        cov = pm.cov.reshape(b - a, k * k)
        mean[a:b], jac[a:b] = mu, jc
        rel = cov @ q
        relief[a:b] = rel
        if saturation is not None:
            g = np.einsum('tkj,k->tj', jc, theta)
            weight[a:b] = _robust_weights(mu, g, P[a:b], rel, sig, theta, depths[a:b],
                                          variances[a:b], saturation)
        gram += (weight[a:b] / variances[a:b]) @ cov
    gram = gram.reshape(k, k)
    return _Linearization(mean, jac, relief, weight, 0.5 * (gram + gram.T))


def _robust_weights(mu: np.ndarray, g: np.ndarray, P: np.ndarray, rel: np.ndarray,
                    sig: np.ndarray, theta: np.ndarray, depths: np.ndarray,
                    variances: np.ndarray, saturation: float) -> np.ndarray:
    """ρ_t of docs/refinement.md §4 for a chunk of depths."""
    s = _quad_k(mu, sig) + np.maximum(rel, _quad2(g, P)) + variances
    e = depths - mu @ theta
    return np.minimum(1.0, saturation * saturation * s / np.maximum(e * e, 1e-300))


def _linearize_point(model: MapModel, m: np.ndarray, P: np.ndarray, theta: np.ndarray,
                     sig: np.ndarray, depths: np.ndarray, variances: np.ndarray,
                     saturation: float | None) -> _Linearization:
    """The moments of :func:`_linearize` to first order in ``P`` (docs/refinement.md §6).

    ``μφ_t = φ(m_t)``, ``C_t = ∂φ/∂x(m_t)`` and ``Σφ_t ≈ C_t P_t C_tᵀ``, so
    ``tr(Σφ_t(Σθ + θ̂θ̂ᵀ)) = tr(P_t C_tᵀΣθC_t) + g_tᵀP_t g_t`` and
    ``Σ_t ρ_t Σφ_t / r_t = Σ_t F_t F_tᵀ`` with ``F_t = C_t L_t √(ρ_t / r_t)``, ``L_t L_tᵀ = P_t``:
    two ``K × K × 2(T+1)`` matrix products instead of a ``K × K`` DBS per depth.
    """
    t1, k = m.shape[0], model.size
    mean = np.empty((t1, k))
    jac = np.empty((t1, k, 2))
    relief = np.empty(t1)
    weight = np.ones(t1)
    gram = np.zeros((k, k))
    # (2, 2) Cholesky factors of the P_t, closed form (P_t is PSD; a zero pivot gives zeros)
    l00 = np.sqrt(np.maximum(P[:, 0, 0], 0.0))
    l10 = np.divide(P[:, 1, 0], l00, out=np.zeros(t1), where=l00 > 0.0)
    l11 = np.sqrt(np.maximum(P[:, 1, 1] - l10 * l10, 0.0))
    chunk = max(1, _CHUNK_ELEMENTS // (2 * k))
    for a in range(0, t1, chunk):
        b = min(t1, a + chunk)
        mu = model.features(m[a:b], check=False)
        jc = model.feature_jacobian(m[a:b], check=False)
        mean[a:b], jac[a:b] = mu, jc
        j0, j1 = jc[:, :, 0], jc[:, :, 1]                           # (n, K) each
        g = np.stack([j0 @ theta, j1 @ theta], axis=1)              # (n, 2)
        s0, s1 = j0 @ sig, j1 @ sig                                 # rows of C_tᵀ Σθ
        pb = P[a:b]
        # tr(P_t C_tᵀΣθC_t) + g_tᵀ P_t g_t
        rel = (pb[:, 0, 0] * np.einsum('tk,tk->t', s0, j0)
               + (pb[:, 0, 1] + pb[:, 1, 0]) * np.einsum('tk,tk->t', s0, j1)
               + pb[:, 1, 1] * np.einsum('tk,tk->t', s1, j1) + _quad2(g, pb))
        relief[a:b] = rel
        if saturation is not None:
            weight[a:b] = _robust_weights(mu, g, pb, rel, sig, theta, depths[a:b],
                                          variances[a:b], saturation)
        scale = np.sqrt(weight[a:b] / variances[a:b])
        f0 = j0 * (l00[a:b] * scale)[:, None] + j1 * (l10[a:b] * scale)[:, None]
        f1 = j1 * (l11[a:b] * scale)[:, None]
        gram += f0.T @ f0
        gram += f1.T @ f1
    return _Linearization(mean, jac, relief, weight, 0.5 * (gram + gram.T))


class _Chain:
    """The random-walk prior of the trajectory in information form (block tridiagonal).

    ``x_0 ~ N(x0_mean + d_0, x0_cov + Q dt_0)``, ``x_t = x_{t−1} + d_t + w_t``,
    ``w_t ~ N(0, Q dt_t)`` (docs/model.md §1): precision blocks ``diag``/``sub`` and
    information vector ``eta``.
    """

    def __init__(self, record: Record, x0_mean: np.ndarray, x0_cov: np.ndarray,
                 q: np.ndarray) -> None:
        disp, dts = record.displacements, record.dts
        t1 = len(record)
        floor = _STEP_VARIANCE_FLOOR * np.eye(2)
        step = q[None] * dts[1:, None, None] + floor
        winv = _inv2(step)                                          # (T, 2, 2)
        p0inv = _inv2((x0_cov + q * dts[0] + floor)[None])[0]
        diag = np.zeros((t1, 2, 2))
        diag[0] += p0inv
        diag[:-1] += winv
        diag[1:] += winv
        eta = np.zeros((t1, 2))
        eta[0] += p0inv @ (x0_mean + disp[0])
        wd = np.einsum('tij,tj->ti', winv, disp[1:])
        eta[1:] += wd
        eta[:-1] -= wd
        self.diag, self.sub, self.eta = diag, -winv, eta
        self.dead_reckoning = x0_mean + np.cumsum(disp, axis=0)
        self.dead_reckoning_cov = x0_cov[None] + np.cumsum(dts)[:, None, None] * q[None]


def _inv2(a: np.ndarray) -> np.ndarray:
    """Inverses of ``(n, 2, 2)`` symmetric positive-definite matrices (closed form)."""
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    out = np.empty_like(a)
    out[:, 0, 0] = a[:, 1, 1] / det
    out[:, 1, 1] = a[:, 0, 0] / det
    out[:, 0, 1] = -a[:, 0, 1] / det
    out[:, 1, 0] = -a[:, 1, 0] / det
    return out


def _state_step(chain: _Chain, lin: _Linearization, theta: np.ndarray, sig: np.ndarray,
                m: np.ndarray, P: np.ndarray, depths: np.ndarray, variances: np.ndarray,
                marginals: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray,
                                          np.ndarray]:
    """Smoothed means (and, if ``marginals``, covariances) of the linearized model (§2)."""
    t1 = m.shape[0]
    g = np.einsum('tkj,k->tj', lin.jac, theta)
    mean = lin.mean
    omega = (_quad_k(mean, sig) + np.maximum(lin.relief - _quad2(g, P), 0.0)
             + variances) / lin.weight
    w = 1.0 / omega
    diag = chain.diag + (g[:, :, None] * g[:, None, :]) * w[:, None, None]
    z = depths - mean @ theta + np.einsum('ti,ti->t', g, m)
    eta = chain.eta + g * (w * z)[:, None]
    cb = block_tridiagonal_factor(diag, chain.sub)
    m_new = cho_solve_banded((cb, True), eta.reshape(2 * t1), check_finite=False)
    return (m_new.reshape(t1, 2), (_marginals_from_factor(cb) if marginals else None), cb, g,
            w)


def _parameter_step(lin: _Linearization, depths: np.ndarray, variances: np.ndarray,
                    prior_info: np.ndarray, prior_eta: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EM update of ``(θ̂, Σθ)`` from the prior moments (§3); also its information matrix
    ``Λθ``."""
    k = prior_info.shape[0]
    wy = lin.weight / variances
    info = prior_info + (lin.mean * wy[:, None]).T @ lin.mean + lin.gram
    cf = _cho(info, 'the parameter-step information matrix')
    theta = cho_solve(cf, prior_eta + lin.mean.T @ (wy * depths), check_finite=False)
    cov = cho_solve(cf, np.eye(k), check_finite=False)
    return theta, 0.5 * (cov + cov.T), info


def _cho(a: np.ndarray, what: str) -> tuple[np.ndarray, bool]:
    try:
        return cho_factor(0.5 * (a + a.T), lower=True, check_finite=False)
    except LinAlgError:
        msg = f'{what} is not positive definite'
        raise EstimatorError(msg) from None


def _joint_covariances(chain: _Chain, lin: _Linearization, theta: np.ndarray,
                       P: np.ndarray, variances: np.ndarray, prior_info: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """``(Σθ, P_t)`` of the joint Gaussian posterior of ``(x̄, θ)`` linearized at the solution
    (§5).

    The precision of ``[x_0 … x_T; θ]`` is block tridiagonal in x with a dense θ border; the θ
    marginal is the inverse of the Schur complement ``S = Λθθ − Λxθᵀ Λxx⁻¹ Λxθ`` and the pose
    marginals are ``[Λxx⁻¹]_tt + Y_t Σθ Y_tᵀ`` with ``Y = Λxx⁻¹ Λxθ``: ``O(T K² + K³)``.
    """
    mean = lin.mean
    t1, k = mean.shape
    g = np.einsum('tkj,k->tj', lin.jac, theta)
    w = lin.weight / (np.maximum(lin.relief - _quad2(g, P), 0.0) + variances)
    diag = chain.diag + (g[:, :, None] * g[:, None, :]) * w[:, None, None]
    cb = block_tridiagonal_factor(diag, chain.sub)
    border = ((g * w[:, None])[:, :, None] * mean[:, None, :]).reshape(2 * t1, k)
    y = cho_solve_banded((cb, True), border, check_finite=False)
    schur = prior_info + (mean * w[:, None]).T @ mean - border.T @ y
    cf = _cho(schur, 'the joint posterior precision of theta')
    theta_cov = cho_solve(cf, np.eye(k), check_finite=False)
    theta_cov = 0.5 * (theta_cov + theta_cov.T)
    yb = y.reshape(t1, 2, k)
    coupling = np.einsum('tik,tjk->tij', yb @ theta_cov, yb)
    states_cov = _marginals_from_factor(cb) + coupling
    return theta_cov, 0.5 * (states_cov + np.swapaxes(states_cov, -1, -2))


def check_start(record: object, x0_mean: object, x0_cov: object) -> tuple[np.ndarray,
                                                                         np.ndarray]:
    """A refinement's record and first-position prior, checked: ``(μx0 (2,) m, Σx0 (2, 2) m²)``.

    Raises:
        ValidationError: ``record`` is not a :class:`~wiener_mapping.record.Record` or the
            prior is not a 2-vector with a PSD covariance.
    """
    if not isinstance(record, Record):
        msg = f'record: expected a Record, got {type(record).__name__}'
        raise ValidationError(msg)
    return (as_float_array(x0_mean, 'x0_mean', shape=(2,)),
            as_covariance(x0_cov, 'x0_cov', 2, allow_singular=True))


def refine_survey(model: MapModel, record: Record, x0_mean: object, x0_cov: object,
                  theta_mean: object, theta_cov: object, process_noise: object, *,
                  initial_states: object | None = None,
                  initial_states_cov: object | None = None,
                  initial_theta: object | None = None, initial_theta_cov: object | None = None,
                  saturation: float | None = 2.0, epsilon: float = 1e-4,
                  max_iterations: int = 100, acceleration: str = 'coupled',
                  moments: str = 'auto',
                  should_stop: Callable[[], bool] | None = None) -> SurveyEstimate:
    """Refine a whole survey record: smoothed trajectory, θ and their covariances.

    Args:
        model: the map model (K features), used through ``point_moments`` only.
        record: the accepted (displacement, depth) pairs.
        x0_mean, x0_cov: prior of the first position (m, m²).
        theta_mean, theta_cov: prior moments of θ (m, m²), e.g. the prior box's.
        process_noise: density ``Q`` (m²/s; ``Σw = Q·dt`` per step).
        initial_states, initial_states_cov: ``(T+1, 2)``, ``(T+1, 2, 2)``: the first
            linearization point (e.g. the online filter's path); default dead reckoning.
        initial_theta, initial_theta_cov: the first θ moments (e.g. the online filter's final
            estimate); default the prior.
        saturation: robust threshold κ in standard deviations (None: plain Gaussian).
        epsilon: convergence threshold (m) on ``‖θ_em − θ̂‖``, the step the parameter step
            would take from the current θ̂ (Algorithm 1's ``‖θ̂⁽ᵏ⁾ − θ̂⁽ᵏ⁻¹⁾‖``).
        max_iterations: alternation cap.
        acceleration: ``'coupled'`` (the coupled step with Anderson acceleration, §4),
            ``'anderson'`` (the plain alternation with Anderson acceleration) or ``'none'``
            (the plain alternation; for studies of the convergence).
        moments: the feature moments of a depth, :data:`MOMENTS`: ``'dbs'`` (exact under the
            Gaussian marginal), ``'point'`` (first order in ``P``, for models with hundreds
            of terms) or ``'auto'`` (``'point'`` above :data:`POINT_MOMENTS_MIN_TERMS` terms).
        should_stop: polled once per iteration; returning True raises
            :class:`RefineCancelled`.

    Raises:
        ValidationError: invalid arguments.
        EstimatorError: the record is numerically degenerate (the message says why); the
            result is never non-finite.
        RefineCancelled: ``should_stop`` returned True.
    """
    t_start = time.perf_counter()
    model = check_model(model)
    mx0, px0 = check_start(record, x0_mean, x0_cov)
    k, t1 = model.size, len(record)
    mu0 = as_float_array(theta_mean, 'theta_mean', shape=(k,))
    sig0 = as_covariance(theta_cov, 'theta_cov', k)
    q = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
    eps = as_positive(epsilon, 'epsilon')
    cap = as_int(max_iterations, 'max_iterations', 1)
    as_choice(acceleration, 'acceleration', ACCELERATIONS)
    as_choice(moments, 'moments', MOMENTS)
    if moments == 'auto':
        moments = 'point' if k > POINT_MOMENTS_MIN_TERMS else 'dbs'
    kappa = None if saturation is None else as_positive(saturation, 'saturation')
    chain = _Chain(record, mx0, px0, q)
    m = (chain.dead_reckoning if initial_states is None
         else as_float_array(initial_states, 'initial_states', shape=(t1, 2)))
    P = (chain.dead_reckoning_cov if initial_states_cov is None
         else as_covariance(initial_states_cov, 'initial_states_cov', 2, allow_scalar=False,
                            allow_diagonal=False, allow_singular=True, batch=True))
    if P.shape != (t1, 2, 2):
        msg = f'initial_states_cov: expected shape ({t1}, 2, 2), got {P.shape}'
        raise ValidationError(msg)
    theta = mu0 if initial_theta is None else as_float_array(initial_theta, 'initial_theta',
                                                             shape=(k,))
    sig = sig0 if initial_theta_cov is None else as_covariance(initial_theta_cov,
                                                               'initial_theta_cov', k)
    prior_info = cho_solve(_cho(sig0, 'theta_cov'), np.eye(k))
    prior_info = 0.5 * (prior_info + prior_info.T)
    try:
        with np.errstate(over='raise', invalid='raise', divide='raise', under='ignore'):
            return _iterate(model, record, chain, m, P, theta, sig, prior_info,
                            prior_info @ mu0, kappa, eps, cap, acceleration, moments,
                            should_stop, t_start)
    except FloatingPointError as exc:
        msg = f'refinement: floating-point {exc} (the record is numerically degenerate)'
        raise EstimatorError(msg) from None


def _coupled_step(chain: _Chain, lin: _Linearization, theta: np.ndarray, sig: np.ndarray,
                  m: np.ndarray, P: np.ndarray, depths: np.ndarray, variances: np.ndarray,
                  prior_info: np.ndarray, prior_eta: np.ndarray, coupled: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                             np.ndarray]:
    """One alternation with the coupling of the two steps (docs/refinement.md §4).

    The EM parameter step gives ``θ_em`` and ``Σθ``; the state step at the current θ̂ gives
    ``m_s`` and the marginals. The plain alternation moves θ̂ and m separately; here both
    move by the (damped) Newton step of the two stationarity conditions linearized together:
    with the state precision ``Λ``, the parameter information ``Λθ`` and the coupling blocks
    ``B_t = g_t μφ_tᵀ / Ω_t`` (state step) and ``B'_t = ρ_t g_t μφ_tᵀ / r_t`` (parameter step),
    ``δ = S⁻¹(Λθ(θ_em − θ̂) − B'ᵀ(m_s − m))``, ``S = Λθ − B'ᵀΛ⁻¹B``, and
    ``m' = m_s − Λ⁻¹B δ``. With ``coupled=False`` it is the plain alternation
    ``(θ_em, m_s)``.

    Returns:
        ``(θ̂', m', Σθ, P, θ_em, m_s)``.
    """
    t1, k = m.shape[0], theta.shape[0]
    theta_em, sig_new, info = _parameter_step(lin, depths, variances, prior_info, prior_eta)
    m_s, p_new, cb, g, w = _state_step(chain, lin, theta, sig, m, P, depths, variances,
                                       marginals=True)
    assert p_new is not None
    if not coupled:
        return theta_em, m_s, sig_new, p_new, theta_em, m_s
    wr = lin.weight / variances
    border = ((g * w[:, None])[:, :, None] * lin.mean[:, None, :]).reshape(2 * t1, k)
    border_em = ((g * wr[:, None])[:, :, None] * lin.mean[:, None, :]).reshape(2 * t1, k)
    y = cho_solve_banded((cb, True), border, check_finite=False)            # Λ⁻¹B
    rhs = info @ (theta_em - theta) - border_em.T @ (m_s - m).reshape(2 * t1)
    try:
        delta = COUPLED_DAMPING * np.linalg.solve(info - border_em.T @ y, rhs)
    except LinAlgError:
        msg = 'the coupled step is singular'
        raise EstimatorError(msg) from None
    return theta + delta, m_s - (y @ delta).reshape(t1, 2), sig_new, p_new, theta_em, m_s


def _iterate(model: MapModel, record: Record, chain: _Chain, m: np.ndarray, P: np.ndarray,
             theta: np.ndarray, sig: np.ndarray, prior_info: np.ndarray, prior_eta: np.ndarray,
             kappa: float | None, eps: float, cap: int, acceleration: str, moments: str,
             should_stop: Callable[[], bool] | None, t_start: float) -> SurveyEstimate:
    """The accelerated alternation of :func:`refine_survey` on checked arguments."""
    y, r = record.depths, record.variances
    k = theta.shape[0]
    norms: list[float] = []
    converged = False
    xs: list[np.ndarray] = []       # Anderson: iterates and their images under the map
    gs: list[np.ndarray] = []
    best = math.inf
    it = 0
    for it in range(1, cap + 1):
        if should_stop is not None and should_stop():
            msg = f'refinement cancelled at iteration {it}'
            raise RefineCancelled(msg)
        lin = _linearize(model, m, P, theta, sig, y, r, kappa, moments)
        t_new, m_new, sig, P, theta_em, m_s = _coupled_step(chain, lin, theta, sig, m, P, y, r,
                                                       prior_info, prior_eta,
                                                       acceleration == 'coupled')
        # converged: θ̂ is a fixed point of the alternation (its parameter step stays put)
        step = float(np.linalg.norm(theta_em - theta))
        norms.append(step)
        if step < eps:
            # the path is the state step's at the converged θ̂ (P is its marginals), as
            # Algorithm 1 ends: m itself may still lag, e.g. when θ̂ starts at its fixed point
            converged = True
            m = m_s
            break
        if acceleration == 'none':
            theta, m = t_new, m_new
            continue
        # Anderson acceleration (type II) of (θ̂, m) -> (θ̂', m'); restart when it stops helping
        x = np.concatenate([theta, m.ravel()])
        gx = np.concatenate([t_new, m_new.ravel()])
        res = float(np.linalg.norm(gx - x))
        if xs and res > best:
            xs, gs = [], []
        best = min(best, res) if xs else res
        xs.append(x)
        gs.append(gx)
        if len(xs) > ANDERSON_MEMORY + 1:
            xs.pop(0)
            gs.pop(0)
        if len(xs) < 2:
            theta, m = t_new, m_new
            continue
        f = np.stack([g_ - x_ for g_, x_ in zip(gs, xs)], axis=1)
        gamma = np.linalg.lstsq(np.diff(f, axis=1), f[:, -1], rcond=None)[0]
        xa = gs[-1] - np.diff(np.stack(gs, axis=1), axis=1) @ gamma
        theta, m = xa[:k], xa[k:].reshape(m.shape)
    lin = _linearize(model, m, P, theta, sig, y, r, kappa, moments)
    theta_cov, states_cov = _joint_covariances(chain, lin, theta, P, r, prior_info)
    out = (theta, theta_cov, m, states_cov)
    if not all(np.all(np.isfinite(a)) for a in out):
        msg = f'refinement produced a non-finite estimate at iteration {it}'
        raise EstimatorError(msg)
    return SurveyEstimate(theta=theta, theta_cov=theta_cov, states=m, states_cov=states_cov,
                          weights=lin.weight, iterations=it, converged=converged,
                          step_norms=np.array(norms), seconds=time.perf_counter() - t_start)


__all__ = ['ACCELERATIONS', 'ANDERSON_MEMORY', 'COUPLED_DAMPING', 'MOMENTS',
           'POINT_MOMENTS_MIN_TERMS', 'RefineCancelled', 'SurveyEstimate',
           'block_tridiagonal_factor', 'block_tridiagonal_marginals', 'check_start', 'refine_survey']

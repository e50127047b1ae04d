"""Batch dual state-parameter estimator (docs/model.md §4, thesis Algorithm 1, Section 3-5).

Alternates two affine MMSE estimators until ``‖θ̂⁽ᵏ⁾ - θ̂⁽ᵏ⁻¹⁾‖ < ε``:

* the parameter step (eq. 3-19) conditions the *prior* θ moments on the DBS of the current state
  estimate, ``θ̂ = μθ + ΣθΦ̂ (Φ̂ᵀΣθΦ̂ + M + Σv)⁻¹ (ȳ - Φ̂ᵀμθ)``;
* the state step (eq. 3-20) conditions the *dead-reckoning prior* of the trajectory on the
  previous parameter estimate, ``x̂ = m0 + Σxy Syy⁻¹ (ȳ - Φ0ᵀθ̂)``.

Each iteration uses only iteration ``k-1`` quantities. All solves are Cholesky solves; every
``(T+1) × (T+1)`` contraction of the DBS is formed block-wise (see :mod:`wiener_mapping.models.moments`).
Cost per iteration is ``O(T² N²)`` for the contractions plus ``O(T³)`` for the factorizations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular

from wiener_mapping.models.base import MapModel, check_model
from wiener_mapping.errors import EstimatorError, ValidationError
from wiener_mapping.record import Record
from wiener_mapping.validation import as_covariance, as_float_array, as_positive


@dataclass(frozen=True)
class DualResult:
    """Output of :func:`dual_estimate`.

    Attributes:
        theta: ``(K,)`` parameter estimate θ̂.
        theta_cov: ``(K, K)`` its covariance Σθ̂.
        states: ``(T+1, 2)`` trajectory estimate x̂ in metres.
        states_cov: ``(2(T+1), 2(T+1))`` joint trajectory covariance, ordered ``[x_0; x_1; …]``.
        iterations: number of iterations run.
        converged: whether ``‖θ̂⁽ᵏ⁾ - θ̂⁽ᵏ⁻¹⁾‖ < ε`` was reached within the cap.
        step_norms: ``‖θ̂⁽ᵏ⁾ - θ̂⁽ᵏ⁻¹⁾‖`` per iteration.
        seconds: wall time.
    """

    theta: np.ndarray
    theta_cov: np.ndarray
    states: np.ndarray
    states_cov: np.ndarray
    iterations: int
    converged: bool
    step_norms: np.ndarray = field(repr=False)
    seconds: float = 0.0

    def state_marginals(self) -> np.ndarray:
        """``(T+1, 2, 2)`` same-time covariance blocks of :attr:`states_cov`."""
        t1 = self.states.shape[0]
        blocks = self.states_cov.reshape(t1, 2, t1, 2)
        return blocks[np.arange(t1), :, np.arange(t1), :]


def _cholesky(S: np.ndarray, what: str) -> tuple[np.ndarray, bool]:
    try:
        return cho_factor(S, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        msg = f'{what} is not positive definite; the record is numerically degenerate'
        raise EstimatorError(msg) from None


def affine_parameter_step(phi_mean: np.ndarray, m_contraction: np.ndarray, depths: np.ndarray,
                          variances: np.ndarray, theta_mean: np.ndarray,
                          theta_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Affine MMSE parameter estimate given trajectory DBS (thesis eq. 3-11 / 3-19, docs/model.md §4).

    ``θ̂ = μθ + ΣθΦ̂ S⁻¹ (ȳ - Φ̂ᵀμθ)``, ``Σθ̂ = Σθ - ΣθΦ̂ S⁻¹ Φ̂ᵀΣθ`` with
    ``S = Φ̂ᵀΣθΦ̂ + M + Σv``. With a zero state covariance ``M = 0`` and this is Bayesian linear
    regression.

    Args:
        phi_mean: ``(T+1, K)`` rows ``μφ^t``.
        m_contraction: ``(T+1, T+1)`` ``M^{tt'} = tr(Σφ^{tt'} (Σθ + μθμθᵀ))``.
        depths: ``(T+1,)`` measurements.
        variances: ``(T+1,)`` measurement-noise variances.
        theta_mean, theta_cov: prior moments of θ.
    """
    S = phi_mean @ theta_cov @ phi_mean.T + m_contraction + np.diag(variances)
    cf = _cholesky(S, 'the parameter-step innovation covariance')
    sp = theta_cov @ phi_mean.T                          # (K, T1)
    gain_t = cho_solve(cf, sp.T, check_finite=False)     # S⁻¹ Φ̂ᵀ Σθ, (T1, K)
    theta = theta_mean + gain_t.T @ (depths - phi_mean @ theta_mean)
    cov = theta_cov - sp @ gain_t
    return theta, 0.5 * (cov + cov.T)


def dual_estimate(basis: MapModel, record: Record, x0_mean: object, x0_cov: object,
                  theta_mean: object, theta_cov: object, process_noise: object, *,
                  epsilon: float = 1e-4, max_iterations: int = 500) -> DualResult:
    """Run the dual state-parameter estimator (thesis Algorithm 1, docs/model.md §4) on ``record``.

    Args:
        basis: The map model (K features; e.g. the thesis's FourierBasis).
        record: Displacements, step lengths, depths and their variances.
        x0_mean: ``(2,)`` prior mean of the first position, metres.
        x0_cov: ``2×2`` prior covariance of the first position, m² (scalar or diagonal accepted).
        theta_mean: ``(K,)`` prior mean μθ.
        theta_cov: ``K×K`` prior covariance Σθ (positive definite).
        process_noise: process-noise density ``Q`` in m²/s (``Σw = Q·dt`` per step); scalar,
            diagonal or 2×2.
        epsilon: convergence threshold on ``‖θ̂⁽ᵏ⁾ - θ̂⁽ᵏ⁻¹⁾‖`` (thesis: 1e-4).
        max_iterations: iteration cap.

    Returns:
        A :class:`DualResult`.

    Raises:
        ValidationError: invalid arguments.
        EstimatorError: a covariance became numerically indefinite or an operation overflowed
            (the message says which); the result is never non-finite. Any position
            covariance is handled, up to 10⁸ m² and beyond (a window that starts without a fix
            or holds a long data gap).
    """
    t_start = time.perf_counter()
    basis = check_model(basis, 'basis')
    k = basis.size
    mx0 = as_float_array(x0_mean, 'x0_mean', shape=(2,))
    px0 = as_covariance(x0_cov, 'x0_cov', 2, allow_singular=True)
    mu_th = as_float_array(theta_mean, 'theta_mean', shape=(k,))
    sig_th = as_covariance(theta_cov, 'theta_cov', k)
    qw = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
    eps = as_positive(epsilon, 'epsilon')
    if int(max_iterations) != max_iterations or max_iterations < 1:
        msg = f'max_iterations: expected a positive integer, got {max_iterations!r}'
        raise ValidationError(msg)
    if not isinstance(record, Record):
        msg = f'record: expected a Record, got {type(record).__name__}'
        raise ValidationError(msg)

    try:
        # Floating-point trouble becomes a reason, never a raw numpy warning or a NaN; an
        # underflow (a feature decorrelated by a large covariance) is the exact limit.
        with np.errstate(over='raise', invalid='raise', divide='raise', under='ignore'):
            return _iterate(basis, record, mx0, px0, mu_th, sig_th, qw, eps,
                            int(max_iterations), t_start)
    except FloatingPointError as exc:
        msg = (f'dual estimator: floating-point {exc} (the window is numerically degenerate; '
               'its priors may have diverged)')
        raise EstimatorError(msg) from None


def _iterate(basis: MapModel, record: Record, mx0: np.ndarray, px0: np.ndarray,
             mu_th: np.ndarray, sig_th: np.ndarray, qw: np.ndarray, eps: float,
             max_iterations: int, t_start: float) -> DualResult:
    """The iterations of :func:`dual_estimate` on checked arguments."""
    y = record.depths
    t1 = len(record)
    # Dead-reckoning trajectory prior: Cov(x_t, x_t') = Σx0 + min(τ_t, τ_t')·Q (A = I).
    m0 = record.dead_reckoning(mx0)
    tau = record.times
    same0 = px0 + tau[:, None, None] * qw
    tmin = np.minimum.outer(tau, tau)
    p0 = (px0[None, :, None, :] + tmin[:, None, :, None] * qw[None, :, None, :]).reshape(2 * t1, 2 * t1)
    dbs0 = basis.random_walk_moments(m0, same0)
    phi0 = dbs0.mean                       # (T1, K)
    c0 = dbs0.jacobian                     # (T1, K, 2)
    sv = np.diag(record.variances)

    # Parameter-step constants: the prior θ moments are used at every iteration (eq. 3-19).
    q_prior = sig_th + np.outer(mu_th, mu_th)

    theta_prev, sig_prev = mu_th.copy(), sig_th.copy()
    dbs = dbs0
    xhat, phat = m0, p0
    norms: list[float] = []
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        # --- parameter step with DBS^(k-1) and the prior θ moments
        theta_new, sig_new = affine_parameter_step(dbs.mean, dbs.contract(q_prior), y,
                                                   record.variances, mu_th, sig_th)

        # --- state step with the trajectory prior and (θ^(k-1), Σθ^(k-1))
        g = np.einsum('tkj,k->tj', c0, theta_prev)        # (T1, 2) = C0_tᵀ θ̂
        sxy = (p0.reshape(2 * t1, t1, 2) * g[None, :, :]).sum(axis=2)   # P0 G, (2T1, T1)
        syy = (dbs0.contract(sig_prev + np.outer(theta_prev, theta_prev))
               + phi0 @ sig_prev @ phi0.T + sv)
        cy = _cholesky(syy, 'the state-step innovation covariance')
        resid = y - phi0 @ theta_prev
        xhat = m0 + (sxy @ cho_solve(cy, resid, check_finite=False)).reshape(t1, 2)
        half = solve_triangular(cy[0], sxy.T, lower=True, check_finite=False)  # L⁻¹ Σxyᵀ
        phat = p0 - half.T @ half

        step = float(np.linalg.norm(theta_new - theta_prev))
        norms.append(step)
        theta_prev, sig_prev = theta_new, sig_new
        if not (np.all(np.isfinite(theta_prev)) and np.all(np.isfinite(xhat))
                and np.all(np.isfinite(sig_prev)) and np.all(np.isfinite(phat))):
            msg = f'dual estimator produced a non-finite estimate at iteration {it}'
            raise EstimatorError(msg)
        if step < eps:
            converged = True
            break
        dbs = basis.trajectory_moments(xhat, phat)

    return DualResult(theta=theta_prev, theta_cov=sig_prev, states=xhat, states_cov=phat,
                      iterations=it, converged=converged, step_norms=np.array(norms),
                      seconds=time.perf_counter() - t_start)

"""Particle smoothing EM, PSEM (thesis Algorithm 5, docs/model.md §5): the MAP estimate of θ.

Iteration k runs a bootstrap particle filter at θ̂_{k-1}, draws smoothed trajectories by FFBSi
(:mod:`wiener_mapping.smc.particle_filter`) and solves the M-step: under the uniform prior box the
expected complete-data log-likelihood is maximized by a bounded linear least-squares problem
(:func:`psem_m_step`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

from wiener_mapping.models.base import MapModel, check_model
from wiener_mapping.models.prior import box_bounds, check_inside_box
from wiener_mapping.errors import ValidationError
from wiener_mapping.record import Record
from wiener_mapping.smc.particle_filter import check_rng, ffbsi, run_bpf, state_space
from wiener_mapping.validation import as_count, as_float_array, as_fraction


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
    lo, hi = box_bounds((lower, upper), k, 'lower, upper')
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
    # imported here: scipy.optimize would add about 0.5 s of CPU to every node start-up
    from scipy.optimize import lsq_linear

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


def psem(basis: MapModel, record: Record, x0_mean: object, x0_cov: object,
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
    basis = check_model(basis, 'basis')
    k = basis.size
    lo, hi = box_bounds(theta_prior_bounds, k)
    m = state_space(record, x0_mean, x0_cov, process_noise)
    nf = as_count(n_particles, 'n_particles')
    ns = as_count(n_smooth, 'n_smooth')
    iters = as_count(n_iterations, 'n_iterations')
    rng = check_rng(rng)
    thr = as_fraction(resample_threshold, 'resample_threshold')
    theta = (check_inside_box(theta_init, lo, hi, 'theta_init') if theta_init is not None
             else 0.5 * (lo + hi))
    hist = np.empty((iters + 1, k))
    hist[0] = theta
    lls = np.empty(iters)
    for it in range(iters):
        th = theta
        pf = run_bpf(lambda x, th=th: basis.features(x, check=False) @ th, m, nf, rng, thr)
        lls[it] = pf.log_likelihood
        trajs = ffbsi(pf, record, m.q, ns, rng)
        theta = psem_m_step(basis.features(trajs, check=False), m.depths, m.variances, lo, hi)
        hist[it + 1] = theta
    return PSEMResult(theta, hist, lls, time.perf_counter() - t_start)

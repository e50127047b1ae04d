"""Particle Gibbs with ancestor sampling, PGAS (thesis Algorithm 3, docs/model.md §5): the posterior mean
of θ, and the truncated-Gaussian sampler of its θ step.

The chain alternates ``θ | x̄, ȳ`` — a Gaussian (Bayesian linear regression, :func:`theta_conditional`)
truncated to the prior box, updated by an exact-conditional Gibbs kernel
(:func:`truncated_gaussian_gibbs`, built on :func:`truncated_normal`) — with ``x̄ | θ, ȳ`` by the
conditional particle filter with ancestor sampling
(:func:`~wiener_mapping.smc.particle_filter.conditional_pf_ancestor_sampling`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.special import log_ndtr, ndtri_exp

from wiener_mapping.models.base import MapModel, check_model
from wiener_mapping.models.prior import box_bounds, check_inside_box
from wiener_mapping.errors import ValidationError
from wiener_mapping.record import Record
from wiener_mapping.smc.particle_filter import check_rng, run_bpf, run_cpf, state_space
from wiener_mapping.smc.resampling import multinomial
from wiener_mapping.validation import as_count, as_float_array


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
    lo, hi = box_bounds((lower, upper), k, 'lower, upper')
    th = check_inside_box(th, lo, hi, 'theta')
    sweeps = as_count(n_sweeps, 'n_sweeps')
    rng = check_rng(rng)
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


def pgas(basis: MapModel, record: Record, x0_mean: object, x0_cov: object,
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
    basis = check_model(basis, 'basis')
    k = basis.size
    lo, hi = box_bounds(theta_prior_bounds, k)
    m = state_space(record, x0_mean, x0_cov, process_noise)
    nf = as_count(n_particles, 'n_particles')
    iters = as_count(n_iterations, 'n_iterations')
    burn = as_count(burn_in, 'burn_in', minimum=0)
    if burn >= iters:
        msg = f'burn_in: must be below n_iterations ({iters}), got {burn}'
        raise ValidationError(msg)
    sweeps = as_count(n_sweeps, 'n_sweeps')
    rng = check_rng(rng)
    theta = (check_inside_box(theta_init, lo, hi, 'theta_init') if theta_init is not None
             else rng.uniform(lo, hi))
    theta0 = theta.copy()
    y, var = m.depths, m.variances
    eye = np.eye(k)

    th0 = theta
    pf = run_bpf(lambda x: basis.features(x, check=False) @ th0, m, nf, rng, 1.0)
    traj = pf.trace(multinomial(pf.log_weights[-1], 1, rng))[0]

    samples = np.empty((iters, k))
    states_sum = np.zeros((m.length, 2))
    changed = np.zeros(m.length)
    for it in range(iters):
        gram, gvec = theta_conditional(basis.features(traj, check=False), y, var)
        _, vec = np.linalg.eigh(gram)
        theta = _gibbs(theta, gram, gvec, lo, hi, np.concatenate([vec, eye], axis=1), sweeps, rng)
        samples[it] = theta
        th = theta
        new = run_cpf(lambda x, th=th: basis.features(x, check=False) @ th, m, traj, nf, rng,
                      True).trajectory
        changed += np.any(new != traj, axis=1)
        traj = new
        if it >= burn:
            states_sum += traj
    kept = iters - burn
    return PGASResult(samples[burn:].mean(axis=0), samples, theta0, states_sum / kept, traj,
                      changed / iters, time.perf_counter() - t_start)

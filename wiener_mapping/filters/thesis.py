"""Parallel point filter: the online dual state-parameter estimator (docs/model.md §3, thesis Algorithm 6).

One step per (displacement, depth) pair. With ``A = I`` the time update adds the caller's
displacement (velocity × Δt or an integrated velocity stream) to the position mean and ``Q·Δt``
to its covariance; the measurement update applies the affine MMSE updates of θ and x from the same
innovation, both computed from the moments of the features at the predicted position and the
parameters *before* this step ("parallel")::

    (μφ, Σφ, C) = DBS(m⁻, P⁻)
    s  = μφᵀ Σθ μφ + tr(Σφ (Σθ + θ̂θ̂ᵀ)) + σv²,   e = y - μφᵀθ̂
    θ̂ += Σθμφ e/s,   Σθ -= Σθμφμφᵀ Σθ/s
    c  = Cᵀθ̂,   m = m⁻ + P⁻c e/s,   P = P⁻ - P⁻ccᵀP⁻/s

Every array carries optional leading batch axes, so the same code runs one filter (the node) or
many independent ones at once (Monte Carlo studies). The covariance downdates keep exact symmetry
(``vvᵀ/s`` is symmetric in floating point) and stay positive definite because
``s ≥ cᵀP⁻c + σv²`` and ``s ≥ μφᵀΣθμφ + σv²`` (Stein's lemma: the variance of h(x) dominates
that of its linear regression on x).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from wiener_mapping.filters.points import SequentialPoints
from wiener_mapping.filters.base import FilterPrior, Gaussian, UpdateInfo, check_prior, readonly
from wiener_mapping.filters.inputs import (accept_all, check_depth, check_displacement,
                                           check_extra_variance, check_step, check_variance,
                                           column, dot, frobenius, matvec, outer, vecmat)
from wiener_mapping.models.base import MapModel, check_model
from wiener_mapping.validation import as_covariance, as_positive


@dataclass(frozen=True, eq=False, slots=True)
class ThesisState:
    """State of a :class:`ThesisFilter`: independent Gaussians of θ and the position (read-only).

    Attributes:
        theta: ``(..., K)`` θ̂ (m).
        theta_cov: ``(..., K, K)`` Σθ (m²).
        position: ``(..., 2)`` position mean (m, map frame).
        position_cov: ``(..., 2, 2)`` its covariance (m²).
    """

    theta: np.ndarray
    theta_cov: np.ndarray
    position: np.ndarray
    position_cov: np.ndarray

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch axes (``()`` for one run)."""
        return self.theta.shape[:-1]


def position_noise(process_noise: np.ndarray, dt: float | np.ndarray,
                   extra_variance: float | np.ndarray) -> np.ndarray:
    """``Q·dt + extra_variance·I`` (m²) for scalars or batch-shaped ``dt`` and ``extra_variance``."""
    if isinstance(dt, float):
        noise = process_noise * dt
    else:
        noise = process_noise * dt[..., None, None]
    if isinstance(extra_variance, float):
        if extra_variance:
            noise = noise + extra_variance * np.eye(2)
    else:
        noise = noise + extra_variance[..., None, None] * np.eye(2)
    return noise


class ThesisFilter(SequentialPoints):
    """The parallel point filter (thesis Algorithm 6, docs/model.md §3) with ``A = I``.

    Args:
        model: the map model (K features).
        process_noise: density ``Q`` in m²/s (scalar, diagonal or 2×2, PSD); a step of ``dt``
            seconds adds ``Q·dt``.
        measurement_variance: default σv² in m² (an update may pass its own).
        gate: optional innovation gate in standard deviations; an update with ``|e|/√s > gate``
            is rejected (``accepted = False``) and leaves the estimate as predicted. ``None``
            (the thesis filter) accepts everything.
    """

    name: ClassVar[str] = 'thesis'
    stochastic: ClassVar[bool] = False

    def __init__(self, model: MapModel, process_noise: object, measurement_variance: float, *,
                 gate: float | None = None) -> None:
        self.model = check_model(model)
        self.process_noise = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
        readonly(self.process_noise)
        self.measurement_variance = as_positive(measurement_variance, 'measurement_variance')
        self.gate = None if gate is None else as_positive(gate, 'gate')

    def initial(self, prior: FilterPrior, batch_shape: tuple[int, ...] = ()) -> ThesisState:
        """The prior of θ and of the first position, broadcast to ``batch_shape``."""
        th, sig, m, p = check_prior(prior, self.model.size, batch_shape)
        readonly(th, sig, m, p)
        return ThesisState(th, sig, m, p)

    def predict(self, state: ThesisState, displacement: object, dt: object,
                extra_variance: object = 0.0) -> ThesisState:
        """Time update: ``m += displacement`` (m), ``P += Q·dt + extra_variance·I`` (m²)."""
        bs = state.batch_shape
        d = check_displacement(displacement, bs)
        dt = check_step(dt, bs)
        extra = check_extra_variance(extra_variance, bs)
        m = state.position + d
        p = state.position_cov + position_noise(self.process_noise, dt, extra)
        readonly(m, p)
        return ThesisState(state.theta, state.theta_cov, m, p)

    def update(self, state: ThesisState, depth: object,
               variance: object | None = None) -> tuple[ThesisState, UpdateInfo]:
        """Measurement update with depth ``y`` (m) of variance σv² (m², default: the filter's).

        Returns the new state and the innovation ``e = y − μφᵀθ̂`` with its variance ``s``; a
        gated-out run keeps its predicted state.
        """
        bs = state.batch_shape
        y = check_depth(depth, bs)
        r = check_variance(variance, self.measurement_variance, bs)
        theta, sig, m, P = state.theta, state.theta_cov, state.position, state.position_cov
        mo = self.model.point_moments(m, P, check=False)
        mu, cov, jac = mo.mean, mo.cov, mo.jacobian
        v = matvec(sig, mu)                                             # Σθ μφ
        # s = μφᵀΣθμφ + tr(Σφ(Σθ + θ̂θ̂ᵀ)) + σv²
        s = dot(mu, v) + frobenius(cov, sig) + dot(theta, matvec(cov, theta)) + r
        e = y - dot(mu, theta)
        if self.gate is None:
            ok, g = accept_all(bs), 1.0 / s
        else:
            ok = np.abs(e) <= self.gate * s ** 0.5
            if not ok.any():
                return state, UpdateInfo(e, s, ok)
            g = np.where(ok, 1.0 / s, 0.0)          # a gated run: a zero gain changes nothing
        c = vecmat(theta, jac)                      # Cᵀθ̂ with θ̂ before this step's update
        pc = matvec(P, c)
        ge = column(g * e)
        sq = column(g ** 0.5)
        vs = v * sq                                 # (v√g)(v√g)ᵀ is exactly symmetric
        pcs = pc * sq
        theta2 = theta + v * ge
        sig2 = sig - outer(vs, vs)
        m2 = m + pc * ge
        p2 = P - outer(pcs, pcs)
        readonly(theta2, sig2, m2, p2)
        return ThesisState(theta2, sig2, m2, p2), UpdateInfo(e, s, ok)

    def summary(self, state: ThesisState) -> Gaussian:
        """The state as a :class:`~wiener_mapping.filters.base.Gaussian` (zero cross-covariance)."""
        cross = np.zeros((*state.batch_shape, 2, self.model.size))
        readonly(cross)
        return Gaussian(state.position, state.position_cov, state.theta, state.theta_cov, cross)

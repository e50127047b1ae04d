"""A cloud of position particles that follows a joint filter's map (docs/health.md §5.14).

The joint filter (docs/model.md §8) carries one Gaussian over the position. Where the seabed's
curvature under its position uncertainty breaks its linearization it can slide a lattice
period with a small covariance (docs/health.md §5.7), while a particle filter against a known
map keeps the track. :class:`PositionCloud` is that particle filter against the joint filter's
*current map marginal* ``θ ~ N(θ̂, Σθ)``: it learns no map. Each of its ``N`` particles is a
position, propagated with the displacement and the process noise of the joint filter and
weighted by the predictive likelihood of each depth,

    p(y | xᵢ) = (1 − ε) N(y; φ(xᵢ)ᵀθ̂, φ(xᵢ)ᵀΣθφ(xᵢ) + r) + ε / W,

(``ε`` outliers uniform over ``W`` metres), with systematic resampling when the effective
sample size drops below half the particles. :meth:`PositionCloud.main_mode` finds the heaviest
mode of the cloud (a density peak of a histogram, refined by mean shift within a radius) and
:meth:`PositionCloud.distance` is the squared Mahalanobis distance of a Gaussian position
estimate from it, which the pipeline tests against ``χ²₂(1 − α)`` to re-centre the joint filter
(:class:`~wiener_mapping.stream.mapper.OnlineMapper`).

Everything is vectorized over the particles; one update costs one evaluation of the features
at ``N`` points and ``O(N K²)`` for the variances.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.thesis import position_noise
from wiener_mapping.models.base import MapModel
from wiener_mapping.smc.resampling import (effective_sample_size, normalize_log_weights,
                                           systematic_resample)
from wiener_mapping.validation import as_covariance, as_float_array, as_int, as_real

#: Largest histogram the mode search builds (cells); a wider cloud gets coarser cells.
_MAX_CELLS = 65_536
#: Mean-shift steps of the mode search (each one moves the centre to the mean within the radius).
_SHIFT_STEPS = 3


@dataclass(frozen=True)
class CloudMode:
    """The heaviest mode of a cloud.

    Attributes:
        weight: share of the cloud's weight within the radius of the mode's mean.
        mean: ``(2,)`` weighted mean of those particles (m).
        cov: ``(2, 2)`` their weighted covariance (m²).
    """

    weight: float
    mean: np.ndarray
    cov: np.ndarray


class PositionCloud:
    """Position particles weighted by the depths against a Gaussian map marginal.

    Args:
        model: the map model (its ``features``).
        process_noise: density ``Q`` in m²/s (scalar, diagonal or 2×2), as the joint filter's.
        particles: ``N``.
        outlier_probability: ``ε`` of the likelihood's uniform component.
        outlier_width: ``W`` in metres.
        seed: seed of the random numbers (propagation and resampling).
    """

    def __init__(self, model: MapModel, process_noise: object, particles: int, *,
                 outlier_probability: float, outlier_width: float, seed: int = 0) -> None:
        self.model = model
        self.process_noise = as_covariance(process_noise, 'process_noise', 2,
                                           allow_singular=True)
        self.n = as_int(particles, 'particles', 1)
        eps = as_real(outlier_probability, 'outlier_probability', minimum=0.0, maximum=1.0,
                      open_maximum=True)
        width = as_real(outlier_width, 'outlier_width', minimum=0.0, open_minimum=True)
        self._log_in = math.log1p(-eps) - 0.5 * math.log(2.0 * math.pi)
        self._log_out = math.log(eps / width) if eps > 0.0 else -math.inf
        self._rng = np.random.default_rng(as_int(seed, 'seed', 0))
        self.particles = np.zeros((self.n, 2))
        self.log_weights = np.full(self.n, -math.log(self.n))
        self._phi = np.empty((self.n, model.size))
        self.resamples = 0

    def start(self, mean: object, cov: object) -> None:
        """Draw the particles from ``N(mean, cov)`` with equal weights."""
        m = as_float_array(mean, 'mean', shape=(2,))
        P = as_covariance(cov, 'cov', 2, allow_singular=True)
        self.particles = m + self._rng.standard_normal((self.n, 2)) @ _factor(P).T
        self.log_weights = np.full(self.n, -math.log(self.n))

    def predict(self, displacement: object, dt: float, extra_variance: float = 0.0) -> None:
        """Move every particle by ``displacement`` plus its own draw of the process noise
        ``Q·dt + extra_variance·I`` (the joint filter's time update, docs/model.md §8)."""
        d = as_float_array(displacement, 'displacement', shape=(2,))
        noise = position_noise(self.process_noise, float(dt), float(extra_variance))
        self.particles = self.particles + d
        if np.any(noise):
            self.particles += self._rng.standard_normal((self.n, 2)) @ _factor(noise).T

    def update(self, depth: float, variance: float, theta: np.ndarray,
               theta_cov: np.ndarray) -> float:
        """Weigh the particles by one depth against the map ``N(theta, theta_cov)``, resample
        when the effective sample size is below ``N/2``; returns the effective sample size
        after the weighting (before any resampling)."""
        phi = self.model.features(self.particles, out=self._phi, check=False)
        mu = phi @ theta
        s = np.einsum('nk,nk->n', phi @ theta_cov, phi)
        s += variance
        e = depth - mu
        ll = self._log_in - 0.5 * (np.log(s) + e * e / s)
        if self._log_out > -math.inf:
            ll = np.logaddexp(ll, self._log_out)
        lw = self.log_weights + ll
        if not np.isfinite(lw).any():
            # no particle explains the depth at all: a depth the cloud cannot use
            return float(self.n)
        self.log_weights, w = normalize_log_weights(np.where(np.isfinite(lw), lw, -np.inf))
        ess = float(effective_sample_size(w))
        if ess < 0.5 * self.n:
            idx = systematic_resample(self.log_weights, self._rng)
            self.particles = self.particles[idx]
            self.log_weights = np.full(self.n, -math.log(self.n))
            self.resamples += 1
        return ess

    def weights(self) -> np.ndarray:
        """Normalized weights ``(N,)``."""
        return normalize_log_weights(self.log_weights)[1]

    def main_mode(self, radius: float) -> CloudMode:
        """The heaviest mode: the densest cell of a histogram of cell size ``radius`` summed
        over its 3×3 neighbourhood, then mean shift within ``radius`` of the centre."""
        r = as_real(radius, 'radius', minimum=0.0, open_minimum=True)
        p, w = self.particles, self.weights()
        lo = p.min(axis=0)
        span = p.max(axis=0) - lo
        cell = max(r, float(np.sqrt(np.prod(span + r) / _MAX_CELLS)))
        ij = np.floor((p - lo) / cell).astype(np.intp)
        nx, ny = (ij.max(axis=0) + 1).tolist()
        hist = np.bincount(ij[:, 0] * ny + ij[:, 1], weights=w, minlength=nx * ny)
        padded = np.pad(hist.reshape(nx, ny), 1)
        box = sum(padded[a:a + nx, b:b + ny] for a in range(3) for b in range(3))
        cx, cy = np.unravel_index(int(np.argmax(box)), box.shape)
        centre = lo + (np.array([cx, cy]) + 0.5) * cell
        for _ in range(_SHIFT_STEPS):
            inside = np.einsum('ni,ni->n', p - centre, p - centre) <= r * r
            total = float(w[inside].sum())
            if total <= 0.0:
                break
            centre = (w[inside] @ p[inside]) / total
        inside = np.einsum('ni,ni->n', p - centre, p - centre) <= r * r
        wi = w[inside]
        total = float(wi.sum())
        dev = p[inside] - centre
        cov = (dev.T * wi) @ dev / total if total > 0.0 else np.zeros((2, 2))
        return CloudMode(total, centre, 0.5 * (cov + cov.T))

    @staticmethod
    def distance(mode: CloudMode, position: np.ndarray, position_cov: np.ndarray) -> float:
        """``(x − m)ᵀ (P + Pₘ)⁻¹ (x − m)`` of a position estimate ``N(x, P)`` from the mode
        ``N(m, Pₘ)`` (a Cholesky solve; ∞ when ``P + Pₘ`` is not positive definite)."""
        d = np.asarray(position, dtype=float) - mode.mean
        S = np.asarray(position_cov, dtype=float) + mode.cov
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            return math.inf
        z = np.linalg.solve(L, d)
        return float(z @ z)


def _factor(cov: np.ndarray) -> np.ndarray:
    """A square root ``L`` with ``L Lᵀ = cov`` of a PSD 2×2 (eigen, so a singular one works)."""
    vals, vecs = np.linalg.eigh(cov)
    if vals.min() < -1e-12 * max(vals.max(), 1.0):
        msg = f'covariance is not positive semi-definite (eigenvalues {vals.tolist()})'
        raise ValidationError(msg)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


__all__ = ['CloudMode', 'PositionCloud']

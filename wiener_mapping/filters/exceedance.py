"""The probability that the position lies farther than a radius from the published one.

The accuracy test of the health monitor (docs/health.md §2) asks, for the user's accuracy
``r`` (m), how likely the truth is more than ``r`` from the *published* position ``x̂``. For a
filter whose position posterior is a Gaussian sum ``Σ_i w_i N(m_i, P_i)`` that is exactly

    P(‖x − x̂‖ > r) = Σ_i w_i · P(‖b_i + e_i‖ > r),   b_i = m_i − x̂,   e_i ~ N(0, P_i),

each term the tail of a non-central quadratic form in two dimensions (docs/bank.md §4). In the
eigenbasis of ``P_i = U diag(λ₁, λ₂) Uᵀ`` (``λ₁ ≥ λ₂``), with ``c = Uᵀ b_i`` and ``u`` the
coordinate along the major axis, the probability inside the disk is one integral over ``u``
with the minor axis in closed form:

    P(inside) = ∫_{−r}^{r} N(u; c₁, λ₁) [Φ((h − c₂)/√λ₂) − Φ((−h − c₂)/√λ₂)] du,   h = √(r² − u²),

evaluated by Gauss–Legendre quadrature after ``u = r sin t`` (which removes the square root's
infinite slope at ``u = ±r``), over the part of ``[−r, r]`` within ``±8 √λ₁`` of ``c₁`` (the
density outside it is below e⁻³² ≈ 10⁻¹⁴ of its peak). For a round ``P = λ I`` the result is the
non-central χ² tail ``P(χ²₂(‖b‖²/λ) > r²/λ)`` (the Marcum Q-function), and for ``b = 0`` it is
``exp(−r²/(2λ))`` (``test/filters/test_exceedance.py``).
"""

from __future__ import annotations

from typing import Final

import numpy as np
from scipy.special import ndtr

from wiener_mapping.errors import ValidationError

#: Gauss–Legendre nodes of the quadrature over the major axis: the integrand is smooth after
#: the sine substitution, so 64 nodes give the probability to within 10⁻⁹ on the
#: tested cases (``test/filters/test_exceedance.py``).
QUADRATURE_NODES: Final = 64
#: Half-width of the major axis's integration range around the mean, in standard deviations.
_SPAN = 8.0
_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(QUADRATURE_NODES)


def disk_exceedance(offsets: object, covariances: object, radius: float) -> np.ndarray:
    """``P(‖b + e‖ > r)`` for ``e ~ N(0, P)`` (module docstring): ``offsets`` ``b`` ``(..., 2)``
    (m), ``covariances`` ``P`` ``(..., 2, 2)`` (m², symmetric positive semi-definite),
    ``radius`` ``r`` (m, > 0); returns ``(...)`` probabilities in [0, 1]: 1 where an offset
    or a variance is infinite (and none is NaN), NaN where one is NaN, without warnings."""
    r = float(radius)
    if not r > 0.0:
        msg = f'radius: expected a positive radius in m, got {radius}'
        raise ValidationError(msg)
    b = np.asarray(offsets, dtype=float)
    P = np.asarray(covariances, dtype=float)
    nan = np.isnan(P).any(axis=(-2, -1)) | np.isnan(b).any(axis=-1)
    unbounded = ~np.isfinite(P).all(axis=(-2, -1)) | ~np.isfinite(b).all(axis=-1)
    if np.any(unbounded):
        # a lost filter's covariance can overflow: the truth is then anywhere, so outside the
        # disk with probability 1; a NaN tells nothing. The quadrature runs on finite stand-ins.
        inside = np.asarray(_finite_exceedance(np.where(np.isfinite(b), b, 0.0),
                                               np.where(np.isfinite(P), P, 0.0), r))
        return np.where(nan, np.nan, np.where(unbounded, 1.0, inside))
    return _finite_exceedance(b, P, r)


def _finite_exceedance(b: np.ndarray, P: np.ndarray, r: float) -> np.ndarray:
    """:func:`disk_exceedance` of finite offsets and covariances."""
    a, d = P[..., 0, 0], P[..., 1, 1]
    off = 0.5 * (P[..., 0, 1] + P[..., 1, 0])
    # the eigen-decomposition of a symmetric 2×2 in closed form: λ = (a + d)/2 ± ρ, the major
    # axis at the angle φ = ½ atan2(2 P₀₁, a − d)
    mid = 0.5 * (a + d)
    rho = np.hypot(0.5 * (a - d), off)
    s1 = np.sqrt(np.maximum(mid + rho, 0.0))
    s2 = np.sqrt(np.maximum(mid - rho, 0.0))
    phi = 0.5 * np.arctan2(2.0 * off, a - d)
    cos, sin = np.cos(phi), np.sin(phi)
    c1 = cos * b[..., 0] + sin * b[..., 1]                      # along the major axis
    c2 = cos * b[..., 1] - sin * b[..., 0]                      # along the minor axis
    # a degenerate axis: floor its standard deviation far below the radius (Φ becomes a step)
    tiny = 1e-12 * r
    s1, s2 = np.maximum(s1, tiny), np.maximum(s2, tiny)
    lo = np.clip(c1 - _SPAN * s1, -r, r)
    hi = np.clip(c1 + _SPAN * s1, -r, r)
    t_lo, t_hi = np.arcsin(lo / r), np.arcsin(hi / r)
    half = 0.5 * (t_hi - t_lo)
    t = (0.5 * (t_hi + t_lo))[..., None] + half[..., None] * _NODES      # (..., n)
    u, h = r * np.sin(t), r * np.cos(t)
    z = (u - c1[..., None]) / s1[..., None]
    density = np.exp(-0.5 * z * z) / (np.sqrt(2.0 * np.pi) * s1[..., None])
    cs2 = c2[..., None]
    minor = ndtr((h - cs2) / s2[..., None]) - ndtr((-h - cs2) / s2[..., None])
    inside = half * np.einsum('...n,n->...', density * minor * h, _WEIGHTS)
    return np.clip(1.0 - inside, 0.0, 1.0)


def mixture_exceedance(weights: object, means: object, covariances: object, centre: object,
                       radius: float) -> float:
    """``Σ_i w_i P(‖x_i − x̂‖ > r)`` for the Gaussian sum ``Σ_i w_i N(m_i, P_i)`` about the
    published position ``x̂`` (``centre``, m): ``weights`` ``(M,)`` (normalized here),
    ``means`` ``(M, 2)`` (m), ``covariances`` ``(M, 2, 2)`` (m²), ``radius`` (m)."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    b = np.asarray(means, dtype=float) - np.asarray(centre, dtype=float)
    return float(w @ disk_exceedance(b, covariances, radius))


def centred_exceeds(covariances: object, radius: float, probability: float) -> np.ndarray:
    """Whether ``P(‖e‖ > r) > probability`` for ``e ~ N(0, P)``, ``covariances`` ``P``
    ``(..., 2, 2)`` (m²): the decision of :func:`disk_exceedance` at offset 0, taken from its
    closed-form bounds ``exp(−r²/(2λ₂)) ≤ P(‖e‖ > r) ≤ exp(−r²/(2λ₁))`` (the disks of the minor
    and the major axis, docs/health.md §2) wherever they settle it, by the quadrature only
    where ``probability`` lies between them. For a batch of runs most covariances are far from
    the threshold, so this costs a few element-wise operations per run."""
    P = np.asarray(covariances, dtype=float)
    a, d = P[..., 0, 0], P[..., 1, 1]
    mid = 0.5 * (a + d)
    rho = np.hypot(0.5 * (a - d), 0.5 * (P[..., 0, 1] + P[..., 1, 0]))
    half_r2 = 0.5 * float(radius) ** 2
    with np.errstate(divide='ignore', invalid='ignore'):
        upper = np.exp(-half_r2 / np.maximum(mid + rho, 0.0))
        lower = np.exp(-half_r2 / np.maximum(mid - rho, 0.0))
    out = lower > probability
    open_ = ~out & (upper > probability)
    if np.any(open_):
        out[open_] = disk_exceedance(np.zeros(2), P[open_], radius) > probability
    return out


__all__ = ['QUADRATURE_NODES', 'centred_exceeds', 'disk_exceedance', 'mixture_exceedance']

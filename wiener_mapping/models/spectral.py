"""Stationary seabed priors: correlation functions and spectral densities (docs/real_seabed.md §2).

A real seabed is modelled as a stationary Gaussian field with mean ``d0``, variance ``σh²``
(the relief) and an isotropic correlation ``ρ(r)`` with length scale ``ℓ``. The kernels are the
squared exponential (``'se'``) and the Matérn family with ``ν = 1/2, 3/2, 5/2``
(``'matern12'``, ``'matern32'``, ``'matern52'``). In 2-D the spectral density (the Fourier
transform of ``σh² ρ``, normalised so that ``∫ S(ω) dω / (2π)² = σh²``) is::

    SE:       S(w) = σh² 2π ℓ² exp(−ℓ² w² / 2)
    Matérn ν: S(w) = σh² 4π Γ(ν+1) (2ν)^ν / (Γ(ν) ℓ^{2ν}) · (2ν/ℓ² + w²)^{−(ν+1)}

The Hilbert-space model draws its prior variances from ``S`` (:mod:`wiener_mapping.models.hilbert`);
the local model fits ``ρ`` with a mixture of squared exponentials (:func:`se_mixture`,
:mod:`wiener_mapping.models.local`). :func:`cutoff` is the frequency beyond which a fraction
``tail`` of the variance lies (systematic frequency selection).
"""

from __future__ import annotations

import math

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_positive

#: Kernel names and their Matérn smoothness ν (None: squared exponential).
KERNELS: dict[str, float | None] = {'matern12': 0.5, 'matern32': 1.5, 'matern52': 2.5,
                                    'se': None}


def check_kernel(kernel: object) -> str:
    """``kernel`` if it is one of :data:`KERNELS`, else a named ValidationError."""
    if kernel not in KERNELS:
        msg = f'kernel: expected one of {", ".join(KERNELS)}, got {kernel!r}'
        raise ValidationError(msg)
    return str(kernel)


def correlation(r: object, kernel: str, length_scale: float) -> np.ndarray:
    """``ρ(r)`` of the kernel at distances ``r`` (m), ``ρ(0) = 1``."""
    nu = KERNELS[check_kernel(kernel)]
    ell = as_positive(length_scale, 'length_scale')
    d = np.abs(np.asarray(r, dtype=np.float64))
    if nu is None:
        return np.exp(-0.5 * (d / ell) ** 2)
    s = math.sqrt(2.0 * nu) * d / ell
    if nu == 0.5:
        return np.exp(-s)
    if nu == 1.5:
        return (1.0 + s) * np.exp(-s)
    return (1.0 + s + s * s / 3.0) * np.exp(-s)


def spectral_density(w: object, kernel: str, length_scale: float,
                     variance: float = 1.0) -> np.ndarray:
    """The 2-D spectral density ``S(|ω|)`` (m²·m²) of ``variance · ρ`` (module docstring)."""
    nu = KERNELS[check_kernel(kernel)]
    ell = as_positive(length_scale, 'length_scale')
    var = as_positive(variance, 'variance', allow_zero=True)
    w2 = np.asarray(w, dtype=np.float64) ** 2
    if nu is None:
        return var * 2.0 * math.pi * ell**2 * np.exp(-0.5 * ell**2 * w2)
    log_c = (math.log(4.0 * math.pi) + math.lgamma(nu + 1.0) + nu * math.log(2.0 * nu)
             - math.lgamma(nu) - 2.0 * nu * math.log(ell))
    return var * np.exp(log_c) * (2.0 * nu / ell**2 + w2) ** (-(nu + 1.0))


def tail_fraction(w: float, kernel: str, length_scale: float) -> float:
    """Fraction of the variance at spatial frequencies ``|ω| > w`` (rad/m)."""
    nu = KERNELS[check_kernel(kernel)]
    ell = as_positive(length_scale, 'length_scale')
    if nu is None:
        return math.exp(-0.5 * (ell * w) ** 2)
    a2 = 2.0 * nu / ell**2
    return (a2 / (a2 + w * w)) ** nu


def cutoff(kernel: str, length_scale: float, tail: float) -> float:
    """The frequency (rad/m) beyond which the fraction ``tail`` of the variance lies."""
    nu = KERNELS[check_kernel(kernel)]
    ell = as_positive(length_scale, 'length_scale')
    if not 0.0 < tail < 1.0:
        msg = f'tail: expected a fraction in (0, 1), got {tail!r}'
        raise ValidationError(msg)
    if nu is None:
        return math.sqrt(2.0 * math.log(1.0 / tail)) / ell
    return math.sqrt(2.0 * nu) / ell * math.sqrt(tail ** (-1.0 / nu) - 1.0)


def se_mixture(kernel: str, length_scale: float, scales: object,
               max_lag: float | None = None) -> np.ndarray:
    """Non-negative weights ``a_s`` with ``Σ a_s exp(−r²/(2ℓ_s²)) ≈ ρ(r)`` (least squares on
    ``[0, max_lag]``, default 4ℓ); ``Σ a_s ≤ 1``, the rest of the variance being finer than the
    finest scale. A squared exponential is its own one-term mixture."""
    from scipy.optimize import nnls

    ell = as_positive(length_scale, 'length_scale')
    ls = np.asarray(scales, dtype=np.float64).reshape(-1)
    if ls.size == 0 or np.any(ls <= 0) or not np.isfinite(ls).all():
        msg = f'scales: expected positive length scales in metres, got {scales!r}'
        raise ValidationError(msg)
    r = np.linspace(0.0, 4.0 * ell if max_lag is None else float(max_lag), 400)
    target = correlation(r, kernel, ell)
    A = np.exp(-0.5 * (r[:, None] / ls[None, :]) ** 2)
    weights, _ = nnls(A, target)
    total = float(weights.sum())
    return weights / total if total > 1.0 else weights

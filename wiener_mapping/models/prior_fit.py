"""The seabed prior's hyperparameters from a survey by maximum marginal likelihood
(docs/real_seabed.md §9).

The depths ``y_i`` at positions ``x_i`` are modelled as ``y_i = d0 + h(x_i) + ε_i`` with ``h``
the stationary relief of docs/real_seabed.md §2 (kernel of length scale ℓ and standard
deviation σh) and ``ε_i ~ N(0, σn²)`` (the sonar's noise, relief finer than the basis and the
positions' errors). In the Hilbert-space basis of docs/real_seabed.md §3, built once on the
surveyed box fine enough for the shortest length scale searched, ``h = Φw`` with
``w ~ N(0, Λ)``, ``Λ = diag S(ω; ℓ, σh)``; with the constant as feature 0 (``d0 ~ N(ȳ, V0)``,
``V0`` broad), ``Λ₀ = diag(V0, Λ)`` and ``r = y − ȳ``, Woodbury's identity gives the log
marginal likelihood from ``M × M`` quantities only::

    A = Λ₀⁻¹ + ΦᵀΦ/σn²,   b = Φᵀr/σn²,
    log p(y) = −½ [rᵀr/σn² − bᵀA⁻¹b + log|Λ₀| + log|A| + n log σn² + n log 2π]

``ΦᵀΦ``, ``Φᵀr`` and ``rᵀr`` are formed once; each evaluation is one Cholesky factorization of
``A``. The maximum over ``(log ℓ, log σh, log σn)`` is found by L-BFGS-B from a few starting
length scales (the likelihood of ℓ can have several modes); the mean depth is the posterior
mean of ``d0`` at the maximum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_solve, cholesky
from scipy.optimize import minimize

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.hilbert import HilbertGP, check_box
from wiener_mapping.models.spectral import check_kernel, spectral_density
from wiener_mapping.validation import as_float_array

__all__ = ['PriorFit', 'fit_prior']

#: Prior standard deviation (m) of the mean depth about the mean of the depths: broad, so that
#: the fit's ``d0`` is the data's.
D0_STD = 100.0


@dataclass(frozen=True)
class PriorFit:
    """Hyperparameters estimated from a survey (:func:`fit_prior`).

    Attributes:
        length_scale: ℓ (m).
        relief_std: σh (m).
        noise_std: σn (m): the sonar's noise, relief finer than the basis, position errors.
        mean_depth: ``d0`` (m).
        log_likelihood: the log marginal likelihood at the estimate (nats).
        kernel: the kernel fitted.
        samples: depths used.
        terms: size of the basis.
        evaluations: likelihood evaluations of the search.
    """

    length_scale: float
    relief_std: float
    noise_std: float
    mean_depth: float
    log_likelihood: float
    kernel: str
    samples: int
    terms: int
    evaluations: int


def fit_prior(positions: object, depths: object, *, bounds: object | None = None,
              kernel: str = 'matern32', length_range: tuple[float, float] = (2.0, 40.0),
              margin: float = 10.0, max_samples: int = 3000,
              max_terms: int = 700) -> PriorFit:
    """ℓ, σh, σn and the mean depth of the seabed under the depths (module docstring).

    Args:
        positions: ``(n, 2)`` positions of the depths (m; dead-reckoned, filtered or true).
        depths: ``(n,)`` depths (m); non-finite entries are dropped.
        bounds: ``[x_min, x_max, y_min, y_max]`` of the surveyed area (m; default: the
            positions' bounding box); the basis box is it grown by ``margin`` (m).
        kernel: the kernel (:data:`~wiener_mapping.models.spectral.KERNELS`).
        length_range: the range of ℓ searched (m).
        max_samples: at most this many depths, evenly spaced in the given order (along the
            track: nearby depths say little more than one of them).
        max_terms: cap on the basis size; the shortest ℓ the basis resolves is raised to meet
            it (and bounds the search from below).

    Raises:
        ValidationError: fewer than 20 finite depths, or invalid arguments (named).
    """
    check_kernel(kernel)
    x = as_float_array(positions, 'positions', ndim=None)
    if x.ndim != 2 or x.shape[1] != 2:
        msg = f'positions: expected shape (n, 2) in metres, got {x.shape}'
        raise ValidationError(msg)
    y = np.asarray(depths, dtype=np.float64).reshape(-1)
    if y.shape != (x.shape[0],):
        msg = f'depths: expected {x.shape[0]} depths (one per position), got {y.size}'
        raise ValidationError(msg)
    ok = np.isfinite(y) & np.isfinite(x).all(axis=1)
    x, y = x[ok], y[ok]
    if y.size < 20:
        msg = f'depths: need at least 20 finite depths to fit the prior, got {y.size}'
        raise ValidationError(msg)
    lo, hi = (float(v) for v in length_range)
    if not 0.0 < lo < hi:
        msg = f'length_range: expected 0 < min < max in metres, got {length_range!r}'
        raise ValidationError(msg)
    if y.size > max_samples:
        idx = np.round(np.linspace(0, y.size - 1, max_samples)).astype(np.int64)
        x, y = x[idx], y[idx]
    box = check_box([x[:, 0].min(), x[:, 0].max(), x[:, 1].min(), x[:, 1].max()]
                    if bounds is None else bounds, 'bounds')
    # the finest basis within max_terms: its cut-off holds all but 2 % of the variance of
    # the shortest ℓ it serves, which bounds the search
    ell_basis = lo
    while True:
        model = HilbertGP.around(box, kernel=kernel, length_scale=ell_basis, relief_std=1.0,
                                 margin=margin)
        if model.size <= max_terms:
            break
        ell_basis *= 1.1
    if ell_basis >= hi:
        msg = (f'max_terms: {max_terms} terms resolve no length scale below {hi:g} m on this '
               'box; raise max_terms or length_range')
        raise ValidationError(msg)
    phi = model.features(x)
    w = np.hypot(model.omegas[:, 0], model.omegas[:, 1])
    ybar = float(y.mean())
    r = y - ybar
    G = phi.T @ phi
    c = phi.T @ r
    rr = float(r @ r)
    n = y.size
    k = model.size
    evals = [0]

    def nll(p: np.ndarray) -> float:
        evals[0] += 1
        ell, sh, sn = (float(v) for v in np.exp(p))
        lam = np.empty(k)
        lam[0] = D0_STD ** 2
        lam[1:] = np.maximum(spectral_density(w, kernel, ell, sh * sh), 1e-300)
        s2 = sn * sn
        A = G / s2
        A[np.diag_indices(k)] += 1.0 / lam
        try:
            L = cholesky(A, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return 1e300
        b = c / s2
        quad = rr / s2 - float(b @ cho_solve((L, True), b, check_finite=False))
        logdet = float(np.log(lam).sum()) + 2.0 * float(np.log(np.diagonal(L)).sum()) \
            + n * math.log(s2)
        return 0.5 * (quad + logdet + n * math.log(2.0 * math.pi))

    sd = float(r.std()) or 1.0
    lo_b = max(lo, ell_basis)
    box_p = [(math.log(lo_b), math.log(hi)), (math.log(1e-3 * sd), math.log(10.0 * sd)),
             (math.log(1e-4 * sd), math.log(2.0 * sd))]
    best = None
    for ell0 in np.geomspace(lo_b, hi, 5)[1:4]:     # a few starts inside the range
        p0 = np.array([math.log(ell0), math.log(sd), math.log(0.1 * sd)])
        res = minimize(nll, p0, method='L-BFGS-B', bounds=box_p)
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    ell, sh, sn = (float(v) for v in np.exp(best.x))
    # the posterior mean of d0 at the estimate
    lam = np.empty(k)
    lam[0] = D0_STD ** 2
    lam[1:] = spectral_density(w, kernel, ell, sh * sh)
    A = G / (sn * sn)
    A[np.diag_indices(k)] += 1.0 / lam
    mean_w = cho_solve((cholesky(A, lower=True, check_finite=False), True), c / (sn * sn))
    return PriorFit(ell, sh, sn, ybar + float(mean_w[0]), -float(best.fun), kernel, int(n),
                    int(k), evals[0])

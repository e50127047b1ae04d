"""Particle weights and resampling: the one implementation every particle method calls.

* :func:`logsumexp`, :func:`normalize_log_weights`, :func:`effective_sample_size`: weights in
  the log domain, normalized without underflow (a θ̂ far from the truth makes every likelihood
  tiny; log-sum-exp keeps the ratios);
* :func:`systematic_resample` / :func:`systematic_indices`: systematic resampling (one uniform,
  ``N`` evenly spaced positions on the weight CDF), per row of a batch;
* :func:`multinomial` and :func:`inverse_cdf`: i.i.d. draws from the weights (multinomial
  resampling, the CPF's ancestors, FFBSi proposals);
* :func:`categorical_rows`: one independent draw per row of a matrix of log-weights (backward
  kernels, ancestor sampling).

Every random function takes a :class:`numpy.random.Generator` or the uniforms themselves (a
filter that keeps one random stream per run draws them from each run's generator).
"""

from __future__ import annotations

import math

import numpy as np


def logsumexp(a: np.ndarray) -> float:
    """``log Σ exp(a)`` of a 1-D array without overflow (−inf if every entry is −inf)."""
    top = float(np.max(a))
    if not math.isfinite(top):
        return top
    return top + math.log(float(np.sum(np.exp(a - top))))


def normalize_log_weights(log_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalized ``(log-weights, weights)`` of unnormalized log-weights ``(..., N)`` (per row).

    The largest log-weight of a row is subtracted before the exponential, so the row's largest
    weight is ``exp(0) = 1`` before normalization and nothing underflows to ``0/0``.
    """
    lw = log_weights - log_weights.max(axis=-1, keepdims=True)
    w = np.exp(lw)
    total = w.sum(axis=-1, keepdims=True)
    w /= total
    lw -= np.log(total)
    return lw, w


def effective_sample_size(weights: np.ndarray) -> np.ndarray:
    """``ESS = 1/Σ wᵢ²`` of normalized weights ``(..., N)`` (per row; N for equal weights)."""
    if weights.ndim == 1:
        return 1.0 / float(weights @ weights)
    return 1.0 / np.einsum('...n,...n->...', weights, weights)


def systematic_indices(weights: np.ndarray, uniforms: object) -> np.ndarray:
    """Systematic resampling of weights ``(..., N)`` (need not be normalized) with one uniform
    in ``[0, 1)`` per row (``uniforms`` of the leading shape); returns ancestor indices ``(..., N)``.

    The positions ``(u + j)/N``, ``j = 0..N−1``, on each row's normalized CDF pick the ancestors:
    particle i is copied ``⌊Nwᵢ⌋`` or ``⌈Nwᵢ⌉`` times, and a particle of zero weight never
    (``searchsorted`` on the right side). Rows are searched one at a time, so a row's indices do
    not depend on the batch it is in.
    """
    w = np.asarray(weights, dtype=np.float64)
    n = w.shape[-1]
    rows = w.reshape(-1, n)
    u = np.asarray(uniforms, dtype=np.float64).reshape(-1).tolist()
    cum = np.cumsum(rows, axis=1)
    cum /= cum[:, -1:]                                   # x/x == 1 exactly: each row ends at 1
    ramp = np.arange(n)
    idx = np.empty(rows.shape, dtype=np.intp)
    for r, ur in enumerate(u):
        pos = ramp + ur
        pos /= n
        idx[r] = np.searchsorted(cum[r], pos, side='right')
    np.minimum(idx, n - 1, out=idx)                      # rounding at the top of the CDF
    return idx.reshape(w.shape)


def systematic_resample(log_weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling of log-weights ``(..., N)`` (need not be normalized), one uniform
    per row from ``rng``; returns ancestor indices ``(..., N)`` (:func:`systematic_indices`)."""
    lw = np.asarray(log_weights, dtype=np.float64)
    n = lw.shape[-1]
    rows = lw.reshape(-1, n)
    w = np.exp(rows - rows.max(axis=1, keepdims=True))
    return systematic_indices(w, rng.random(rows.shape[0])).reshape(lw.shape)


def inverse_cdf(cum: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """Indices drawn from a weight CDF ``cum`` ``(N,)`` (cumulative sums of weights, not
    necessarily normalized) at uniforms in ``[0, 1)``: ``searchsorted(cum, u·cum[-1])``."""
    idx = np.searchsorted(cum, uniforms * cum[-1], side='right')
    return np.minimum(idx, cum.shape[0] - 1)


def multinomial(log_weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` i.i.d. indices from normalized-or-not log-weights ``(N,)`` (multinomial resampling)."""
    w = np.exp(log_weights - log_weights.max())
    return inverse_cdf(np.cumsum(w), rng.random(n))


def categorical_rows(log_weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One independent index per row of ``(R, N)`` unnormalized log-weights (inverse CDF)."""
    w = np.exp(log_weights - log_weights.max(axis=1, keepdims=True))
    cum = np.cumsum(w, axis=1)
    u = rng.random(w.shape[0]) * cum[:, -1]
    idx = (cum <= u[:, None]).sum(axis=1)
    return np.minimum(idx, w.shape[1] - 1)

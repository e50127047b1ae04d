"""Frequency sets of the Fourier seabed model (docs/model.md §1): the thesis preset, regular grids and
the validation every frequency array goes through.

Frequencies ``f_n ∈ R²`` are in rad/m; row 0 is the constant term ``f_0 = 0``.
"""

from __future__ import annotations

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_float_array

#: Names accepted by :meth:`FourierBasis.preset`.
PRESETS = ('thesis',)


def thesis_frequencies() -> np.ndarray:
    """Frequencies of the thesis experiments (Sections 5-1, 6-4), shape ``(11, 2)`` in rad/m.

    ``f_0 = 0``; ``f_n = [n·2π/10, 0]`` for n = 1..3; ``f_n = [(n-7)·2π/10, 2π/6]`` for n = 4..10.
    The seabed repeats every 10 m in x and 6 m in y.
    """
    f = np.zeros((11, 2))
    n = np.arange(1, 4)
    f[1:4, 0] = n * 2 * np.pi / 10
    n = np.arange(4, 11)
    f[4:11, 0] = (n - 7) * 2 * np.pi / 10
    f[4:11, 1] = 2 * np.pi / 6
    return f


def grid_frequencies(n_x: int, n_y: int, period_x: float, period_y: float) -> np.ndarray:
    """A regular half-plane grid of frequencies for larger models.

    Returns ``f = [i·2π/period_x, j·2π/period_y]`` for ``0 ≤ i ≤ n_x``, ``-n_y ≤ j ≤ n_y`` with
    ``(i, j)`` in the half plane ``i > 0 or (i == 0 and j > 0)``, preceded by ``f_0 = 0``. Taking
    one of each pair ``±f`` keeps the cosine basis free of duplicates. Total count is
    ``1 + n_x·(2·n_y + 1) + n_y``.

    Args:
        n_x: Highest harmonic along x (≥ 0).
        n_y: Highest harmonic along y (≥ 0).
        period_x: Fundamental period along x in metres (> 0).
        period_y: Fundamental period along y in metres (> 0).
    """
    for name, val in (('n_x', n_x), ('n_y', n_y)):
        if int(val) != val or val < 0:
            msg = f'{name}: expected a non-negative integer, got {val!r}'
            raise ValidationError(msg)
    for name, val in (('period_x', period_x), ('period_y', period_y)):
        if not np.isfinite(val) or val <= 0:
            msg = f'{name}: expected a positive period in metres, got {val!r}'
            raise ValidationError(msg)
    if n_x == 0 and n_y == 0:
        msg = 'n_x, n_y: at least one must be positive'
        raise ValidationError(msg)
    rows = [(0, 0)]
    rows += [(0, j) for j in range(1, n_y + 1)]
    rows += [(i, j) for i in range(1, n_x + 1) for j in range(-n_y, n_y + 1)]
    ij = np.array(rows, dtype=float)
    return ij * np.array([2 * np.pi / period_x, 2 * np.pi / period_y])


def check_frequencies(frequencies: object, name: str = 'frequencies') -> np.ndarray:
    """Validate a frequency array: shape ``(K, 2)``, finite, ``f_0 = 0``, others distinct, nonzero.

    Two frequencies ``f`` and ``-f`` give the same cosine and make the model unidentifiable, so
    they are rejected as duplicates.
    """
    f = as_float_array(frequencies, name, shape=(None, 2))
    if np.any(f[0] != 0.0):
        msg = f'{name}: the first frequency must be [0, 0] (the constant term), got {f[0].tolist()}'
        raise ValidationError(msg)
    rest = f[1:]
    if np.any(np.all(rest == 0.0, axis=1)):
        idx = int(np.flatnonzero(np.all(rest == 0.0, axis=1))[0]) + 1
        msg = f'{name}: frequency {idx} is zero; only the first (constant) term may be zero'
        raise ValidationError(msg)
    # canonical sign (first non-zero component positive) so that f and -f compare equal
    sign = np.where((rest[:, 0] < 0) | ((rest[:, 0] == 0) & (rest[:, 1] < 0)), -1.0, 1.0)
    canon = np.round(rest * sign[:, None], 12)
    _, first, counts = np.unique(canon, axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = canon[first[counts > 1][0]]
        msg = f'{name}: duplicate frequency (up to sign) {dup.tolist()}'
        raise ValidationError(msg)
    return f

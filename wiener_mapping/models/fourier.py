"""Fourier seabed model ``h_θ(x) = Σ θ_n φ_n(x)`` and its uniform parameter prior (docs/model.md §1).

The basis is ``φ_0(x) = 1`` and ``φ_n(x) = 2 cos(f_n · x)`` for ``n ≥ 1``, with known frequency
vectors ``f_n ∈ R²`` in rad/m. Positions ``x`` are planar (east, north) in metres, depths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class FourierBasis:
    """The basis ``φ(x) ∈ R^K`` (``K = N + 1`` terms) of the Fourier seabed model (docs/model.md §1).

    Attributes:
        frequencies: ``(K, 2)`` rad/m, row 0 is the constant term.
    """

    frequencies: np.ndarray

    def __post_init__(self) -> None:
        f = check_frequencies(self.frequencies)
        f.setflags(write=False)
        object.__setattr__(self, 'frequencies', f)

    @classmethod
    def preset(cls, name: str) -> FourierBasis:
        """Return a named basis (``'thesis'``: the 11-term set of docs/model.md §1)."""
        if name == 'thesis':
            return cls(thesis_frequencies())
        msg = f'preset: unknown frequency preset {name!r}; known: {", ".join(PRESETS)}'
        raise ValidationError(msg)

    @classmethod
    def grid(cls, n_x: int, n_y: int, period_x: float, period_y: float) -> FourierBasis:
        """Return the basis of :func:`grid_frequencies`."""
        return cls(grid_frequencies(n_x, n_y, period_x, period_y))

    @property
    def size(self) -> int:
        """Number of terms K = N + 1 (the length of θ)."""
        return int(self.frequencies.shape[0])

    @property
    def periods(self) -> np.ndarray:
        """Fundamental lattice periods along x and y in metres (``inf`` where no term varies).

        The seabed repeats with these periods when all frequencies are integer multiples of
        ``2π/period``; position errors should be judged modulo this lattice (docs/model.md §7).
        """
        out = np.full(2, np.inf)
        for axis in range(2):
            comp = np.abs(self.frequencies[1:, axis])
            comp = comp[comp > 0]
            if comp.size:
                base = comp.min()
                ratios = comp / base
                if np.allclose(ratios, np.round(ratios), atol=1e-9):
                    out[axis] = 2 * np.pi / base
        return out

    def features(self, x: object) -> np.ndarray:
        """``φ(x)`` for points ``x`` of shape ``(..., 2)``; returns ``(..., K)``."""
        x = as_float_array(x, 'x', ndim=None)
        if x.shape[-1:] != (2,):
            msg = f'x: expected shape (..., 2), got {x.shape}'
            raise ValidationError(msg)
        phi = 2.0 * np.cos(x @ self.frequencies.T)
        phi[..., 0] = 1.0
        return phi

    def depth(self, theta: object, x: object) -> np.ndarray:
        """``h_θ(x) = θᵀ φ(x)`` in metres for points ``(..., 2)``; returns shape ``(...)``."""
        theta = self.check_theta(theta)
        return self.features(x) @ theta

    def gradient(self, theta: object, x: object) -> np.ndarray:
        """``∇ₓ h_θ(x) = -2 Σ_n θ_n sin(f_n · x) f_n`` for points ``(..., 2)``; returns ``(..., 2)``."""
        theta = self.check_theta(theta)
        x = as_float_array(x, 'x', ndim=None)
        if x.shape[-1:] != (2,):
            msg = f'x: expected shape (..., 2), got {x.shape}'
            raise ValidationError(msg)
        s = np.sin(x @ self.frequencies.T)
        return -2.0 * (s * theta) @ self.frequencies

    def check_theta(self, theta: object, name: str = 'theta') -> np.ndarray:
        """Validate a parameter vector of length K."""
        return as_float_array(theta, name, shape=(self.size,))


def check_basis(basis: object) -> FourierBasis:
    """Return ``basis`` if it is a :class:`FourierBasis`, else raise a named ValidationError."""
    if not isinstance(basis, FourierBasis):
        msg = f'basis: expected a FourierBasis, got {type(basis).__name__}'
        raise ValidationError(msg)
    return basis


@dataclass(frozen=True)
class UniformPrior:
    """Independent uniform prior ``θ_n ~ U[lower_n, upper_n]`` used through its moments (docs/model.md §1, §7).

    Attributes:
        lower: ``(K,)`` lower bounds.
        upper: ``(K,)`` upper bounds, strictly above ``lower``.
    """

    lower: np.ndarray
    upper: np.ndarray

    @classmethod
    def from_bounds(cls, lower: object, upper: object, size: int) -> UniformPrior:
        """Build from scalar (all coefficients) or per-coefficient bounds."""
        lo = as_float_array(lower, 'lower', ndim=None)
        hi = as_float_array(upper, 'upper', ndim=None)
        for name, arr in (('lower', lo), ('upper', hi)):
            if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != size):
                msg = f'{name}: expected a scalar or {size} values, got shape {arr.shape}'
                raise ValidationError(msg)
        return cls(np.broadcast_to(lo, (size,)).copy(), np.broadcast_to(hi, (size,)).copy())

    def __post_init__(self) -> None:
        lo = as_float_array(self.lower, 'lower', shape=(None,))
        hi = as_float_array(self.upper, 'upper', shape=(lo.shape[0],))
        if np.any(hi <= lo):
            idx = int(np.flatnonzero(hi <= lo)[0])
            msg = f'upper: bound {idx} ({hi[idx]}) must exceed lower bound ({lo[idx]})'
            raise ValidationError(msg)
        object.__setattr__(self, 'lower', lo)
        object.__setattr__(self, 'upper', hi)

    @property
    def size(self) -> int:
        """Number of coefficients K."""
        return int(self.lower.shape[0])

    @property
    def mean(self) -> np.ndarray:
        """``μθ = (a + b) / 2``."""
        return 0.5 * (self.lower + self.upper)

    @property
    def cov(self) -> np.ndarray:
        """``Σθ = diag((b - a)² / 12)``."""
        return np.diag((self.upper - self.lower) ** 2 / 12.0)

    def sample(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        """Draw θ (shape ``(K,)``, or ``(n, K)``) from the prior."""
        shape = (self.size,) if n is None else (n, self.size)
        return rng.uniform(self.lower, self.upper, size=shape)

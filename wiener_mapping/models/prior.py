"""Prior of the seabed coefficients θ: an independent uniform box used through its moments
(docs/model.md §1, §7).

The prior is separate from the map model: a filter or estimator takes its mean and covariance
(:class:`~wiener_mapping.filters.base.FilterPrior`), a sampler its bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_float_array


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


def box_bounds(bounds: object, size: int,
               name: str = 'theta_prior_bounds') -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` arrays of length ``size`` from a :class:`UniformPrior` or a
    ``(lower, upper)`` pair of scalars or length-``size`` vectors (metres)."""
    if isinstance(bounds, UniformPrior):
        prior = bounds
    else:
        try:
            lo, hi = bounds  # type: ignore[misc]
        except (TypeError, ValueError):
            msg = (f'{name}: expected a UniformPrior or a (lower, upper) pair of scalars or '
                   f'length-{size} vectors, got {bounds!r}')
            raise ValidationError(msg) from None
        prior = UniformPrior.from_bounds(lo, hi, size)
    if prior.size != size:
        msg = f'{name}: the prior has {prior.size} coefficients, the model {size}'
        raise ValidationError(msg)
    return prior.lower, prior.upper


def check_inside_box(theta: object, lower: np.ndarray, upper: np.ndarray,
                     name: str = 'theta') -> np.ndarray:
    """A copy of ``theta`` ``(K,)`` after checking ``lower ≤ θ ≤ upper`` (a named ValidationError)."""
    th = as_float_array(theta, name, shape=(lower.shape[0],))
    if np.any(th < lower) or np.any(th > upper):
        idx = int(np.flatnonzero((th < lower) | (th > upper))[0])
        msg = (f'{name}: coefficient {idx} ({th[idx]}) lies outside the prior box '
               f'[{lower[idx]}, {upper[idx]}]')
        raise ValidationError(msg)
    return th.copy()

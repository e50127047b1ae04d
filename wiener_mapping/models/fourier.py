"""Fourier seabed model ``h_θ(x) = Σ θ_n φ_n(x)`` (docs/model.md §1): the thesis's map model.

The basis is ``φ_0(x) = 1`` and ``φ_n(x) = 2 cos(f_n · x)`` for ``n ≥ 1``, with known frequency
vectors ``f_n ∈ R²`` in rad/m. Positions ``x`` are planar (east, north) in metres, depths in metres.
:class:`FourierBasis` implements :class:`~wiener_mapping.models.base.MapModel`: the features, their
Jacobian and their Gaussian moments (docs/model.md §2, :mod:`wiener_mapping.models.moments`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.base import check_points as _points
from wiener_mapping.models.pointset import check_point_set
from wiener_mapping.models.base import out_buffer as _out
from wiener_mapping.models.frequencies import (PRESETS, check_frequencies, grid_frequencies,
                                               thesis_frequencies)
from wiener_mapping.models.moments import (PointDBS, PointSetDBS, TrajectoryDBS, pair_kernel,
                                           point_moments, point_set_moments)
from wiener_mapping.validation import as_float_array, check_finite

__all__ = ['FourierBasis']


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
        # derived constants of the hot paths (features of particle clouds, point moments)
        f1t = np.ascontiguousarray(f[1:].T)
        f1t.setflags(write=False)
        object.__setattr__(self, '_f1t', f1t)
        object.__setattr__(self, '_grad_f', np.ascontiguousarray(-2.0 * f[1:]))
        object.__setattr__(self, '_kernel', pair_kernel(f))

    @classmethod
    def preset(cls, name: str) -> FourierBasis:
        """Return a named basis (``'thesis'``: the 11-term set of docs/model.md §1)."""
        if name == 'thesis':
            return cls(thesis_frequencies())
        msg = f'preset: unknown frequency preset {name!r}; known: {", ".join(PRESETS)}'
        raise ValidationError(msg)

    @classmethod
    def grid(cls, n_x: int, n_y: int, period_x: float, period_y: float) -> FourierBasis:
        """Return the basis of :func:`~wiener_mapping.models.frequencies.grid_frequencies`."""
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

    def features(self, x: object, out: np.ndarray | None = None, *,
                 check: bool = True) -> np.ndarray:
        """``φ(x) = [1, 2cos(f_1·x), …]`` for points ``x`` of shape ``(..., 2)`` (m); returns ``(..., K)``.

        This is the one evaluation of the features in the package: the filters, the particle
        methods and the map products all call it. ``out`` (a float64 array of the result's
        shape) receives the result without an allocation, for hot loops; ``check=False`` skips
        the finiteness test of ``x`` (for positions a filter computed itself).
        """
        x = _points(x, 'x', check)
        phi = _out(out, (*x.shape[:-1], self.size))
        rest = phi[..., 1:]
        np.matmul(x, self._f1t, out=rest)           # f_n·x, n ≥ 1
        np.cos(rest, out=rest)
        rest *= 2.0
        phi[..., 0] = 1.0
        return phi

    def feature_jacobian(self, x: object, out: np.ndarray | None = None, *,
                         check: bool = True) -> np.ndarray:
        """``∂φ/∂x`` (1/m: row n is ``-2 sin(f_n·x) f_nᵀ``, row 0 zero) for points ``(..., 2)``;
        returns ``(..., K, 2)``; ``out`` and ``check`` as in :meth:`features`."""
        x = _points(x, 'x', check)
        jac = _out(out, (*x.shape[:-1], self.size, 2))
        s = np.sin(x @ self._f1t)
        np.multiply(s[..., :, None], self._grad_f, out=jac[..., 1:, :])
        jac[..., 0, :] = 0.0
        return jac

    def depth(self, theta: object, x: object) -> np.ndarray:
        """``h_θ(x) = θᵀ φ(x)`` in metres for points ``(..., 2)``; returns shape ``(...)``."""
        theta = self.check_theta(theta)
        return self.features(x) @ theta

    def gradient(self, theta: object, x: object, *, check: bool = True) -> np.ndarray:
        """``∇ₓ h_θ(x) = -2 Σ_n θ_n sin(f_n · x) f_n`` (m/m) for points ``(..., 2)``; returns ``(..., 2)``.

        ``theta`` is ``(K,)``, or ``(..., K)`` with one θ per point (e.g. per particle);
        ``check=False`` skips the tests (a filter's own float64 arrays).
        """
        if check:
            theta = as_float_array(theta, 'theta', ndim=None)
            if theta.shape[-1:] != (self.size,):
                msg = f'theta: expected shape ({self.size},) or (..., {self.size}), got {theta.shape}'
                raise ValidationError(msg)
            x = _points(x, 'x')
        s = np.sin(x @ self._f1t)                       # (..., N)
        s *= theta[..., 1:]  # type: ignore[index]
        return s @ self._grad_f

    def point_moments(self, m: object, P: object, *, check: bool = True) -> PointDBS:
        """Moments of ``φ(x)`` at ``x ~ N(m, P)``: ``E φ``, ``Cov φ`` and ``E[∂φ/∂x]`` (docs/model.md §2).

        ``m`` is ``(..., 2)`` in metres, ``P`` ``(..., 2, 2)`` in m² (positive semi-definite; not
        tested here, a filter keeps it so). Finite for any such ``P``, up to 10⁸ m² and beyond:
        where ``cosh(fᵀPf)`` would overflow the factors are combined in the exponent
        (:func:`~wiener_mapping.models.moments.relief_moments`). ``check=False`` skips every
        test (for a filter's own float64 arrays of the right shapes).
        """
        if not check:                      # a filter's own arrays: float64, shapes right
            return point_moments(self.frequencies, self._kernel, m, P)  # type: ignore[arg-type]
        m = _points(m, 'm')
        try:
            P = np.asarray(P, dtype=np.float64)
        except (TypeError, ValueError):
            msg = f'P: expected a numeric array of shape (..., 2, 2), got {type(P).__name__}'
            raise ValidationError(msg) from None
        if P.shape != (*m.shape[:-1], 2, 2):
            msg = f'P: expected shape {(*m.shape[:-1], 2, 2)} (the batch axes of m), got {P.shape}'
            raise ValidationError(msg)
        if not math.isfinite(float(P.sum())):
            check_finite(P, 'P')
        return point_moments(self.frequencies, self._kernel, m, P)

    def point_set_moments(self, m: object, P: object, offsets: object, *,
                          check: bool = True) -> PointSetDBS:
        """Moments of ``φ`` at the points ``x + o_i`` for ``x ~ N(m, P)`` (a multibeam ping,
        docs/multibeam.md §2): ``m`` ``(..., 2)`` m, ``P`` ``(..., 2, 2)`` m², ``offsets``
        ``(..., B, 2)`` m. Finite for every positive semi-definite ``P``; ``check=False`` skips
        the tests (a filter's own float64 arrays)."""
        if check:
            return point_set_moments(self.frequencies, *check_point_set(m, P, offsets))
        return point_set_moments(self.frequencies, m, P, offsets)  # type: ignore[arg-type]

    def trajectory_moments(self, means: object, cov: object) -> TrajectoryDBS:
        """Moments along a Gaussian trajectory: means ``(T+1, 2)`` (m), joint covariance
        ``(2(T+1), 2(T+1))`` (m²) ordered ``[x_0; x_1; …]`` (docs/model.md §2, §4)."""
        return TrajectoryDBS.from_joint(self.frequencies, means, cov)

    def random_walk_moments(self, means: object, same_time_cov: object) -> TrajectoryDBS:
        """Moments along a random walk (a dead-reckoning prior): means ``(T+1, 2)`` (m) and
        ``same_time_cov[t] = Cov(x_t)`` ``(T+1, 2, 2)`` (m², non-decreasing), with
        ``Cov(x_t, x_t') = same_time_cov[min(t, t')]``."""
        return TrajectoryDBS.random_walk(self.frequencies, means, same_time_cov)

    def check_theta(self, theta: object, name: str = 'theta') -> np.ndarray:
        """Validate a parameter vector of length K."""
        return as_float_array(theta, name, shape=(self.size,))

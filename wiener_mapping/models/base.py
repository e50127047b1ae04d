"""The interface every seabed map model implements (docs/architecture.md §1).

A map model is a linear-in-parameters seabed ``h_θ(x) = θᵀφ(x)`` with features ``φ(x) ∈ R^K``
of the planar position ``x`` (east, north, metres). The filters and the batch estimator see a
model only through this interface: the features and their Jacobian at points, and the moments of
the features under a Gaussian position (the Dynamic Basis Statistics, docs/model.md §2), for one
point and for a trajectory. A new model (another basis, tiles, local features) is a new
implementation of :class:`MapModel`; no filter changes.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_float_array, as_positive, check_finite


def check_points(x: object, name: str, check: bool = True) -> np.ndarray:
    """``x`` as a finite float array of shape ``(..., 2)`` (cheap on an already valid array).

    ``check=False`` skips the finiteness test, for arrays a filter computed itself (a run of a
    Monte Carlo batch that diverged must not stop the others).
    """
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        msg = f'{name}: expected a numeric array of shape (..., 2), got {type(x).__name__}'
        raise ValidationError(msg) from None
    if arr.shape[-1:] != (2,):
        msg = f'{name}: expected shape (..., 2), got {arr.shape}'
        raise ValidationError(msg)
    # a sum is finite when every entry is (an overflow of finite entries falls to the full test)
    if check and not math.isfinite(float(arr.sum())):
        check_finite(arr, name)
    return arr


def out_buffer(out: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    """``out`` checked as a float64 buffer of ``shape``, or a fresh array."""
    if out is None:
        return np.empty(shape)
    if not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != np.float64:
        got = getattr(out, 'shape', type(out).__name__)
        msg = f'out: expected a float64 array of shape {shape}, got {got}'
        raise ValidationError(msg)
    return out


class LinearInTheta:
    """``depth``, ``gradient`` and ``check_theta`` of a model linear in θ, ``h_θ(x) = φ(x)ᵀθ``,
    from its ``features``, ``feature_jacobian`` and ``size`` (the seabed models share them)."""

    size: int

    def features(self, x: object, out: np.ndarray | None = None, *,
                 check: bool = True) -> np.ndarray:  # pragma: no cover - the model's own
        raise NotImplementedError

    def feature_jacobian(self, x: object, out: np.ndarray | None = None, *,
                         check: bool = True) -> np.ndarray:  # pragma: no cover - the model's own
        raise NotImplementedError

    def depth(self, theta: object, x: object) -> np.ndarray:
        """``h_θ(x)`` in metres for points ``(..., 2)``."""
        return self.features(x) @ self.check_theta(theta)

    def gradient(self, theta: object, x: object, *, check: bool = True) -> np.ndarray:
        """``∇ₓh_θ(x)`` (m/m) for points ``(..., 2)`` and θ ``(K,)`` or ``(..., K)``."""
        if check:
            theta = as_float_array(theta, 'theta', ndim=None)
            if theta.shape[-1:] != (self.size,):
                msg = f'theta: expected shape ({self.size},) or (..., {self.size}), got {theta.shape}'
                raise ValidationError(msg)
        return np.einsum('...k,...ki->...i', theta, self.feature_jacobian(x, check=check))

    def check_theta(self, theta: object, name: str = 'theta') -> np.ndarray:
        """Validate a parameter vector of length K."""
        return as_float_array(theta, name, shape=(self.size,))

    def prior(self, mean_depth: float, mean_depth_std: float) -> tuple[np.ndarray, np.ndarray]:
        """The independent Gaussian prior of θ: mean ``[d0, 0, …]`` (m) and the variances
        ``[σ_d0², prior_variance[1:]…]`` (m²; the model's ``prior_variance`` of the relief terms)."""
        mean = np.zeros(self.size)
        mean[0] = float(mean_depth)
        var = np.array(self.prior_variance, dtype=np.float64)  # type: ignore[attr-defined]
        var[0] = as_positive(mean_depth_std, 'mean_depth_std') ** 2
        return mean, var


class PointMoments(Protocol):
    """Moments of the features at ``x ~ N(m, P)`` (arrays with the batch axes of ``m``).

    Attributes:
        mean: ``(..., K)`` ``μφ = E[φ(x)]``.
        cov: ``(..., K, K)`` ``Σφ = Cov(φ(x))``.
        jacobian: ``(..., K, 2)`` ``C = E[∂φ/∂x]``.
    """

    mean: np.ndarray
    cov: np.ndarray
    jacobian: np.ndarray


class PointSetMoments(Protocol):
    """Moments of the features at the points ``x + o_i`` of one ``x ~ N(m, P)`` (a multibeam
    ping, docs/multibeam.md §2); arrays carry the batch axes of ``m``.

    Attributes:
        mean: ``(..., B, K)`` ``μφ_i = E[φ(x + o_i)]``.
        jacobian: ``(..., B, K, 2)`` ``C_i = E[∂φ/∂x (x + o_i)]``.
    """

    mean: np.ndarray
    jacobian: np.ndarray

    def contract(self, Q: np.ndarray) -> np.ndarray:
        """``(..., B, B)`` ``tr(Cov(φ(x + o_i), φ(x + o_j)) Q)`` for a symmetric ``Q``."""
        ...

    def depth_gradients(self, theta: np.ndarray) -> np.ndarray:
        """``(..., B, 2)`` ``g_i = C_iᵀθ``."""
        ...

    def residual_covariance(self, theta: np.ndarray, theta_cov: np.ndarray) -> np.ndarray:
        """``(..., B, B)`` ``tr(Σφ^{ij}(Σθ + θθᵀ)) − g_iᵀPg_j``: the depth covariance beyond its
        linearization in x, positive semi-definite (docs/multibeam.md §3)."""
        ...


class TrajectoryMoments(Protocol):
    """Moments of the features along a Gaussian trajectory ``x_0..x_T`` (docs/model.md §2, §4)."""

    @property
    def length(self) -> int:
        """Number of time points ``T + 1``."""
        ...

    @property
    def mean(self) -> np.ndarray:
        """``(T+1, K)``: row t is ``μφ^t``."""
        ...

    @property
    def jacobian(self) -> np.ndarray:
        """``(T+1, K, 2)``: ``C_t = E[∂φ/∂x (x_t)]``."""
        ...

    def contract(self, Q: object) -> np.ndarray:
        """``(T+1, T+1)`` matrix ``M^{tt'} = tr(Σφ^{tt'} Q)`` for a symmetric ``K × K`` ``Q``."""
        ...


@runtime_checkable
class MapModel(Protocol):
    """A linear-in-parameters seabed model ``h_θ(x) = θᵀφ(x)`` (see the module docstring)."""

    @property
    def size(self) -> int:
        """Number of features K (the length of θ)."""
        ...

    @property
    def periods(self) -> np.ndarray:
        """``(2,)`` lattice periods along x and y in metres (``inf``: not periodic that way).

        A periodic map identifies the position only modulo this lattice (docs/model.md §7).
        """
        ...

    def features(self, x: object, out: np.ndarray | None = None, *,
                 check: bool = True) -> np.ndarray:
        """``φ(x)`` for points ``(..., 2)``; returns ``(..., K)``.

        The one evaluation of the features: every filter and particle method calls it. ``out``
        (float64, the result's shape) receives the result without an allocation (hot loops);
        ``check=False`` skips the finiteness test of ``x`` (positions a filter computed itself:
        a diverged run of a Monte Carlo batch must not stop the others).
        """
        ...

    def feature_jacobian(self, x: object, out: np.ndarray | None = None, *,
                         check: bool = True) -> np.ndarray:
        """``∂φ/∂x`` for points ``(..., 2)``; returns ``(..., K, 2)`` (``out``, ``check`` as for
        :meth:`features`)."""
        ...

    def depth(self, theta: object, x: object) -> np.ndarray:
        """``h_θ(x)`` in metres for points ``(..., 2)``; returns ``(...)``."""
        ...

    def gradient(self, theta: object, x: object, *, check: bool = True) -> np.ndarray:
        """``∇ₓ h_θ(x)`` for points ``(..., 2)`` and θ ``(K,)`` or one per point ``(..., K)``;
        returns ``(..., 2)`` (``check`` as for :meth:`features`)."""
        ...

    def point_moments(self, m: object, P: object, *, check: bool = True) -> PointMoments:
        """Moments of ``φ(x)`` for ``x ~ N(m, P)`` (``m`` ``(..., 2)``, ``P`` ``(..., 2, 2)``).

        Finite for every positive semi-definite ``P``, however large (a start without a fix).
        ``check=False`` skips the finiteness tests (as for :meth:`features`).
        """
        ...

    def trajectory_moments(self, means: object, cov: object) -> TrajectoryMoments:
        """Moments along a trajectory with means ``(T+1, 2)`` and joint covariance
        ``(2(T+1), 2(T+1))`` ordered ``[x_0; x_1; …]``."""
        ...

    def random_walk_moments(self, means: object, same_time_cov: object) -> TrajectoryMoments:
        """Moments along a random walk: ``Cov(x_t, x_t') = same_time_cov[min(t, t')]``."""
        ...


@runtime_checkable
class PointSetModel(Protocol):
    """A map model whose features at shifted points have closed-form moments: what the joint
    filter's vector update of a multibeam ping needs (the Fourier features, docs/multibeam.md
    §2; the Hilbert-space GP and the local bumps, §7). Other models update a ping beam by
    beam."""

    def point_set_moments(self, m: object, P: object, offsets: object, *,
                          check: bool = True) -> PointSetMoments:
        """Moments of ``φ`` at ``x + o_i`` for ``x ~ N(m, P)`` and offsets ``(..., B, 2)`` (m):
        the B points of a multibeam ping share the position error (docs/multibeam.md §2)."""
        ...


def check_model(model: object, name: str = 'model') -> MapModel:
    """Return ``model`` if it implements :class:`MapModel`, else raise a named ValidationError."""
    if not isinstance(model, MapModel):
        msg = f'{name}: expected a map model (e.g. a FourierBasis), got {type(model).__name__}'
        raise ValidationError(msg)
    return model

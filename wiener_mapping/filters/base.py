"""The interface every online filter implements (docs/architecture.md §2).

An online filter learns the seabed coefficients θ while it localizes the vehicle, one
(displacement, depth) pair at a time. Every filter of :mod:`wiener_mapping.filters` is an
*algorithm object* holding its configuration (map model, noise, options) and no estimate; the
estimate is a *state value* that the filter's methods take and return::

    filt = JointFilter(model, process_noise=0.01, measurement_variance=0.01)
    state = filt.initial(prior)                        # from the priors of θ and x₀
    state = filt.predict(state, displacement, dt)      # time update
    state, info = filt.update(state, depth, variance)  # measurement update
    g = filt.summary(state)                            # Gaussian summary for the outputs

:func:`wiener_mapping.filters.make_filter` builds a filter by its registry name.

A state is never modified after it was returned (its arrays are read-only), so keeping the
previous state is all a caller needs to undo an update (the pipeline's numerical guard), and a
state can be stored (the refine window) without a copy.

Every method works over leading batch axes: :meth:`OnlineFilter.initial` broadcasts the prior
to ``batch_shape``, and depths, displacements and variances then carry that shape (or
broadcast to it), so one call advances many independent runs of a Monte Carlo study. A batched
run gives the same numbers as the runs one at a time (``test/filters/test_conformance.py``).

Particle filters (``stochastic = True``) keep the state of their random generator in the state
value, one stream per run: :meth:`OnlineFilter.initial` of such a filter takes an ``rng``
keyword (a seed or a ``numpy.random.Generator``, or one per run), so the same state always
replays to the same result, in a batch or alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.base import MapModel
from wiener_mapping.validation import as_covariance, as_float_array

State = TypeVar('State')


@dataclass(frozen=True, eq=False)
class FilterPrior:
    """Prior of an online filter: θ and the first position, independent Gaussians.

    Leading batch axes are allowed on every field (per-run priors of a Monte Carlo study).

    Attributes:
        theta_mean: ``(..., K)`` prior mean of θ (metres).
        theta_cov: ``(..., K, K)`` prior covariance of θ (m²), positive definite.
        position_mean: ``(..., 2)`` prior mean of the position at the first depth (m, map).
        position_cov: ``(..., 2, 2)`` its covariance (m²), positive semi-definite.
    """

    theta_mean: np.ndarray
    theta_cov: np.ndarray
    position_mean: np.ndarray
    position_cov: np.ndarray


@dataclass(frozen=True, eq=False)
class Gaussian:
    """Gaussian summary of a filter state: what the outputs publish (read-only arrays).

    Attributes:
        position: ``(..., 2)`` position mean (m, map frame).
        position_cov: ``(..., 2, 2)`` its covariance (m²).
        theta: ``(..., K)`` mean of θ (m).
        theta_cov: ``(..., K, K)`` covariance of θ (m²).
        cross_cov: ``(..., 2, K)`` ``Cov(x, θ)`` (zeros for a filter that keeps x and θ
            independent).
    """

    position: np.ndarray
    position_cov: np.ndarray
    theta: np.ndarray
    theta_cov: np.ndarray
    cross_cov: np.ndarray


class UpdateInfo(NamedTuple):
    """Diagnostics of one measurement update (floats, or arrays of the batch shape).

    Attributes:
        innovation: ``e = y − E[y]`` in metres (before the update).
        innovation_var: its predicted variance ``s`` in m².
        accepted: whether the depth was used at full weight: False when the innovation gate
            rejected it (a saturating filter still applies it, at reduced weight).
    """

    innovation: Any
    innovation_var: Any
    accepted: Any

    @property
    def normalized(self) -> Any:
        """Normalized innovation ``e / √s`` (standard normal for a consistent filter)."""
        return self.innovation / np.sqrt(self.innovation_var)


@runtime_checkable
class OnlineFilter(Protocol[State]):
    """An online map-and-localize filter (see the module docstring).

    Attributes:
        name: registry name (``'thesis'``, ``'joint'``, ``'rbpf'``, ``'dual_bpf_kf'``).
        stochastic: whether the filter draws random numbers (its :meth:`initial` then takes an
            ``rng`` keyword, see the module docstring).
        model: the map model (features, their Gaussian moments, the basis size K).
        process_noise: ``(2, 2)`` density ``Q`` in m²/s; a step of ``dt`` s adds ``Q·dt``.
        measurement_variance: default σv² in m² when an update passes none.
    """

    name: ClassVar[str]
    stochastic: ClassVar[bool]
    model: MapModel
    process_noise: np.ndarray
    measurement_variance: float

    def initial(self, prior: FilterPrior, batch_shape: tuple[int, ...] = ()) -> State:
        """The state before the first pair: the prior, broadcast to ``batch_shape``.

        The position prior applies to the first depth (its displacement is normally zero).
        """
        ...

    def predict(self, state: State, displacement: object, dt: object,
                extra_variance: object = 0.0) -> State:
        """Time update (``A = I``): the position moves by ``displacement`` (``(..., 2)`` m) and
        its covariance grows by ``Q·dt + extra_variance·I`` (``dt`` in s, ``extra_variance``
        in m², e.g. for a velocity gap; both scalars or of the batch shape); θ and its
        covariance are unchanged."""
        ...

    def update(self, state: State, depth: object,
               variance: object | None = None) -> tuple[State, UpdateInfo]:
        """Measurement update with depth ``y`` (m; ``(...)``) of variance σv² (m²; the filter's
        default when None); returns the new state and the update's diagnostics."""
        ...

    def update_points(self, state: State, depths: object, offsets: object,
                      variances: object | None = None,
                      errors: object | None = None) -> tuple[State, UpdateInfo]:
        """Measurement update with the B depths of one multibeam ping: ``depths`` ``(..., B)``
        (m) measured at the vehicle position plus ``offsets`` ``(..., B, 2)`` (m, map frame),
        of ``variances`` ``(..., B)`` (m²; the filter's default when None), plus optional
        error sources acting through the seabed slope
        (:class:`~wiener_mapping.filters.points.PingErrors`). The diagnostics are per beam,
        arrays ``(..., B)`` (docs/multibeam.md)."""
        ...

    def summary(self, state: State) -> Gaussian:
        """The Gaussian summary (means and covariances of x and θ) of ``state``."""
        ...


def readonly(*arrays: np.ndarray) -> None:
    """Mark state arrays read-only, so that a returned state can never change under a caller."""
    for a in arrays:
        a.setflags(write=False)


def check_prior(prior: object, size: int, batch_shape: tuple[int, ...]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The fields of a :class:`FilterPrior` validated and broadcast to ``batch_shape``.

    Returns fresh contiguous arrays ``(theta_mean, theta_cov, position_mean, position_cov)``
    of shapes ``(*batch_shape, K)``, ``(…, K, K)``, ``(…, 2)``, ``(…, 2, 2)``. Σθ must be
    positive definite, the position covariance positive semi-definite (0: a known start).
    """
    if not isinstance(prior, FilterPrior):
        msg = f'prior: expected a FilterPrior, got {type(prior).__name__}'
        raise ValidationError(msg)
    bs = check_batch_shape(batch_shape)
    th = as_float_array(prior.theta_mean, 'prior.theta_mean', ndim=None)
    if th.shape[-1:] != (size,):
        msg = f'prior.theta_mean: expected shape (..., {size}), got {th.shape}'
        raise ValidationError(msg)
    sig = as_covariance(prior.theta_cov, 'prior.theta_cov', size, allow_scalar=False,
                        batch=True)
    mx = as_float_array(prior.position_mean, 'prior.position_mean', ndim=None)
    if mx.shape[-1:] != (2,):
        msg = f'prior.position_mean: expected shape (..., 2), got {mx.shape}'
        raise ValidationError(msg)
    px = as_covariance(prior.position_cov, 'prior.position_cov', 2, batch=True,
                       allow_singular=True)
    out = []
    for name, arr, core in (('theta_mean', th, (size,)), ('theta_cov', sig, (size, size)),
                            ('position_mean', mx, (2,)), ('position_cov', px, (2, 2))):
        try:
            out.append(np.broadcast_to(arr, (*bs, *core)).copy())
        except ValueError:
            msg = (f'prior.{name}: shape {arr.shape} does not broadcast to the batch shape '
                   f'{bs}')
            raise ValidationError(msg) from None
    return out[0], out[1], out[2], out[3]


def check_batch_shape(batch_shape: object) -> tuple[int, ...]:
    """``batch_shape`` as a tuple of non-negative ints (ValidationError otherwise)."""
    try:
        bs = tuple(int(b) for b in batch_shape)  # type: ignore[union-attr]
        ok = all(b >= 0 for b in bs) and all(int(b) == b for b in batch_shape)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        ok = False
    if not ok:
        msg = f'batch_shape: expected a tuple of non-negative integers, got {batch_shape!r}'
        raise ValidationError(msg)
    return bs

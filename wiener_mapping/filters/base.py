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

A state is never modified after it was returned (its arrays are read-only), so keeping the
previous state is all a caller needs to undo an update (the pipeline's numerical guard), and a
state can be stored (the refine window) without a copy.

Every method works over leading batch axes: :meth:`OnlineFilter.initial` broadcasts the prior
to ``batch_shape``, and depths, displacements and variances then carry that shape (or
broadcast to it), so one call advances many independent runs of a Monte Carlo study. A batched
run gives the same numbers as the runs one at a time (``test/filters/test_conformance.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np

from wiener_mapping.models.base import MapModel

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
        model: the map model (features, their Gaussian moments, the basis size K).
        process_noise: ``(2, 2)`` density ``Q`` in m²/s; a step of ``dt`` s adds ``Q·dt``.
        measurement_variance: default σv² in m² when an update passes none.
    """

    name: ClassVar[str]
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
        in m², e.g. for a velocity gap); θ and its covariance are unchanged."""
        ...

    def update(self, state: State, depth: object,
               variance: object | None = None) -> tuple[State, UpdateInfo]:
        """Measurement update with depth ``y`` (m; ``(...)``) of variance σv² (m²; the filter's
        default when None); returns the new state and the update's diagnostics."""
        ...

    def summary(self, state: State) -> Gaussian:
        """The Gaussian summary (means and covariances of x and θ) of ``state``."""
        ...


def readonly(*arrays: np.ndarray) -> None:
    """Mark state arrays read-only, so that a returned state can never change under a caller."""
    for a in arrays:
        a.flags.writeable = False

"""Relocalization: a bank of competing position hypotheses when the estimate is lost.

The pipeline keeps the inputs and the predicted filter state of its last ``recovery_rewind``
pairs (:class:`History`). When the health check finds the estimate inconsistent (the share of
gated depths in its window reaches ``recovery_trigger``), :class:`Relocalizer` rewinds to the
state of the oldest kept pair, from before the estimate went astray, and seeds a
:class:`HypothesisBank` there: the same filter, batched over hypotheses (the batch axis of
:mod:`wiener_mapping.filters.base`), each hypothesis the rewound map (θ, Σθ) with the position
moved by one offset of a grid over ``±recovery_half_width`` metres (capped at half the map's
lattice periods, beyond which a periodic map cannot tell positions apart) with covariance
``(spacing/2)²·I``. The kept pairs are replayed through the bank; from then on every pair
updates every hypothesis. Weights (docs/health.md §3)::

    log w_i = Σ_t log[(1 − ε) N(e_it; 0, s_it) + ε / W]            predictive likelihood
              − ½ (x_i − x_ref)ᵀ S_ref⁻¹ (x_i − x_ref)              dead-reckoning consistency

with ``ε = recovery_outlier_probability`` over a uniform outlier density of width
``W = recovery_outlier_width`` metres, ``x_ref`` the rewound estimate moved by the integrated
displacements since, and ``S_ref = P_rewound + Q·Δt + extra + recovery_reference_variance·I``
(the dead-reckoning covariance since the rewound pair, plus an allowance for the error of the
estimate the bank starts from). The second term is what picks the right cell of a periodic
map: lattice-equivalent hypotheses explain the depths equally well.

After every pair the bank drops hypotheses whose weight is below ``e^-recovery_prune`` times
the best one's, keeps the better of two closer than ``recovery_merge_distance``, and keeps at
most ``recovery_max_hypotheses``, and at most ``recovery_state_budget / (K + 2)²`` for a map
of ``K`` coefficients (each hypothesis carries the joint covariance, ``(K + 2)²`` numbers, and
costs that order per pair): a large model gets fewer, coarser hypotheses. When the best
hypothesis holds ``recovery_collapse_weight`` of the weight, the bank collapses to it and the
pipeline runs one filter again.

Only deterministic (moment) filters are banked: a bank of particle filters would multiply
their cost by the number of hypotheses, and their particles already hold competing positions.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np

from wiener_mapping.filters.base import FilterPrior, Gaussian, OnlineFilter, UpdateInfo
from wiener_mapping.filters.bank import robust_loglik



@dataclass(frozen=True)
class RecoverySettings:
    """The ``recovery_*`` parameters (module docstring; docs/health.md §3).

    Attributes:
        enabled: whether lost estimates are relocalized.
        trigger: gated share of the health window that starts a relocalization (0..1).
        rewind: pairs kept and replayed (the rewind depth).
        cooldown: pairs after a relocalization before the next may start.
        half_width: half-width of the offset grid (m).
        spacing: grid spacing (m).
        max_hypotheses: most hypotheses seeded or kept (the grid is coarsened to fit).
        state_budget: most ``hypotheses × (K + 2)²`` (floats of the joint covariances) for a
            map of ``K`` coefficients: caps the hypotheses of large models (:meth:`cap`).
        prune: log-weight ratio below the best at which a hypothesis is dropped.
        merge_distance: of two hypotheses closer than this (m), the lighter is dropped.
        collapse_weight: normalized weight of the best hypothesis that ends the bank.
        reference_variance: allowance (m²) for the error of the rewound estimate in ``S_ref``.
        outlier_probability: ε of the robust predictive likelihood.
        outlier_width: W (m) of its uniform outlier density.
        cell_margin: log-weight subtracted from a hypothesis whose position is half a lattice
            period or more from the dead-reckoned reference along a periodic axis: a move to
            another cell of a periodic map must be won by this margin (docs/health.md §3).
        frozen_map: weigh the hypotheses by the robust likelihood of the depths predicted by
            the map of the rewound state (θ, Σθ, independent of the position) at each
            hypothesis's predicted position, instead of by its own map, which adapts to its
            position as the pairs come in (docs/health.md §5.11).
    """

    enabled: bool = True
    trigger: float = 0.2
    rewind: int = 250
    cooldown: int = 100
    half_width: float = 3.0
    spacing: float = 0.5
    max_hypotheses: int = 200
    state_budget: int = 250_000
    prune: float = 12.0
    merge_distance: float = 0.25
    collapse_weight: float = 0.99
    reference_variance: float = 1.0
    outlier_probability: float = 0.02
    outlier_width: float = 20.0
    cell_margin: float = 10.0
    frozen_map: bool = False

    def cap(self, coefficients: int) -> int:
        """Most hypotheses for a map of ``coefficients`` terms: ``max_hypotheses``, lowered to
        ``state_budget / (K + 2)²`` (at least one)."""
        per = (int(coefficients) + 2) ** 2
        return max(1, min(int(self.max_hypotheses), int(self.state_budget) // per))


class PairRecord(NamedTuple):
    """One processed pair as the bank replays it.

    Attributes:
        stamp_ns: depth stamp (ns).
        displacement: ``(2,)`` m.
        dt: step (s).
        extra_variance: velocity-gap inflation of the step (m²).
        depth: measured depth (m).
        variance: its variance (m²).
        predicted: the filter state after the time update of this pair (before its update).
    """

    stamp_ns: int
    displacement: np.ndarray
    dt: float
    extra_variance: float
    depth: float
    variance: float
    predicted: Any


class History:
    """The last ``size`` processed pairs (:class:`PairRecord`), oldest first."""

    def __init__(self, size: int) -> None:
        self._pairs: deque[PairRecord] = deque(maxlen=max(int(size), 1))

    def __len__(self) -> int:
        return len(self._pairs)

    def append(self, record: PairRecord) -> None:
        """Keep ``record`` (the oldest one goes beyond ``size``)."""
        self._pairs.append(record)

    def clear(self) -> None:
        """Forget every pair (a reset)."""
        self._pairs.clear()

    def pairs(self) -> list[PairRecord]:
        """The kept pairs, oldest first."""
        return list(self._pairs)

    def displacement_since(self, stamp_ns: int) -> np.ndarray | None:
        """Integrated displacement (m) of the kept pairs stamped after ``stamp_ns``; None if
        ``stamp_ns`` is older than the oldest kept pair."""
        if not self._pairs or stamp_ns < self._pairs[0].stamp_ns:
            return None
        total = np.zeros(2)
        for p in reversed(self._pairs):
            if p.stamp_ns <= stamp_ns:
                break
            total += p.displacement
        return total


def take(state: Any, index: np.ndarray | int) -> Any:
    """The hypotheses ``index`` of a batched filter state (every field has the batch axis
    first), as a state of the same class with read-only arrays."""
    values = {}
    for f in fields(state):
        a = np.array(getattr(state, f.name)[index])
        a.setflags(write=False)
        values[f.name] = a
    return type(state)(**values)


def offset_grid(half_width: np.ndarray, spacing: float, max_points: int) -> tuple[np.ndarray,
                                                                                 float]:
    """Offsets ``(M, 2)`` (m) of a grid over ``±half_width`` (per axis) and the spacing used.

    The spacing grows until the grid holds at most ``max_points`` offsets.
    """
    h = np.maximum(np.asarray(half_width, dtype=float), 0.0)
    step = float(spacing)
    while True:
        n = np.floor(h / step).astype(int)
        if int(np.prod(2 * n + 1)) <= max_points:
            break
        step *= 1.1
    ax = [step * np.arange(-k, k + 1) for k in n]
    xx, yy = np.meshgrid(ax[0], ax[1], indexing='ij')
    return np.stack([xx.ravel(), yy.ravel()], axis=1), step


class HypothesisBank:
    """A batch of filter states (one per position hypothesis) with their log-likelihoods.

    Build one with :meth:`seed`; see the module docstring for the weights.
    """

    def __init__(self, filt: OnlineFilter, state: Any, loglik: np.ndarray,
                 ref_mean: np.ndarray, ref_cov: np.ndarray, settings: RecoverySettings,
                 start_position: np.ndarray) -> None:
        self.filter = filt
        self.state = state
        self.loglik = loglik
        self.ref_mean = ref_mean
        self.ref_cov = ref_cov
        self.settings = settings
        #: position of the estimate the bank started from (m), to measure the jump.
        self.start_position = start_position
        #: the position the pipeline published when the bank started (m), moved by the
        #: displacements of the pairs since (set by :meth:`published_at`; the rewound start
        #: until then): what the published estimate would be had no relocalization run.
        self.published_ref = np.array(start_position, dtype=float)
        self.pairs = 0
        #: the hypotheses' states after the last time update (before its measurement update)
        self.predicted = state
        #: the map (θ, Σθ) the weights are computed with when ``settings.frozen_map``
        self.frozen: tuple[np.ndarray, np.ndarray] | None = None
        self._logw = self._log_weights()

    @classmethod
    def seed(cls, filt: OnlineFilter, base: Any, settings: RecoverySettings,
             half_width: np.ndarray | None = None) -> HypothesisBank:
        """Hypotheses on an offset grid around the position of ``base`` (an unbatched state).

        Args:
            filt: the pipeline's filter.
            base: the state to seed from (its map is every hypothesis's map).
            settings: the recovery settings.
            half_width: ``(2,)`` grid half-width per axis (m); default ``settings.half_width``
                capped at half the map's lattice periods.
        """
        g = filt.summary(base)
        if half_width is None:
            half_width = np.full(2, settings.half_width)
            periods = np.asarray(filt.model.periods, dtype=float)
            half_width = np.minimum(half_width, np.where(np.isfinite(periods),
                                                         0.5 * periods, np.inf))
        k = g.theta.shape[-1]
        offsets, step = offset_grid(half_width, settings.spacing, settings.cap(k))
        m = offsets.shape[0]
        prior = FilterPrior(np.broadcast_to(g.theta, (m, k)),
                            np.broadcast_to(g.theta_cov, (m, k, k)),
                            g.position + offsets,
                            np.broadcast_to((0.5 * step) ** 2 * np.eye(2), (m, 2, 2)))
        state = filt.initial(prior, (m,))
        ref_cov = np.array(g.position_cov) + settings.reference_variance * np.eye(2)
        bank = cls(filt, state, np.zeros(m), np.array(g.position), ref_cov, settings,
                   np.array(g.position))
        if settings.frozen_map:
            bank.frozen = (np.array(g.theta), np.array(g.theta_cov))
        return bank

    @property
    def size(self) -> int:
        """Number of hypotheses."""
        return int(self.loglik.shape[0])

    def _log_weights(self) -> np.ndarray:
        pos = self.filter.summary(self.state).position
        d = pos - self.ref_mean
        sol = np.linalg.solve(self.ref_cov, d.T).T
        lw = self.loglik - 0.5 * np.einsum('ni,ni->n', d, sol)
        margin = self.settings.cell_margin
        if margin > 0.0:
            # lattice-equivalent hypotheses explain the depths equally well up to the noise of
            # their likelihoods; another cell must be won by a margin, not by that noise
            half = 0.5 * np.asarray(self.filter.model.periods, dtype=float)
            far = np.any(np.abs(d) >= np.where(np.isfinite(half), half, np.inf), axis=1)
            lw = lw - margin * far
        lw = np.where(np.isfinite(lw), lw, -np.inf)
        top = float(np.max(lw))
        return lw - top if math.isfinite(top) else np.zeros_like(lw)

    def weights(self) -> np.ndarray:
        """Normalized weights ``(M,)``."""
        w = np.exp(self._logw)
        return w / w.sum()

    def step(self, record: PairRecord, *, predict: bool = True, measure: bool = True,
             prune: bool = True) -> UpdateInfo | None:
        """Time (unless ``predict`` is False) and measurement (unless ``measure`` is False)
        update of every hypothesis with one pair; then prune (unless ``prune`` is False: a
        replay prunes once at its end, so that no hypothesis is dropped before the evidence
        of the whole rewound stretch is in). Returns the update's diagnostics per hypothesis
        (None without a measurement update)."""
        filt = self.filter
        if predict:
            self.state = filt.predict(self.state, record.displacement, record.dt,
                                      record.extra_variance)
            self.ref_mean = self.ref_mean + record.displacement
            self.published_ref = self.published_ref + record.displacement
            self.ref_cov = (self.ref_cov + filt.process_noise * record.dt
                            + record.extra_variance * np.eye(2))
        self.predicted = self.state
        info = None
        if measure:
            self.state, info = filt.update(self.state, record.depth, record.variance)
            weigh = info if self.frozen is None else self._frozen_predictive(record)
            s = self.settings
            self.loglik = self.loglik + robust_loglik(weigh.innovation, weigh.innovation_var,
                                                      s.outlier_probability, s.outlier_width)
            self.loglik = self.loglik - float(np.max(self.loglik))
        self.pairs += 1
        self._logw = self._log_weights()
        n = self.size
        idx = self.prune() if prune else None
        if info is not None and idx is not None:
            info = UpdateInfo(*(np.broadcast_to(np.asarray(v), (n,))[idx] for v in info))
        return info

    def _frozen_predictive(self, record: PairRecord) -> UpdateInfo:
        """The predictive innovation and variance of the pair's depth under the frozen map at
        every hypothesis's predicted position: the filter's own update of a state with that
        position Gaussian and the frozen (θ, Σθ), uncorrelated (only its diagnostics are
        used)."""
        assert self.frozen is not None
        g = self.filter.summary(self.predicted)
        m = self.size
        theta, cov = self.frozen
        probe = self.filter.initial(FilterPrior(
            np.broadcast_to(theta, (m, *theta.shape)), np.broadcast_to(cov, (m, *cov.shape)),
            g.position, g.position_cov), (m,))
        return self.filter.update(probe, record.depth, record.variance)[1]

    def prune(self) -> np.ndarray | None:
        """Drop unlikely hypotheses, merge close ones, cap the count (module docstring).

        Returns the indices kept (None when all are).
        """
        s = self.settings
        lw = self._logw
        order = np.argsort(-lw, kind='stable')
        order = order[lw[order] > -s.prune][:s.max_hypotheses]
        if order.size == 0:
            order = np.array([int(np.argmax(lw))])
        pos = self.filter.summary(self.state).position[order]
        keep: list[int] = []
        for j in range(order.size):
            if keep:
                d = pos[keep] - pos[j]
                if float(np.min(np.einsum('ni,ni->n', d, d))) < s.merge_distance ** 2:
                    continue
            keep.append(j)
        idx = order[np.array(keep)]
        if idx.size == self.size:
            return None
        self.state = take(self.state, idx)
        self.predicted = take(self.predicted, idx)
        self.loglik = self.loglik[idx]
        self._logw = self._logw[idx]
        return idx

    @property
    def best(self) -> int:
        """Index of the most likely hypothesis."""
        return int(np.argmax(self._logw))

    def converged(self) -> bool:
        """Whether the best hypothesis holds ``collapse_weight`` of the weight."""
        return float(self.weights().max()) >= self.settings.collapse_weight

    def best_state(self) -> Any:
        """The best hypothesis as an unbatched state."""
        return take(self.state, self.best)

    def best_predicted(self) -> Any:
        """The best hypothesis's state after the last time update, unbatched."""
        return take(self.predicted, self.best)

    def published_at(self, position: np.ndarray) -> None:
        """The pipeline published ``position`` (m) at the last pair the bank has seen (the end
        of its replay); :meth:`jump` measures the move from there."""
        self.published_ref = np.array(position, dtype=float)

    def jump(self) -> float:
        """Distance (m) from the best hypothesis to the published reference
        (:attr:`published_ref`): how far the relocalization moved the *published* estimate
        (docs/health.md §3)."""
        pos = self.filter.summary(self.state).position[self.best]
        return float(np.hypot(*(pos - self.published_ref)))

    def rewound_jump(self) -> float:
        """Distance (m) from the best hypothesis to the dead-reckoned position of the rewound
        estimate the bank was seeded from (``x_ref``): the move including the corrections the
        depths of the replayed stretch would have made anyway."""
        pos = self.filter.summary(self.state).position[self.best]
        return float(np.hypot(*(pos - self.ref_mean)))

    def summary(self) -> Gaussian:
        """The best hypothesis's Gaussian, with the position covariance of the whole mixture
        about its mean (``Σ w_i (P_i + (m_i − m)(m_i − m)ᵀ)``): the spread of the competing
        hypotheses is part of the published uncertainty."""
        g = self.filter.summary(self.state)
        b = self.best
        w = self.weights()
        d = g.position - g.position[b]
        cov = np.einsum('n,nij->ij', w, g.position_cov) + np.einsum('n,ni,nj->ij', w, d, d)
        cov = 0.5 * (cov + cov.T)
        return Gaussian(np.array(g.position[b]), cov, np.array(g.theta[b]),
                        np.array(g.theta_cov[b]), np.array(g.cross_cov[b]))

    def describe(self) -> str:
        """One line: hypotheses, best weight, pairs since the seed."""
        return (f'{self.size} hypotheses, best weight {float(self.weights().max()):.2f}, '
                f'{self.pairs} depths')


__all__ = ['History', 'HypothesisBank', 'PairRecord', 'RecoverySettings', 'offset_grid',
           'robust_loglik', 'take']

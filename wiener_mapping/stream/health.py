"""Health of the online estimate from measured statistics (docs/health.md).

The pipeline (:mod:`wiener_mapping.stream.mapper`) feeds every processed pair to a
:class:`HealthMonitor`; :meth:`HealthMonitor.assess` turns the statistics of the last
``health_window`` pairs into a level and the reasons for it. The node publishes both on
``/diagnostics``; the offline mapper writes them into ``summary.json``.

Statistics (all over the last ``window`` processed pairs unless said otherwise):

* **gated share**: the fraction of pairs whose normalized innovation ``|ν| = |e|/√s`` exceeds
  the gate. A consistent filter gates only the true outliers plus a tail of
  ``2·(1 − Φ(gate))`` (6·10⁻⁵ at 4σ); a lost filter sees large innovations everywhere.
* **NIS**: the mean of ``ν²`` over the pairs inside the gate, against the two-sided χ² bounds
  of that many degrees of freedom at probability ``1 − nis_alpha`` (docs/health.md §1).
* **position standard deviation**: ``√λmax(P)`` of the current position covariance (m): the
  standard deviation along the worst axis, ``1/√2`` of ``√tr P`` when ``P`` is round.
* **position radius**: ``r₉₅ = √(χ²₂(0.95)·λmax(P))`` (m), the radius of the disk that holds the
  filter's 95 % position ellipse, so ``P(|x − x̂| ≤ r₉₅) ≥ 0.95`` for a consistent filter.
* **position exceedance**: the probability, by the filter's own posterior, that the position
  lies more than the accuracy the user asks for (``health_accuracy``, m) from the published
  one: exact for a Gaussian (``P(‖e‖ > r)``, ``e ~ N(0, P)``) and for a Gaussian sum about its
  published position, which the pipeline hands over (``Σ_i w_i P(‖x_i − x̂‖ > r)``,
  :mod:`wiener_mapping.filters.exceedance`). ERROR when it exceeds
  ``1 −`` :data:`ACCURACY_LEVEL` (the filter cannot promise the accuracy at 95 %). For one
  Gaussian it is at most ``exp(−r²/(2λmax))``, equal for a round ``P``: the ERROR then falls
  exactly where ``r₉₅`` exceeds the accuracy (docs/health.md §2).
* **velocity gap**: the longest interval without a velocity sample spanned by a pair in the
  window, and the time the depth stream has run ahead of the last velocity sample (s).
* **input rates**: per stream, the accepted messages over the last ``rate_window`` seconds of
  stream time against the nominal rate, learned as the median stamp interval of the stream's
  first :data:`RATE_LEARN_SAMPLES` intervals.
* **drift**: over the last ``drift_window`` pairs, the estimate's move minus the integrated
  displacements (the filter's own corrections), ``d = (x_t − x_0) − Σu``, against
  ``S = P_t + P_0 + Σ(Q·Δt + gap inflation)`` as ``dᵀS⁻¹d``, χ²₂ for a consistent filter; beyond
  ``χ²₂(1 − drift_alpha/drift_horizon)`` (a false alarm with probability at most
  ``drift_alpha`` in any ``drift_horizon`` pairs) the estimate slid away from dead reckoning
  faster than the process noise allows (docs/health.md §1).

* **consistency CUSUM**: Page's CUSUM of the log-likelihood ratio of every depth's normalized
  innovation (and whether it was gated) under "lost" (more gated, variance ``κ``) against
  "consistent"; ERROR from the pair it reaches ``log(horizon/alpha)`` (a false alarm in any
  ``horizon`` pairs with probability at most ``alpha``) if the drift test failed within
  ``consistency_drift_pairs`` pairs of the alarm, until it is back at 0
  (:class:`ConsistencyCusum`, docs/health.md §1, §5.12).

Levels: ``OK``; ``WARN`` when the estimate is inconsistent (a statistic beyond its warning
threshold, or a relocalization running); ``ERROR`` when it is lost (gated share beyond
``gated_error``, a position standard deviation beyond ``position_std_error``, a position
exceedance of ``accuracy`` beyond 5 %, a consistency CUSUM alarm with a drift failure, a
velocity gap beyond ``gap_error``, or a relocalization that had to move the published estimate
by more than ``jump_error``, until the window is clean again). Thresholds and their measured false-alarm and detection rates are in
docs/health.md.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

import numpy as np
# not scipy.stats: importing it costs a node about 1.5 s of CPU at start-up (docs/benchmarks.md)
from scipy.special import gammaincinv

from wiener_mapping.filters.exceedance import disk_exceedance
from wiener_mapping.stream.inputs import STREAMS

OK: Final = 0
WARN: Final = 1
ERROR: Final = 2
LEVEL_NAMES: Final[tuple[str, ...]] = ('OK', 'WARN', 'ERROR')

#: Stamp intervals a stream's nominal rate is learned from (the median of the first ones).
RATE_LEARN_SAMPLES: Final = 20

_NS = 1_000_000_000

#: Probability with which the position must lie within the accuracy (docs/health.md §2).
ACCURACY_LEVEL: Final = 0.95
#: χ²₂ quantile of the position radius, in closed form: P(χ²₂ > c) = exp(−c/2).
CHI2_2_95: Final = -2.0 * math.log(1.0 - ACCURACY_LEVEL)


@dataclass(frozen=True)
class HealthThresholds:
    """Thresholds of :class:`HealthMonitor` (the ``health_*`` parameters, docs/health.md).

    Attributes:
        window: pairs in the windowed statistics.
        gate: normalized-innovation gate of the gated share (standard deviations).
        gated_warn, gated_error: gated share (0..1) that gives WARN / ERROR.
        nis_alpha: two-sided tail probability of the NIS χ² bounds.
        position_std_warn, position_std_error: position standard deviation (m) that gives
            WARN / ERROR.
        gap_warn, gap_error: velocity gap (s) that gives WARN / ERROR.
        rate_window: stream time (s) over which input rates are measured.
        rate_warn: fraction of the nominal rate below which a stream gives WARN.
        jump_error: a relocalization that moved the estimate by more than this (m) gives ERROR
            until the window is clean.
        drift_window: pairs over which the filter's move is compared with dead reckoning.
        drift_alpha: false-alarm probability of that comparison over ``drift_horizon`` pairs
            (0: not tested).
        drift_horizon: pairs over which ``drift_alpha`` holds: every pair is tested at the
            tail probability ``drift_alpha / drift_horizon`` (the union bound,
            docs/health.md §1).
        accuracy: position accuracy the user needs (m): ERROR when the probability that the
            position lies farther than this from the published one exceeds
            ``1 − ACCURACY_LEVEL`` (0: not tested; docs/health.md §2).
        consistency_alpha, consistency_horizon: false-alarm probability of the consistency
            CUSUM over that many pairs (:class:`ConsistencyCusum`; alpha 0: not tested).
        consistency_outliers: its null hypothesis' share of gated depths (``p0``).
        consistency_gated, consistency_kappa: its alternative (``p1``, ``κ``).
        consistency_warmup: pairs after a start or a new epoch that it does not test.
        consistency_drift_pairs: its ERROR also asks for a drift failure within that many
            pairs before the alarm or since (0: not asked).
    """

    window: int = 50
    gate: float = 4.0
    gated_warn: float = 0.2
    gated_error: float = 0.5
    nis_alpha: float = 1e-3
    position_std_warn: float = 2.0
    position_std_error: float = 5.0
    gap_warn: float = 0.5
    gap_error: float = 10.0
    rate_window: float = 10.0
    rate_warn: float = 0.5
    jump_error: float = 1.5
    drift_window: int = 50
    drift_alpha: float = 1e-4
    drift_horizon: int = 1
    accuracy: float = 1.5
    consistency_alpha: float = 0.01
    consistency_horizon: int = 10_000
    consistency_outliers: float = 0.05
    consistency_gated: float = 0.25
    consistency_kappa: float = 3.0
    consistency_warmup: int = 0
    consistency_drift_pairs: int = 250


def drift_bound(thresholds: HealthThresholds) -> float:
    """The drift test's bound ``χ²₂(1 − α/H)`` for ``α = drift_alpha`` over ``H =
    drift_horizon`` pairs (docs/health.md §1): each pair's statistic exceeds it with probability
    at most ``α/H``, so any ``H`` pairs raise a false alarm with probability at most ``α``
    whatever the correlation of overlapping windows. ``inf`` when the test is off."""
    a = thresholds.drift_alpha
    if a <= 0.0:
        return math.inf
    # χ²₂ quantile in closed form: P(χ²₂ > c) = exp(−c/2)
    return -2.0 * math.log(a / max(int(thresholds.drift_horizon), 1))


class ConsistencyCusum:
    """Page's CUSUM of the depth innovations against an inflated alternative (docs/health.md
    §1, *Consistency CUSUM*); O(1) per pair.

    Per pair the log-likelihood ratio ``ℓ`` of "inconsistent" (H1: a depth is gated with
    probability ``p1``, an innovation inside the gate is ``N(0, κ)``) against "consistent" (H0:
    gated with probability ``p0``, inside ``N(0, 1)``), both inside-gate densities conditioned
    on ``|ν| ≤ gate``::

        gated:   ℓ = log(p1 / p0)
        inside:  ℓ = log((1 − p1)/(1 − p0)) − ½ log κ + ½ ν² (1 − 1/κ) − log(c_κ / c_1),
                 c_k = 2Φ(gate/√k) − 1.

    ``S_t = max(0, S_{t−1} + ℓ_t)``; an alarm when ``S_t ≥ h`` with ``h = log(H/α)``: under H0
    the product of the ratios from any start is a (super)martingale of mean 1, so by Ville's
    inequality it reaches ``e^h`` with probability at most ``e^{−h}``, and by the union bound
    over the ``H`` starts in any ``H`` pairs a false alarm there has probability at most
    ``H·e^{−h} = α``. After an alarm :attr:`alarmed` holds until ``S`` returns to 0 (the
    evidence since has cancelled it).

    Args:
        gate: the gate of the normalized innovation (standard deviations).
        p0: the largest share of depths gated for a consistent filter (the sonar's outlier
            rate plus the Gaussian tail beyond the gate).
        p1, kappa: the alternative (share gated, innovation variance in units of ``s``).
        alpha, horizon: the false-alarm probability ``α`` over ``H`` pairs (``alpha`` 0: off).
        warmup: pairs after the start (or a :meth:`reset`) that are not tested: while the map
            is being learned the filter's own innovations are not ``N(0, 1)`` (docs/health.md
            §5.12), so H0 does not describe them.
        drift_pairs: when positive, :attr:`lost` also asks that the drift test (dead
            reckoning, docs/health.md §1) failed at some pair from ``drift_pairs`` pairs before
            the alarm began until now: a lost filter slides against dead reckoning, a good
            one whose innovations are only inconsistent does not (docs/health.md §5.12).
    """

    def __init__(self, gate: float, p0: float, p1: float, kappa: float, alpha: float,
                 horizon: int, warmup: int = 0, drift_pairs: int = 0) -> None:
        if not (0.0 < p0 < 1.0 and 0.0 < p1 < 1.0 and kappa > 1.0 and gate > 0.0):
            raise ValueError(f'consistency CUSUM needs 0 < p0, p1 < 1, kappa > 1, gate > 0 '
                             f'(got p0={p0}, p1={p1}, kappa={kappa}, gate={gate})')
        self.gate = float(gate)
        self.bound = -math.log(alpha / max(int(horizon), 1)) if alpha > 0.0 else math.inf
        c1 = math.erf(gate / math.sqrt(2.0))            # 2Φ(g) − 1
        ck = math.erf(gate / math.sqrt(2.0 * kappa))
        self._gated = math.log(p1 / p0)
        self._inside = (math.log((1.0 - p1) / (1.0 - p0)) - 0.5 * math.log(kappa)
                        - math.log(ck / c1))
        self._slope = 0.5 * (1.0 - 1.0 / kappa)
        self.warmup = int(warmup)
        self.drift_pairs = int(drift_pairs)
        self.value = 0.0
        self.alarmed = False
        self.alarms = 0
        self._seen = 0
        self._last_drift = -math.inf
        self._alarm_start = 0

    def llr(self, normalized_innovation: float) -> float:
        """``ℓ`` of one pair (a non-finite ``ν`` counts as gated)."""
        nu = normalized_innovation
        if not math.isfinite(nu) or abs(nu) > self.gate:
            return self._gated
        return self._inside + self._slope * nu * nu

    def expected_llr(self, gated_share: float, variance: float) -> float:
        """``E[ℓ]`` per pair for a stream that gates ``gated_share`` of its depths and whose
        innovations inside the gate are ``N(0, variance)``: negative under H0, the
        Kullback–Leibler divergence under H1; ``bound / E[ℓ]`` is Wald's approximation of the
        pairs to an alarm when it is positive. Inside the gate ``E[ν²] = v(1 − 2aφ(a)/(2Φ(a)
        − 1))``, ``a = gate/√v``."""
        a = self.gate / math.sqrt(variance)
        inside = math.erf(a / math.sqrt(2.0))
        phi = math.exp(-0.5 * a * a) / math.sqrt(2.0 * math.pi)
        nu2 = variance * (1.0 - 2.0 * a * phi / inside)
        return gated_share * self._gated + (1.0 - gated_share) * (self._inside
                                                                  + self._slope * nu2)

    def add(self, normalized_innovation: float, drifting: bool = False) -> bool:
        """One pair, and whether the drift test failed at it; returns :attr:`lost`."""
        self._seen += 1
        if drifting:
            self._last_drift = self._seen
        if self._seen <= self.warmup:
            return False
        self.value = max(0.0, self.value + self.llr(normalized_innovation))
        if self.value >= self.bound:
            if not self.alarmed:
                self.alarms += 1
                self._alarm_start = self._seen
            self.alarmed = True
        elif self.value == 0.0:
            self.alarmed = False
        return self.lost

    @property
    def lost(self) -> bool:
        """The alarm, and with ``drift_pairs`` a drift failure since ``drift_pairs`` pairs
        before it began."""
        return self.alarmed and (self.drift_pairs <= 0
                                 or self._last_drift >= self._alarm_start - self.drift_pairs)

    def reset(self) -> None:
        """Forget the evidence and warm up again (a new epoch)."""
        self.value = 0.0
        self.alarmed = False
        self._seen = 0
        self._last_drift = -math.inf


@dataclass(frozen=True)
class Health:
    """One assessment (see :meth:`HealthMonitor.assess`).

    Attributes:
        level: :data:`OK`, :data:`WARN` or :data:`ERROR`.
        message: one line: the most severe reason, or ``'tracking'``.
        reasons: every reason, most severe first.
        window_pairs: pairs in the window.
        gated_share: share of gated pairs in the window (NaN when empty).
        nis_mean: mean ν² of the pairs inside the gate (NaN when none).
        nis_bounds: its χ² bounds ``(low, high)`` (NaN when none).
        position_std: ``√λmax(P)`` in m.
        position_radius: ``r₉₅ = √(χ²₂(0.95)·λmax(P))`` in m, the radius that holds the
            position with probability ≥ 0.95 by the filter's covariance.
        position_exceedance: the probability that the position lies farther than the
            accuracy from the published one (NaN when the accuracy is not tested).
        longest_gap: longest velocity gap in the window (s).
        velocity_silence: how far the newest depth stamp is ahead of the newest velocity (s).
        rates_hz: recent accepted rate per stream (Hz, NaN before the nominal rate is known).
        nominal_rates_hz: learned nominal rate per stream (Hz, NaN before it is known).
        missing: messages missing per stream by the stamp intervals (an interval of n nominal
            periods counts n − 1), since the nominal rate was learned.
        lost: whether the estimate is considered lost (the ERROR conditions).
        drift: the filter's move against dead reckoning over the drift window, as the
            Mahalanobis statistic ``dᵀ S⁻¹ d`` (χ²₂ for a consistent filter; NaN until the window
            is full).
        drift_bound: its bound ``χ²₂(1 − drift_alpha)``.
        relocalizations: relocalizations started so far.
        last_jump: distance (m) the last relocalization moved the estimate (NaN if none).
        codes: a short code per reason (``gated``, ``position_std``, ``gap``, ``jump``,
            ``consistency``, ``relocalizing``, ``drift``, ``nis``, ``rate``, ``accuracy``).
        errors: how many of the reasons are ERROR reasons (they come first).
        consistency: the consistency CUSUM of the depth innovations (:class:`ConsistencyCusum`).
        consistency_bound: its bound ``log(horizon / alpha)`` (``inf`` when off).
    """

    level: int
    message: str
    reasons: tuple[str, ...]
    window_pairs: int
    gated_share: float
    nis_mean: float
    nis_bounds: tuple[float, float]
    position_std: float
    longest_gap: float
    velocity_silence: float
    rates_hz: dict[str, float]
    nominal_rates_hz: dict[str, float]
    missing: dict[str, int]
    lost: bool
    drift: float = math.nan
    drift_bound: float = math.inf
    relocalizations: int = 0
    last_jump: float = math.nan
    codes: tuple[str, ...] = ()
    errors: int = 0
    position_radius: float = math.nan
    position_exceedance: float = math.nan
    consistency: float = 0.0
    consistency_bound: float = math.inf

    @property
    def level_name(self) -> str:
        """``'OK'``, ``'WARN'`` or ``'ERROR'``."""
        return LEVEL_NAMES[self.level]


@dataclass
class _Rate:
    """Accepted stamps of one stream: the nominal interval and the recent count."""

    learned: list[int] = field(default_factory=list)
    nominal_ns: float = math.nan
    recent: deque[int] = field(default_factory=lambda: deque(maxlen=100_000))
    last: int | None = None
    first: int | None = None
    missing: int = 0

    def add(self, stamp: int, window_ns: int) -> None:
        if self.first is None:
            self.first = stamp
        if self.last is not None and math.isfinite(self.nominal_ns):
            # an interval of n nominal periods (rounded) means n - 1 messages are missing
            n = round((stamp - self.last) / self.nominal_ns)
            if n >= 2:
                self.missing += n - 1
        if self.last is not None and stamp > self.last and len(self.learned) < RATE_LEARN_SAMPLES:
            self.learned.append(stamp - self.last)
            if len(self.learned) == RATE_LEARN_SAMPLES:
                self.nominal_ns = float(np.median(self.learned))
        self.last = stamp
        self.recent.append(stamp)
        while self.recent and self.recent[0] < stamp - window_ns:
            self.recent.popleft()


class HealthMonitor:
    """Windowed statistics of the processed pairs and their assessment (module docstring).

    Args:
        thresholds: the :class:`HealthThresholds`.

    Not thread-safe: the mapper calls it under its lock. ``observe`` is O(1).
    """

    def __init__(self, thresholds: HealthThresholds | None = None) -> None:
        self.thresholds = thresholds if thresholds is not None else HealthThresholds()
        # (gated, ν² if inside the gate else 0, velocity gap) per pair, with running sums
        self._win: deque[tuple[bool, float, float]] = deque()
        self._n_gated = 0
        self._n_inside = 0
        self._nis_sum = 0.0
        self._position_std = 0.0
        # the newest position covariance, and the exceedance the pipeline handed over
        self._position_cov = np.zeros((2, 2))
        self._exceedance: float | None = None
        self._exceedance_of: Callable[[], float] | None = None
        self._rates = [_Rate(), _Rate()]
        self._newest = [0, 0]
        self._relocalizing = ''
        self._jump_pending = False
        self.relocalizations = 0
        self.last_jump = math.nan
        self._bounds_cache: dict[int, tuple[float, float]] = {}
        # (position, its covariance, summed displacement, summed step covariance) per pair
        self._track: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self._disp_sum = np.zeros(2)
        self._step_cov_sum = np.zeros((2, 2))
        self._drift = math.nan
        self.drift_bound = drift_bound(self.thresholds)
        th = self.thresholds
        self._cusum = ConsistencyCusum(th.gate, th.consistency_outliers, th.consistency_gated,
                                       th.consistency_kappa, th.consistency_alpha,
                                       th.consistency_horizon, th.consistency_warmup,
                                       th.consistency_drift_pairs)

    # ------------------------------------------------------------------------------ inputs

    def reset(self) -> None:
        """Forget the windows (a new epoch); the learned nominal rates are kept."""
        self._clear_window()
        self._clear_track()
        self._newest = [0, 0]
        self._jump_pending = False
        self._relocalizing = ''
        self._cusum.reset()
        for r in self._rates:
            r.recent.clear()
            r.last = r.first = None

    def observe_input(self, stream: int, stamp_ns: int) -> None:
        """An accepted message on ``stream`` (index of :data:`STREAMS`) stamped ``stamp_ns``."""
        self._rates[stream].add(stamp_ns, round(self.thresholds.rate_window * _NS))
        if stamp_ns > self._newest[stream]:
            self._newest[stream] = stamp_ns

    def observe(self, normalized_innovation: float, position_cov: np.ndarray,
                velocity_gap: float, position: np.ndarray | None = None,
                displacement: np.ndarray | None = None,
                step_cov: np.ndarray | None = None,
                exceedance: float | Callable[[], float] | None = None) -> None:
        """One processed pair: its ``ν = e/√s``, the new position covariance (m²), the
        longest velocity gap of its step (s); with ``position`` (m), the step's integrated
        ``displacement`` (m) and the covariance it adds (``step_cov``, m²: process noise and
        gap inflation), the drift test (docs/health.md §1). ``exceedance``: the probability
        that the position lies farther than the accuracy from the published one, from a
        filter whose posterior is not one Gaussian (a Gaussian sum), or a function that
        computes it, called only when the pair is assessed; None: that of
        ``N(0, position_cov)``, evaluated when assessed."""
        if position is not None and displacement is not None and step_cov is not None:
            self._observe_track(position, position_cov, displacement, step_cov)
        nu = normalized_innovation
        gated = not math.isfinite(nu) or abs(nu) > self.thresholds.gate
        nu2 = 0.0 if gated else nu * nu
        self._win.append((gated, nu2, float(velocity_gap)))
        self._cusum.add(nu, self.drifting)
        self._n_gated += gated
        self._n_inside += not gated
        self._nis_sum += nu2
        if len(self._win) > self.thresholds.window:
            g, v, _ = self._win.popleft()
            self._n_gated -= g
            self._n_inside -= not g
            self._nis_sum -= v
        (a, b), (_, d) = np.asarray(position_cov, dtype=float).tolist()
        # √λmax of a symmetric 2×2 in closed form
        half = 0.5 * (a + d)
        rad = math.sqrt(max(0.25 * (a - d) ** 2 + b * b, 0.0))
        self._position_std = math.sqrt(max(half + rad, 0.0))
        self._position_cov = np.array(((a, b), (b, d)))
        # evaluated when assessed: the pipeline assesses far less often than it observes
        self._exceedance_of = exceedance if callable(exceedance) else None
        self._exceedance = None if exceedance is None or callable(exceedance) \
            else float(exceedance)
        if self._jump_pending and not self._relocalizing and self._clean():
            self._jump_pending = False

    def relocalizing(self, message: str) -> None:
        """A relocalization is running (``message`` says how far it is); '' when done."""
        if message and not self._relocalizing:
            self.relocalizations += 1
        self._relocalizing = message

    def _observe_track(self, position: np.ndarray, position_cov: np.ndarray,
                       displacement: np.ndarray, step_cov: np.ndarray) -> None:
        """The drift statistic over the last ``drift_window`` pairs: ``d = (x_t − x_0) − Σ u``
        (the filter's own corrections), ``S = P_t + P_0 + Σ(Q·Δt + gap)``."""
        self._disp_sum = self._disp_sum + displacement
        self._step_cov_sum = self._step_cov_sum + step_cov
        x = np.array(position, dtype=float)
        p = np.array(position_cov, dtype=float)
        self._track.append((x, p, self._disp_sum, self._step_cov_sum))
        n = self.thresholds.drift_window
        if len(self._track) > n + 1:
            self._track.popleft()
        if len(self._track) <= n:
            self._drift = math.nan
            return
        x0, p0, d0, c0 = self._track[0]
        d = (x - x0) - (self._disp_sum - d0)
        cov = p + p0 + (self._step_cov_sum - c0)
        try:
            low = np.linalg.cholesky(0.5 * (cov + cov.T))
        except np.linalg.LinAlgError:
            self._drift = math.nan
            return
        z = np.linalg.solve(low, d)
        self._drift = float(z @ z)

    def _clear_track(self) -> None:
        self._track.clear()
        self._drift = math.nan

    @property
    def drifting(self) -> bool:
        """Whether the filter moved against dead reckoning beyond the χ²₂ bound over the
        drift window (O(1))."""
        return math.isfinite(self._drift) and self._drift > self.drift_bound

    def relocalized(self, jump_m: float) -> None:
        """The relocalization ended and moved the published estimate by ``jump_m`` metres
        (``HypothesisBank.jump``, docs/health.md §3)."""
        self._relocalizing = ''
        self.last_jump = float(jump_m)
        self._clear_track()     # the published estimate moved on purpose
        if jump_m > self.thresholds.jump_error:
            self._jump_pending = True
            self._clear_window()    # the window must fill again with clean pairs

    # ------------------------------------------------------------------------------ output

    def _clear_window(self) -> None:
        self._win.clear()
        self._n_gated = self._n_inside = 0
        self._nis_sum = 0.0

    def _clean(self) -> bool:
        th = self.thresholds
        n = len(self._win)
        return n >= th.window and self._n_gated / n < th.gated_warn

    @property
    def gated_share(self) -> float:
        """Share of gated pairs in the window (NaN when it is empty); O(1)."""
        n = len(self._win)
        return self._n_gated / n if n else math.nan

    @property
    def window_pairs(self) -> int:
        """Pairs in the window."""
        return len(self._win)

    def nis_bounds(self, n: int) -> tuple[float, float]:
        """Two-sided χ² bounds of the mean of ``n`` squared standard normals."""
        if n <= 0:
            return (math.nan, math.nan)
        got = self._bounds_cache.get(n)
        if got is None:
            a = self.thresholds.nis_alpha
            # the χ²ₙ quantile q as scipy.stats.chi2.ppf computes it: 2·P⁻¹(n/2, q)
            got = (float(2.0 * gammaincinv(0.5 * n, 0.5 * a)) / n,
                   float(2.0 * gammaincinv(0.5 * n, 1.0 - 0.5 * a)) / n)
            self._bounds_cache[n] = got
        return got

    def assess(self) -> Health:
        """The level and reasons from the current statistics (see the module docstring)."""
        th = self.thresholds
        n = len(self._win)
        share = self._n_gated / n if n else math.nan
        k = self._n_inside
        nis = max(self._nis_sum, 0.0) / k if k else math.nan
        lo, hi = self.nis_bounds(k)
        gap = max((w[2] for w in self._win), default=0.0)
        silence = max((self._newest[1] - self._newest[0]) / _NS, 0.0) if self._newest[0] else 0.0
        if not self._newest[0] and self._newest[1]:
            silence = math.inf
        rates, nominal = {}, {}
        low_rate = []
        for i, name in enumerate(STREAMS):
            r = self._rates[i]
            nominal[name] = 1e9 / r.nominal_ns if math.isfinite(r.nominal_ns) else math.nan
            newest = max(self._newest)
            # only once the stream has run for a whole window in this epoch
            if (math.isfinite(r.nominal_ns) and newest and r.first is not None
                    and newest - r.first >= th.rate_window * _NS):
                # messages within the window ending at the newest stamp of any stream
                start = newest - th.rate_window * _NS
                count = sum(1 for s in r.recent if s > start)
                rates[name] = count / th.rate_window
                if rates[name] < th.rate_warn * nominal[name]:
                    low_rate.append(f'{name} rate {rates[name]:.3g} Hz, expected '
                                    f'{nominal[name]:.3g} Hz')
            else:
                rates[name] = math.nan
        errors: list[tuple[str, str]] = []
        warns: list[tuple[str, str]] = []
        std = self._position_std
        if n >= min(th.window, 10) and share >= th.gated_error:
            errors.append(('gated', f'lost: {100 * share:.0f} % of the last {n} depths gated '
                           f'(>= {100 * th.gated_error:.0f} %)'))
        elif n >= min(th.window, 10) and share >= th.gated_warn:
            warns.append(('gated', f'inconsistent: {100 * share:.0f} % of the last {n} depths '
                          'gated'))
        if not math.isfinite(std):
            # a NaN covariance compares False with every threshold: it must not read as OK
            errors.append(('position_std', 'lost: the position covariance is not finite'))
        elif std > th.position_std_error:
            errors.append(('position_std', f'lost: position std {std:.3g} m '
                           f'(> {th.position_std_error:g} m)'))
        elif std > th.position_std_warn:
            warns.append(('position_std', f'position std {std:.3g} m '
                          f'(> {th.position_std_warn:g} m)'))
        worst_gap = max(gap, silence)
        if worst_gap > th.gap_error:
            errors.append(('gap', f'lost: no velocity for {worst_gap:.3g} s '
                           f'(> {th.gap_error:g} s)'))
        elif worst_gap > th.gap_warn:
            warns.append(('gap', f'velocity gap {worst_gap:.3g} s (> {th.gap_warn:g} s)'))
        cusum = self._cusum
        if cusum.lost:
            errors.append(('consistency', f'lost: the depths disagree with the map (consistency '
                           f'CUSUM {cusum.value:.3g}, alarm at {cusum.bound:.3g})'
                           + (' and the estimate slid against dead reckoning'
                              if cusum.drift_pairs > 0 else '')))
        if self._jump_pending:
            errors.append(('jump', f'lost: relocalized by {self.last_jump:.3g} m '
                           f'(> {th.jump_error:g} m); waiting for {th.window} clean depths'))
        # the accuracy last among the reasons: a gap or a jump says why the radius grew
        r95 = std * math.sqrt(CHI2_2_95)
        exceed = self.position_exceedance()
        if exceed > 1.0 - ACCURACY_LEVEL:
            errors.append(('accuracy', f'lost: the position is farther than the accuracy '
                           f'{th.accuracy:g} m with probability {exceed:.3g} (> '
                           f'{1.0 - ACCURACY_LEVEL:.2g}; 95 % radius {r95:.3g} m)'))
        if self._relocalizing:
            warns.insert(0, ('relocalizing', f'relocalizing: {self._relocalizing}'))
        elif self.drifting:
            warns.append(('drift', f'inconsistent: the estimate moved against dead reckoning '
                          f'by χ² {self._drift:.3g} over {th.drift_window} depths (bound '
                          f'{self.drift_bound:.3g})'))
        if k >= 10 and nis > hi:
            warns.append(('nis', f'innovations larger than the model expects: NIS {nis:.3g} '
                          f'above its bound {hi:.3g}'))
        warns += [('rate', r) for r in low_rate]
        reasons = tuple(r for _, r in errors + warns)
        codes = tuple(c for c, _ in errors + warns)
        level = ERROR if errors else WARN if warns else OK
        missing = {name: self._rates[i].missing for i, name in enumerate(STREAMS)}
        return Health(level, reasons[0] if reasons else 'tracking', reasons, n, share, nis,
                      (lo, hi), std, gap, silence, rates, nominal, missing, bool(errors),
                      self._drift, self.drift_bound, self.relocalizations, self.last_jump, codes,
                      len(errors), r95, exceed, cusum.value, cusum.bound)

    def position_exceedance(self) -> float:
        """The probability that the position lies farther than the accuracy from the
        published one: the pipeline's for a Gaussian sum, else that of the newest position
        covariance (:func:`~wiener_mapping.filters.exceedance.disk_exceedance`; NaN when the
        accuracy is not tested)."""
        acc = self.thresholds.accuracy
        if not acc > 0.0:
            return math.nan
        if self._exceedance is None:
            self._exceedance = float(self._exceedance_of()) if self._exceedance_of is not None \
                else float(disk_exceedance(np.zeros(2), self._position_cov, acc))
        return self._exceedance


__all__ = ['ACCURACY_LEVEL', 'CHI2_2_95', 'ConsistencyCusum', 'ERROR', 'LEVEL_NAMES', 'OK', 'RATE_LEARN_SAMPLES',
           'WARN', 'Health', 'HealthMonitor', 'HealthThresholds', 'drift_bound']

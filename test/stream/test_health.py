"""HealthMonitor: the drift test of the filter's move against dead reckoning and the accuracy
level of its position covariance, the consistency CUSUM, and the NIS bounds (scipy.stats'
χ² quantiles computed without importing scipy.stats)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from wiener_mapping.stream.config import MapperConfig
from wiener_mapping.stream.health import (CHI2_2_95, ERROR, WARN, ConsistencyCusum, HealthMonitor,
                                         HealthThresholds, drift_bound)

Q_DT = 0.05 * 0.2 * np.eye(2)      # q = 0.05 m²/s over a 0.2 s step
P = 0.09 * np.eye(2)               # position std 0.3 m


def _feed(h: HealthMonitor, n: int, slide: np.ndarray, rng: np.random.Generator) -> None:
    """``n`` pairs moving 0.2 m east; the estimate follows dead reckoning plus a consistent
    error (std 0.3 m) and, on top, ``slide`` metres spread evenly over the pairs."""
    x = np.zeros(2)
    for _ in range(n):
        u = np.array([0.2, 0.0])
        x = x + u + slide / n
        h.observe(0.1, P, 0.1, x + rng.normal(0.0, 0.3, 2), u, Q_DT)


def test_a_consistent_estimate_is_not_drifting_and_a_slide_of_a_cell_is() -> None:
    rng = np.random.default_rng(3)
    th = HealthThresholds(drift_window=50, drift_alpha=1e-4, drift_horizon=1)   # per pair
    h = HealthMonitor(th)
    assert h.drift_bound == pytest.approx(2.0 * math.log(1e4))     # χ²₂ quantile: −2 log α
    # a consistent estimate: d = e_t − e_0 + DR noise, S = P_t + P_0 + Σ QΔt ≥ Cov(d)
    _feed(h, 2000, np.zeros(2), rng)
    assert not h.drifting and h.assess().level == 0
    # 3 m sideways in 50 pairs (10 s) against σ ≈ √(2·0.09 + 0.5) ≈ 0.82 m: far beyond
    _feed(h, 50, np.array([0.0, -3.0]), rng)
    got = h.assess()
    assert h.drifting and got.level == WARN and 'drift' in got.codes
    assert got.drift > got.drift_bound
    h.relocalized(0.5)                                     # the estimate moved on purpose
    assert not h.drifting and math.isnan(h.assess().drift)


def test_the_drift_bound_holds_its_false_alarm_probability_over_the_horizon() -> None:
    # the default: 10⁻⁴ per pair (H = 1), the bound of the survey bench's rates; the long-run
    # setting α = 0.01 over 10⁵ pairs tests each pair at 10⁻⁷ (docs/health.md §1)
    default = MapperConfig().health_thresholds
    assert (default.drift_alpha, default.drift_horizon) == (1e-4, 1)
    assert drift_bound(default) == pytest.approx(-2.0 * math.log(1e-4))     # 18.4
    th = MapperConfig(health_drift_alpha=0.01, health_drift_horizon=100_000).health_thresholds
    assert drift_bound(th) == pytest.approx(-2.0 * math.log(1e-7))          # 32.2
    assert drift_bound(HealthThresholds(drift_alpha=0.0)) == math.inf
    assert HealthMonitor(th).drift_bound == drift_bound(th)
    # a consistent filter whose drift statistic is exactly χ²₂: the truth moves by the
    # displacement plus process noise Q·Δt, the estimate is the truth plus independent errors
    # of covariance P, so d = e_t − e_0 + Σw has covariance S = 2P + ΣQΔt exactly. Each pair
    # exceeds the bound with probability α/H = 0.02; overlapping windows make the exceedances
    # come in clusters (a few pairs each), so the standard error of the share over 10 000 pairs
    # is about √(3·0.02·0.98/10 000) = 0.0024: 0.02 ± 0.01 is four of them.
    rng = np.random.default_rng(11)
    p_small = 0.01 * np.eye(2)
    h = HealthMonitor(HealthThresholds(drift_alpha=0.5, drift_horizon=25))
    assert h.drift_bound == pytest.approx(-2.0 * math.log(0.02))
    u = np.array([0.2, 0.0])
    n = 10_000
    truth = np.cumsum(u + rng.normal(0.0, math.sqrt(Q_DT[0, 0]), (n + 50, 2)), axis=0)
    est = truth + rng.normal(0.0, 0.1, truth.shape)
    hits = 0
    for t in range(n + 50):
        h.observe(0.1, p_small, 0.1, est[t], u, Q_DT)
        hits += t >= 50 and h.drifting      # the window is full from pair 50 on
    assert hits / n == pytest.approx(0.02, abs=0.01)
    # a slide of one period of the thesis map in y (6 m) over a drift window still fails the
    # long-run bound, by far (d²/S ≈ 36 / 0.68 ≈ 53)
    h = HealthMonitor(th)
    _feed(h, 2000, np.zeros(2), rng)
    assert not h.drifting
    _feed(h, 50, np.array([0.0, -6.0]), rng)
    assert h.drifting and h.assess().drift > 40.0


def test_without_positions_the_drift_test_stays_silent() -> None:
    h = HealthMonitor()
    for _ in range(100):
        h.observe(0.1, P, 0.1)
    assert not h.drifting and math.isnan(h.assess().drift)


def _level_for(cov: np.ndarray, accuracy: float = 1.5) -> tuple[int, tuple[str, ...], float]:
    h = HealthMonitor(HealthThresholds(accuracy=accuracy))
    for _ in range(60):
        h.observe(0.1, cov, 0.1)
    got = h.assess()
    return got.level, got.codes, got.position_radius


@pytest.mark.parametrize('bad', [math.nan, math.inf])
def test_a_non_finite_position_covariance_is_an_error(bad: float) -> None:
    # NaN compares False with every threshold, so without its own test it would read as OK
    level, codes, _ = _level_for(np.array([[bad, 0.0], [0.0, 0.1]]))
    assert level == ERROR and codes[0] == 'position_std'
    h = HealthMonitor()
    for _ in range(60):
        h.observe(0.1, np.array([[bad, 0.0], [0.0, 0.1]]), 0.1)
    assert 'not finite' in h.assess().reasons[0]
    level, _, _ = _level_for(0.01 * np.eye(2))      # the same stream, finite: no error
    assert level < ERROR


def test_the_accuracy_level_is_the_probability_of_being_farther_than_the_accuracy() -> None:
    # the real-seabed bench's lost runs: sqrt(tr P) = 2.4 m, so sqrt(lambda_max) = 1.7 m is
    # under the 2 m position-std warning, but the 95 % radius 2.45 * 1.7 = 4.2 m is not 1.5 m
    round_ = (2.4 ** 2 / 2) * np.eye(2)
    level, codes, r95 = _level_for(round_)
    assert level == ERROR and codes == ('accuracy',)
    assert r95 == pytest.approx(math.sqrt(CHI2_2_95 * 2.4 ** 2 / 2))
    # an elongated P: where the round bound and the exact probability part. 0.7 m x 0.1 m
    # gives r95 = 1.71 m > 1.5 m, but P(|e| > 1.5 m) = 0.0325 (2 Phi(-1.5/0.7) = 0.0321 along
    # the major axis, plus the minor axis's share near x = +-1.5 m): the accuracy holds at
    # 96.7 %, no flag (the bound rule flagged it); 0.9 m x 0.1 m: above 2 Phi(-1.5/0.9) =
    # 0.096 > 0.05, ERROR
    from scipy.stats import norm
    h = HealthMonitor(HealthThresholds(accuracy=1.5))
    h.observe(0.1, np.diag([0.49, 0.01]), 0.1)
    got = h.assess()
    assert got.level == 0 and got.position_radius > 1.5
    assert 2 * norm.sf(1.5 / 0.7) < got.position_exceedance < 0.034
    assert _level_for(np.diag([0.81, 0.01]))[:2] == (ERROR, ('accuracy',))
    assert _level_for(np.diag([0.25, 0.01]))[0] == 0
    # the joint filter on the survey bench (0.1-0.3 m): silent; 0 turns the level off
    assert _level_for(0.09 * np.eye(2))[0] == 0
    assert _level_for(round_, accuracy=0.0)[0] == 0
    # the boundary of a round P, the same as the bound rule's: r95 = accuracy at
    # sigma = 1.5 / sqrt(chi2_2(0.95)), where exp(-r^2 / (2 sigma^2)) = 0.05
    s = 1.5 / math.sqrt(CHI2_2_95)
    assert _level_for((s * 1.001) ** 2 * np.eye(2))[0] == ERROR
    assert _level_for((s * 0.999) ** 2 * np.eye(2))[0] == 0


def test_the_95_percent_radius_holds_at_least_95_percent_of_consistent_errors() -> None:
    # the disk of radius sqrt(chi2_2(0.95) lambda_max) contains the 95 % ellipse
    rng = np.random.default_rng(12)
    n = 200_000
    for cov in (np.eye(2), np.array([[4.0, 1.5], [1.5, 1.0]]), np.diag([1.0, 1e-4])):
        e = rng.multivariate_normal(np.zeros(2), cov, n)
        r95 = math.sqrt(CHI2_2_95 * np.linalg.eigvalsh(cov)[-1])
        inside = np.mean(np.hypot(e[:, 0], e[:, 1]) <= r95)
        # round: exactly 0.95 (binomial std sqrt(0.95 * 0.05 / n) = 5e-4, 5 sigma); else more
        assert inside >= 0.95 - 5 * math.sqrt(0.95 * 0.05 / n)


def test_a_handed_over_exceedance_is_computed_only_when_assessed() -> None:
    """The pipeline hands a Gaussian sum's exceedance over as a function: observing many pairs
    calls none of them; an assessment calls the newest pair's once and reads it for the
    accuracy level, as it reads a probability handed over as a number."""
    calls: list[int] = []

    def of(k: int, p: float):
        return lambda: calls.append(k) or p

    mon = HealthMonitor(HealthThresholds(accuracy=1.5))
    cov = 0.01 * np.eye(2)
    for k in range(20):
        mon.observe(0.5, cov, 0.0, exceedance=of(k, 0.01))
    assert calls == []
    mon.observe(0.5, cov, 0.0, exceedance=of(20, 0.2))
    h = mon.assess()
    assert calls == [20] and h.position_exceedance == 0.2 and 'accuracy' in h.codes
    assert mon.assess().position_exceedance == 0.2 and calls == [20]
    mon.observe(0.5, cov, 0.0, exceedance=0.2)
    assert mon.assess().position_exceedance == 0.2 and calls == [20]


# ------------------------------------------------------------------ the consistency CUSUM


def _stream(rng: np.random.Generator, n: int, gated_share: float, variance: float
            ) -> np.ndarray:
    """``n`` normalized innovations: a share ``gated_share`` of them outliers far beyond the
    gate (8σ), the others ``N(0, variance)`` inside the 4σ gate (redrawn beyond it), the
    hypotheses of :class:`ConsistencyCusum` exactly."""
    nu = rng.normal(0.0, math.sqrt(variance), n)
    while (far := np.abs(nu) > 4.0).any():
        nu[far] = rng.normal(0.0, math.sqrt(variance), far.sum())
    out = rng.random(n) < gated_share
    nu[out] = 8.0 * np.sign(rng.normal(size=out.sum()))
    return nu


def test_a_consistent_stream_holds_the_cusum_false_alarm_probability() -> None:
    # α = 0.2 over H = 500 pairs (bound log(H/α) = 7.82) so that 400 streams of H pairs
    # measure the rate; the null hypothesis exactly (5 % outliers, N(0, 1) inside), where the
    # likelihood ratio is a martingale and only Ville's overshoot keeps the rate below α
    alpha, horizon, runs = 0.2, 500, 400
    rng = np.random.default_rng(12)
    alarms = 0
    for _ in range(runs):
        c = ConsistencyCusum(4.0, 0.05, 0.25, 3.0, alpha, horizon)
        assert c.bound == pytest.approx(math.log(horizon / alpha))
        for nu in _stream(rng, horizon, 0.05, 1.0).tolist():
            c.add(nu)
        alarms += c.alarms > 0
    # P(some alarm in H pairs) ≤ α; binomial 3σ tolerance on the count
    assert alarms <= runs * alpha + 3.0 * math.sqrt(runs * alpha * (1.0 - alpha))
    # fewer outliers than p0 only makes it rarer
    c = ConsistencyCusum(4.0, 0.05, 0.25, 3.0, alpha, horizon)
    assert c.expected_llr(0.01, 1.0) < c.expected_llr(0.05, 1.0) < 0.0


def test_an_inconsistent_stream_raises_the_cusum_within_its_delay() -> None:
    # the default alternative at α = 0.01 over 10⁴ pairs (bound log(10⁴/0.01) = 13.8); a lost
    # filter as the alternative describes it: 25 % gated, innovations inside the gate with 3×
    # the predicted variance. Wald: about bound / E₁[ℓ] = 13.8 / 0.48 ≈ 29 pairs to the alarm
    th = HealthThresholds()
    c = ConsistencyCusum(th.gate, th.consistency_outliers, th.consistency_gated,
                         th.consistency_kappa, 0.01, th.consistency_horizon)
    assert c.bound == pytest.approx(math.log(1e6))
    kl = c.expected_llr(0.25, 3.0)
    wald = c.bound / kl
    assert 25.0 < wald < 33.0
    rng = np.random.default_rng(4)
    delays = []
    for _ in range(200):
        c.reset()
        for k, nu in enumerate(_stream(rng, 1000, 0.25, 3.0).tolist(), start=1):
            if c.add(nu):
                delays.append(k)
                break
    assert len(delays) == 200                      # every stream alarms
    # Wald's approximation ignores the overshoot of the bound (longer) and the chance that
    # the walk starts high (shorter); the mean of 200 delays is within 15 % of it. The delay
    # of a random walk with drift μ = E₁[ℓ] and variance σ² = Var₁(ℓ) ≈ 1.29 is about inverse
    # Gaussian with standard deviation √(hσ²/μ³) ≈ 12.7 pairs, so P(delay > 3·29) ≈ 0.5 %:
    # at least 97 % of the streams alarm within 3× Wald's delay (18 s at 5 Hz)
    assert 0.85 * wald <= np.mean(delays) <= 1.15 * wald
    assert np.mean(np.array(delays) <= 3.0 * wald) >= 0.97


def test_the_monitor_is_lost_while_the_cusum_holds_and_recovers_after() -> None:
    rng = np.random.default_rng(5)
    h = HealthMonitor(HealthThresholds(consistency_alpha=1e-5, consistency_warmup=0,
                                       consistency_drift_pairs=0))
    assert h.assess().consistency_bound == pytest.approx(math.log(1e4 / 1e-5))   # 20.7
    for nu in _stream(rng, 2000, 0.05, 1.0).tolist():        # consistent: no alarm
        h.observe(nu, P, 0.1)
    assert 'consistency' not in h.assess().codes
    for nu in _stream(rng, 100, 0.3, 4.0).tolist():          # a filter sliding off
        h.observe(nu, P, 0.1)
    got = h.assess()
    assert got.level == ERROR and 'consistency' in got.codes[:got.errors]
    assert got.consistency >= got.consistency_bound
    # consistent again: ERROR until the evidence is spent (back at 0), then not
    for nu in _stream(rng, 1000, 0.02, 1.0).tolist():
        h.observe(nu, P, 0.1)
    assert 'consistency' not in h.assess().codes
    # off: never
    off = HealthMonitor(HealthThresholds(consistency_alpha=0.0))
    for nu in _stream(rng, 500, 0.5, 10.0).tolist():
        off.observe(nu, P, 0.1)
    assert 'consistency' not in off.assess().codes and off.assess().consistency_bound == math.inf
    with pytest.raises(ValueError, match='kappa'):
        ConsistencyCusum(4.0, 0.05, 0.25, 1.0, 0.01, 100)


def test_the_cusum_does_not_test_its_warm_up_pairs() -> None:
    # a stream lost from the start alarms only after the warm-up, and again after a reset
    rng = np.random.default_rng(6)
    nu = _stream(rng, 400, 0.3, 4.0).tolist()
    c = ConsistencyCusum(4.0, 0.05, 0.25, 3.0, 1e-5, 10_000, warmup=200)
    first = next(k for k, x in enumerate(nu, start=1) if c.add(x))
    assert first > 200 and c.value >= c.bound
    c.reset()
    assert c.value == 0.0 and not c.alarmed
    assert not any(c.add(x) for x in nu[:200])


def test_by_default_the_cusum_is_lost_only_with_a_slide_against_dead_reckoning() -> None:
    # the default: α = 0.01 over 10⁴ pairs (13.8), ERROR only with a drift failure within
    # 250 pairs of the alarm (docs/health.md §5.12)
    th = MapperConfig().health_thresholds
    assert (th.consistency_alpha, th.consistency_drift_pairs, th.consistency_warmup) == \
        (0.01, 250, 0)
    rng = np.random.default_rng(7)
    h = HealthMonitor(th)
    x = np.zeros(2)
    u = np.array([0.2, 0.0])

    def pairs(n: int, gated: float, variance: float, slide: np.ndarray) -> None:
        nonlocal x
        for nu in _stream(rng, n, gated, variance).tolist():
            x = x + u + slide / n
            h.observe(nu, P, 0.1, x + rng.normal(0.0, 0.3, 2), u, Q_DT)

    pairs(300, 0.05, 1.0, np.zeros(2))                  # consistent, on dead reckoning
    pairs(100, 0.3, 4.0, np.zeros(2))                   # inconsistent, on dead reckoning
    got = h.assess()
    assert h._cusum.alarmed and 'consistency' not in got.codes      # noqa: SLF001
    assert not h.drifting
    pairs(50, 0.3, 4.0, np.array([0.0, -6.0]))          # and now a 6 m slide in 10 s
    got = h.assess()
    assert h.drifting and got.level == ERROR and 'consistency' in got.codes[:got.errors]


@pytest.mark.parametrize('alpha', [1e-6, 0.001, 0.01, 0.05, 0.5])
def test_nis_bounds_are_the_chi2_quantiles(alpha: float) -> None:
    monitor = HealthMonitor(HealthThresholds(nis_alpha=alpha))
    n = np.array([1, 2, 3, 5, 10, 30, 100, 1000, 10_000, 100_000])
    got = np.array([monitor.nis_bounds(int(k)) for k in n])
    want = np.column_stack([chi2.ppf(0.5 * alpha, n) / n, chi2.ppf(1.0 - 0.5 * alpha, n) / n])
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)
    assert np.all(got[:, 0] < 1.0) and np.all(got[:, 1] > 1.0)
    assert np.isnan(monitor.nis_bounds(0)).all()

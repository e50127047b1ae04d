"""HealthMonitor: the drift test of the filter's move against dead reckoning."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wiener_mapping.stream.health import WARN, HealthMonitor, HealthThresholds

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
    th = HealthThresholds(drift_window=50, drift_alpha=1e-4)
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


def test_without_positions_the_drift_test_stays_silent() -> None:
    h = HealthMonitor()
    for _ in range(100):
        h.observe(0.1, P, 0.1)
    assert not h.drifting and math.isnan(h.assess().drift)

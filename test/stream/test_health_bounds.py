"""The health monitor's NIS bounds are scipy.stats' χ² quantiles, computed without scipy.stats.

``HealthMonitor.nis_bounds`` evaluates the quantile as scipy.stats.chi2.ppf does internally,
``2·P⁻¹(n/2, q)`` with the inverse regularized lower incomplete gamma function, so that the
nodes need not import scipy.stats (about 1.5 s of CPU at every start-up). The two must agree
to rounding for every window size the monitor meets and every admissible ``nis_alpha``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from wiener_mapping.stream.health import HealthMonitor, HealthThresholds


@pytest.mark.parametrize('alpha', [1e-6, 0.001, 0.01, 0.05, 0.5])
def test_nis_bounds_are_the_chi2_quantiles(alpha: float) -> None:
    monitor = HealthMonitor(HealthThresholds(nis_alpha=alpha))
    n = np.array([1, 2, 3, 5, 10, 30, 100, 1000, 10_000, 100_000])
    got = np.array([monitor.nis_bounds(int(k)) for k in n])
    want = np.column_stack([chi2.ppf(0.5 * alpha, n) / n, chi2.ppf(1.0 - 0.5 * alpha, n) / n])
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)
    assert np.all(got[:, 0] < 1.0) and np.all(got[:, 1] > 1.0)
    assert np.isnan(monitor.nis_bounds(0)).all()

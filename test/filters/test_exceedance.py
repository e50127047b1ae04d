"""The exact disk exceedance of a Gaussian and of a Gaussian sum (filters/exceedance.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import ncx2

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.exceedance import centred_exceeds, disk_exceedance, mixture_exceedance

R = 1.5


@pytest.mark.parametrize('lam', [1e-4, 0.01, 0.1, R * R / -2.0 / math.log(0.05), 1.0, 10.0])
@pytest.mark.parametrize('d', [0.0, 0.5, 1.4, 1.6, 3.0, 20.0])
def test_a_round_gaussian_gives_the_noncentral_chi2_tail(lam: float, d: float) -> None:
    # ‖x‖²/λ is χ²₂ with non-centrality ‖b‖²/λ; centred, the tail is exp(−r²/(2λ))
    b = d * np.array([0.6, -0.8])
    want = (ncx2.sf(R * R / lam, 2, d * d / lam) if d > 0
            else math.exp(-R * R / (2.0 * lam)))
    assert float(disk_exceedance(b, lam * np.eye(2), R)) == pytest.approx(want, abs=1e-9)


def test_an_elongated_offset_gaussian_agrees_with_sampling() -> None:
    rng = np.random.default_rng(4)
    n = 400_000
    cases = [(np.array([[0.5, 0.12], [0.12, 0.05]]), np.array([0.7, -0.3])),
             (np.array([[0.02, 0.01], [0.01, 0.3]]), np.array([1.2, 0.4])),
             (np.array([[0.002, 0.0], [0.0, 0.001]]), np.array([1.45, 0.3]))]
    got = disk_exceedance(np.array([b for _, b in cases]), np.array([p for p, _ in cases]), R)
    for (P, b), g in zip(cases, got):
        x = rng.multivariate_normal(b, P, size=n)
        p = float(np.mean(np.hypot(x[:, 0], x[:, 1]) > R))
        # 5 binomial standard errors: a false failure with probability 6·10⁻⁷
        assert abs(g - p) < 5.0 * math.sqrt(p * (1.0 - p) / n) + 1e-12


def test_degenerate_far_and_near_cases() -> None:
    # a line along x: P(|e| > r) = 2(1 − Φ(r/σ))
    from scipy.stats import norm
    line = np.array([[0.5, 0.0], [0.0, 0.0]])
    assert float(disk_exceedance([0.0, 0.0], line, R)) == pytest.approx(
        2.0 * norm.sf(R / math.sqrt(0.5)), abs=1e-9)
    assert float(disk_exceedance([30.0, 0.0], 0.01 * np.eye(2), R)) == 1.0
    assert float(disk_exceedance([0.0, 0.0], 1e-6 * np.eye(2), R)) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValidationError):
        disk_exceedance([0.0, 0.0], np.eye(2), 0.0)


def test_the_exact_tail_is_below_the_round_bound() -> None:
    # P ≤ λmax I: ‖e‖² is stochastically below λmax χ²₂, the current rule's bound (docs/health.md §2)
    rng = np.random.default_rng(5)
    A = rng.normal(size=(200, 2, 2)) * rng.uniform(0.05, 1.0, size=(200, 1, 1))
    P = A @ np.swapaxes(A, -1, -2)
    lmax = np.linalg.eigvalsh(P)[:, -1]
    exact = disk_exceedance(np.zeros((200, 2)), P, R)
    assert np.all(exact <= np.exp(-R * R / (2.0 * lmax)) + 1e-12)
    # and above the round disk of the best axis: ‖e‖² ≥ λmin χ²₂
    lmin = np.linalg.eigvalsh(P)[:, 0]
    assert np.all(exact >= np.exp(-R * R / (2.0 * lmin)) - 1e-12)
    # and equal to it where P is round
    assert float(disk_exceedance([0.0, 0.0], 0.3 * np.eye(2), R)) == pytest.approx(
        math.exp(-R * R / 0.6), abs=1e-12)


def test_a_mixture_is_the_weighted_sum_of_its_terms() -> None:
    m = np.array([[0.6, 0.0], [-0.6, 0.0], [5.0, 0.0]])
    P = np.array([0.04 * np.eye(2), 0.04 * np.eye(2), 0.01 * np.eye(2)])
    w = np.array([2.0, 2.0, 1.0])
    one = disk_exceedance(m - 0.5, P, R)
    assert mixture_exceedance(w, m, P, [0.5, 0.5], R) == pytest.approx(float(w @ one) / 5.0)


def test_the_decision_by_the_bounds_is_the_quadrature_s() -> None:
    """``centred_exceeds`` equals ``disk_exceedance(0, P, r) > p`` on seeded random
    covariances from round to elongated (axes 0.05–2 m), most of them inside the band the
    bounds leave open, singular ones included."""
    rng = np.random.default_rng(7)
    n = 400
    s = np.exp(rng.uniform(np.log(0.05), np.log(2.0), size=(n, 2)))
    ang = rng.uniform(0.0, np.pi, n)
    U = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1),
                  np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    P = U @ (s[:, :, None] ** 2 * np.eye(2)) @ np.swapaxes(U, -1, -2)
    P[:5] = np.array([[0.7 ** 2, 0.0], [0.0, 0.0]])          # singular: the minor axis is 0
    P[5] = 0.0
    exact = disk_exceedance(np.zeros(2), P, 1.5) > 0.05
    got = centred_exceeds(P, 1.5, 0.05)
    assert got.dtype == bool and got.shape == (n,)
    np.testing.assert_array_equal(got, exact)
    assert 0 < exact.sum() < n
    # the band the bounds leave open is exercised: the round-disk rule of the major axis says
    # ERROR for some that the exact test clears
    lam_max = np.linalg.eigvalsh(P)[:, -1]
    assert np.any((np.exp(-1.125 / np.maximum(lam_max, 1e-300)) > 0.05) & ~exact)


def test_non_finite_inputs_give_one_or_nan_without_warnings() -> None:
    # an overflowed covariance or offset: the truth is anywhere (1); a NaN tells nothing (NaN);
    # the finite entries of the same batch keep their values
    good = np.array([[0.3, 0.05], [0.05, 0.2]])
    P = np.stack([good, [[np.inf, 0.0], [0.0, 0.1]], [[np.nan, 0.0], [0.0, 0.1]], good])
    b = np.array([[0.2, -0.1], [0.0, 0.0], [0.0, 0.0], [np.inf, 0.0]])
    got = disk_exceedance(b, P, 1.5)        # warnings are errors in this suite
    assert got[0] == pytest.approx(float(disk_exceedance(b[0], good, 1.5)), abs=0.0)
    assert got[1] == 1.0 and np.isnan(got[2]) and got[3] == 1.0
    assert 0.0 < got[0] < 1.0

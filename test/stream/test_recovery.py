"""The relocalization bank (stream.recovery): what its jump measures."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.filters import FilterPrior, make_filter
from wiener_mapping.models import FourierBasis
from wiener_mapping.stream.recovery import HypothesisBank, PairRecord, RecoverySettings


def _bank() -> HypothesisBank:
    model = FourierBasis.preset('thesis')
    filt = make_filter('joint', model, 0.01 * np.eye(2), 0.01)
    k = model.size
    base = filt.initial(FilterPrior(np.full(k, 0.5), 0.01 * np.eye(k), np.zeros(2),
                                    0.04 * np.eye(2)))
    return HypothesisBank.seed(filt, base, RecoverySettings())


def test_the_jump_is_the_move_of_the_published_estimate_not_of_the_rewound_one() -> None:
    bank = _bank()
    # the bank was seeded at the rewound estimate (0, 0); by the end of its replay the
    # pipeline had corrected its estimate to (0.8, 0) and published that
    bank.published_at(np.array([0.8, 0.0]))
    bank.step(PairRecord(0, np.array([1.0, 0.0]), 1.0, 0.0, 0.0, 0.01, None), measure=False,
              prune=False)
    best = bank.filter.summary(bank.best_state()).position
    # both references follow the displacement since: (1.8, 0) and (1, 0)
    assert bank.jump() == pytest.approx(float(np.hypot(*(best - [1.8, 0.0]))))
    assert bank.rewound_jump() == pytest.approx(float(np.hypot(*(best - [1.0, 0.0]))))


def test_a_hypothesis_in_another_lattice_cell_must_win_by_the_cell_margin() -> None:
    """``cell_margin`` lowers the log-weight of exactly the hypotheses half a period or more
    from the dead-reckoned reference (along a periodic axis) by the margin, nothing else."""
    model = FourierBasis.preset('thesis')
    filt = make_filter('joint', model, 0.01 * np.eye(2), 0.01)
    k = model.size
    base = filt.initial(FilterPrior(np.full(k, 0.5), 0.01 * np.eye(k), np.zeros(2),
                                    0.04 * np.eye(2)))
    half = 0.5 * np.asarray(model.periods, dtype=float)
    width = half + 1.0              # beyond half a period: lattice-equivalent offsets seeded
    plain = HypothesisBank.seed(filt, base, RecoverySettings(max_hypotheses=2000,
                                                             cell_margin=0.0), width)
    margin = HypothesisBank.seed(filt, base, RecoverySettings(max_hypotheses=2000,
                                                              cell_margin=7.0), width)
    pos = filt.summary(plain.state).position
    far = np.any(np.abs(pos - plain.ref_mean) >= half, axis=1)
    assert far.any() and not far.all()
    # both are normalized to their best (a hypothesis near the reference): the difference is
    # the margin on the far ones
    np.testing.assert_allclose(plain._logw - margin._logw, 7.0 * far, atol=1e-12)  # noqa: SLF001


def test_the_state_budget_caps_the_hypotheses_of_large_models_only() -> None:
    """Each hypothesis holds a (K + 2)² joint covariance: the thesis model (11 terms) keeps its
    grid of 169 (13 × 13 over ±3 m), the 156-term hsgp model gets 250 000 / 158² → 10, seeded on
    a coarser grid that still spans ±3 m."""
    s = RecoverySettings()
    assert s.cap(11) == 200 and s.cap(156) == 10 and RecoverySettings(state_budget=1).cap(5) == 1
    assert _bank().size == 169
    model = FourierBasis.preset('thesis')
    filt = make_filter('joint', model, 0.01 * np.eye(2), 0.01)
    k = model.size
    base = filt.initial(FilterPrior(np.full(k, 0.5), 0.01 * np.eye(k), np.zeros(2),
                                    0.04 * np.eye(2)))
    small = HypothesisBank.seed(filt, base, RecoverySettings(state_budget=9 * (k + 2) ** 2))
    pos = filt.summary(small.state).position
    # a 3 x 3 grid: the spacing grew past 1.5 m so that one step each way fits in ±3 m
    assert small.size == 9
    assert np.all(1.5 < np.abs(pos).max(axis=0)) and np.all(np.abs(pos).max(axis=0) <= 3.0)


def test_frozen_map_weights_use_the_rewound_map_not_the_adapted_ones() -> None:
    model = FourierBasis.preset('thesis')
    filt = make_filter('joint', model, 0.01 * np.eye(2), 0.01)
    k = model.size
    rng = np.random.default_rng(3)
    theta = np.concatenate(([60.0], rng.uniform(0.5, 2.0, k - 1)))
    base = filt.initial(FilterPrior(theta, 0.05 * np.eye(k), np.zeros(2), 0.04 * np.eye(2)))
    banks = [HypothesisBank.seed(filt, base, RecoverySettings(frozen_map=f, prune=1e9))
             for f in (False, True)]
    y = model.features(np.array([[0.3, 0.1]]))[0] @ theta
    records = [PairRecord(0, np.zeros(2), 0.0, 0.0, float(y + 0.4), 0.01, None),
               PairRecord(0, np.array([0.2, 0.0]), 0.2, 0.0, float(y - 0.3), 0.01, None)]
    logliks = []
    for b in banks:
        got = []
        for i, rec in enumerate(records):
            b.step(rec, predict=i > 0, prune=False)
            got.append(b.loglik.copy())
        logliks.append(got)
    # the first depth: every hypothesis's map is still the rewound one, uncorrelated with its
    # position, so both weigh alike; the second: the adapted maps explain it differently
    np.testing.assert_allclose(logliks[1][0], logliks[0][0], rtol=0, atol=1e-9)
    assert np.max(np.abs(logliks[1][1] - logliks[0][1])) > 1e-3
    # the states themselves are the same filter's either way
    np.testing.assert_allclose(banks[1].state.mean, banks[0].state.mean, rtol=0, atol=1e-12)

"""The Gaussian sum of joint filters (docs/bank.md): one component is the joint filter, a split
and a merge keep the mixture's moments, and the bank keeps the mode a single Gaussian loses."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior, JointFilter
from wiener_mapping.filters.bank import BankState, JointBankFilter
from wiener_mapping.filters.joint import JointState
from wiener_mapping.models import FourierBasis
from wiener_mapping.stream.guard import healthy
from wiener_mapping.stream.health import (CHI2_2_95, ERROR, Health, HealthMonitor,
                                          HealthThresholds)
from wiener_mapping.stream.mapper import OnlineMapper
from wiener_mapping_sim.survey import ThesisDesign

from helpers import feed, synthetic_survey

BASIS = FourierBasis.preset('thesis')


def _bank(components: int = 45, q: float = 0.002) -> JointBankFilter:
    return JointBankFilter(JointFilter(BASIS, q, 0.01, saturation=2.0), components, 1.0, 12.0,
                           1.0)


def test_one_component_is_the_joint_filter() -> None:
    # no room to split: the bank runs the joint filter's update on a batch of one
    design = ThesisDesign(n_steps=300, sigma_w2=0.01, seed=4)
    rec = design.record(0, 0)
    y = BASIS.features(design.trajectory(0)) @ design.theta(0) + design.noise(0)
    prior = FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean, design.step_cov)
    joint = JointFilter(BASIS, design.process_noise_density, design.sigma_v2, saturation=2.0)
    bank = JointBankFilter(joint, 1, 1.0, 12.0, 1.0)
    a, b = joint.initial(prior), bank.initial(prior)
    for t in range(len(rec)):
        a, ia = joint.update(joint.predict(a, rec.displacements[t], rec.dts[t]), y[t])
        b, ib = bank.update(bank.predict(b, rec.displacements[t], rec.dts[t]), y[t])
        assert ib.innovation == pytest.approx(float(ia.innovation), rel=1e-9, abs=1e-12)
    ga, gb = joint.summary(a), bank.summary(b)
    assert b.size == 1
    np.testing.assert_allclose(gb.position, ga.position, rtol=0, atol=1e-10)
    np.testing.assert_allclose(gb.theta, ga.theta, rtol=0, atol=1e-10)
    np.testing.assert_allclose(gb.theta_cov, ga.theta_cov, rtol=0, atol=1e-12)


def _wide_state(f: JointBankFilter) -> BankState:
    rng = np.random.default_rng(5)
    k = BASIS.size
    theta = np.concatenate(([60.0], rng.uniform(0.5, 2.0, k - 1)))
    Z = np.zeros((k + 2, k + 2))
    Z[:2, :2] = [[0.8, 0.3], [0.3, 0.5]]
    Z[2:, 2:] = 0.2 * np.eye(k)
    Z[:2, 2:] = rng.normal(0.0, 0.05, (2, k))       # a cross-covariance to carry
    Z[2:, :2] = Z[:2, 2:].T
    assert np.all(np.linalg.eigvalsh(Z) > 0)
    z = np.concatenate(([3.0, 1.0], theta))
    return BankState(JointState(z[None], Z[None]), np.zeros(1))


def test_a_split_keeps_the_mixture_mean_and_covariance_exactly() -> None:
    # docs/bank.md §2: 3 × 3 children at ±1.5 σ along P's eigen-axes, weights 1/6, 2/3, 1/6,
    # child covariance Z − ¾ Z[:, :2] P⁻¹ Z[:2, :]; the mixture's two moments are the parent's
    f = _bank()
    parent = _wide_state(f)
    assert f.nonlinearity(parent)[0] > 0.01           # medium relief under P = 0.5–0.8 m²
    kids = f.split(parent, 0.01)
    assert kids.size == 9 and f.splits == 1
    m0, c0 = f.mixture_moments(parent)
    m1, c1 = f.mixture_moments(kids)
    np.testing.assert_allclose(m1, m0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c1, c0, rtol=0, atol=1e-12)
    for Zc in kids.components.cov:
        assert np.all(np.linalg.eigvalsh(Zc) > 0)
    # each child's position covariance is a quarter of the parent's
    np.testing.assert_allclose(kids.components.cov[:, :2, :2],
                               np.broadcast_to(0.25 * parent.components.cov[0, :2, :2],
                                               (9, 2, 2)), atol=1e-12)


def test_a_merge_is_moment_matching_and_pruning_drops_light_components() -> None:
    f = _bank()
    kids = f.split(_wide_state(f), 0.01)
    # merge everything (a huge distance): one component with the mixture's moments
    g = JointBankFilter(f.inner, 45, 1.0, 12.0, 100.0)
    one = g.reduce(kids.components, kids.log_weights)
    assert one.size == 1 and g.merges == 8
    m0, c0 = f.mixture_moments(kids)
    np.testing.assert_allclose(one.components.mean[0], m0, atol=1e-12)
    np.testing.assert_allclose(one.components.cov[0], c0, atol=1e-12)
    # a component e^-13 below the best is pruned (prune 12); the weights stay normalized
    lw = kids.log_weights.copy()
    lw[0] = lw.max() - 13.0
    kept = JointBankFilter(f.inner, 45, 1.0, 12.0, 0.0).reduce(kids.components, lw)
    assert kept.size == 8
    assert np.logaddexp.reduce(kept.log_weights) == pytest.approx(0.0, abs=1e-12)


def _line_run(f: object, seed: int, n: int = 150, q: float = 0.002,
              sigma0: float = 1.0) -> tuple[float, int]:
    """A straight 30 m line at 1.04 m/s over a known medium-relief seabed (θₙ ∈ [0.5, 2] m,
    Σθ = 10⁻⁸ I), 5 Hz depths with σv = 0.1 m, the start drawn from the prior N(x₀, σ0² I):
    the final position error (m) and the most components held."""
    rng = np.random.default_rng(seed)
    theta = np.concatenate(([60.0], rng.uniform(0.5, 2.0, BASIS.size - 1)))
    v, dt = np.array([1.0, 0.3]), 0.2
    x = np.empty((n, 2))
    x[0] = rng.uniform(0.0, 10.0, 2)
    steps = v * dt + rng.normal(0.0, np.sqrt(q * dt), (n - 1, 2))
    x[1:] = x[0] + np.cumsum(steps, axis=0)
    y = BASIS.features(x) @ theta + rng.normal(0.0, 0.1, n)
    prior = FilterPrior(theta, 1e-8 * np.eye(BASIS.size), x[0] + rng.normal(0.0, sigma0, 2),
                        sigma0 ** 2 * np.eye(2))
    s = f.initial(prior)                                             # type: ignore[attr-defined]
    most = 1
    for t in range(n):
        s = f.predict(s, v * dt if t else np.zeros(2), dt if t else 0.0)  # type: ignore[attr-defined]
        s, _ = f.update(s, y[t])                                     # type: ignore[attr-defined]
        most = max(most, int(getattr(s, 'size', 1)))
    g = f.summary(s)                                                 # type: ignore[attr-defined]
    return float(np.hypot(*(g.position - x[-1]))), most


def test_the_bank_keeps_the_start_a_single_joint_filter_loses() -> None:
    # a start 1 m uncertain on medium relief: the seabed curves under the prior, the joint
    # filter's single Gaussian slides into a wrong mode on seed 11 (4.2 m off at the end); the
    # bank splits the prior, the wrong children lose weight, and it ends within 0.2 m on every
    # seed (where the joint filter converges too, both end at the same place)
    for seed in range(12):
        joint_err, _ = _line_run(JointFilter(BASIS, 0.002, 0.01, saturation=2.0), seed)
        bank_err, most = _line_run(_bank(), seed)
        assert most > 9, 'the prior was not split'
        assert bank_err < 0.2, (seed, bank_err, joint_err)
        if seed == 11:
            assert joint_err > 3.0, joint_err
        elif joint_err < 0.2:
            assert bank_err == pytest.approx(joint_err, abs=1e-3)


def test_the_pipeline_runs_the_bank_and_reports_its_components() -> None:
    survey = synthetic_survey(200, seed=3)
    cfg = replace(survey.config, bank_components=45, initial_covariance=(1.0,))
    mapper = OnlineMapper(cfg)
    updates = feed(mapper, survey)
    assert len(updates) == 200 and healthy(mapper.state)
    assert mapper.stats().numerical == 0
    assert max(u.hypotheses for u in updates) > 1           # the split prior
    assert all(np.isfinite(u.position).all() for u in updates)
    assert mapper.health().level in (0, 1, 2)


def test_a_bank_needs_the_joint_filter_on_a_global_map() -> None:
    survey = synthetic_survey(10, seed=3)
    with pytest.raises(ValidationError, match='bank_components'):
        OnlineMapper(replace(survey.config, filter='rbpf', bank_components=9))
    with pytest.raises(ValidationError, match='components'):
        JointBankFilter(JointFilter(BASIS, 0.01, 0.01), 0, 1.0, 12.0, 1.0)


def test_no_split_where_the_map_is_unknown() -> None:
    # docs/bank.md §2: a split needs the map's share of the depth variance below map_ratio·η;
    # with Σθ = 5 I it is not, with 10⁻⁸ I it is
    f = JointBankFilter(JointFilter(BASIS, 0.002, 0.01), 45, 1.0, 12.0, 1.0, map_ratio=1.0)

    def with_map_variance(v: float) -> BankState:
        wide = _wide_state(f)
        z, Z = wide.components.mean.copy(), wide.components.cov.copy()
        Z[0, 2:, 2:] = v * np.eye(BASIS.size)
        Z[0, :2, 2:] = Z[0, 2:, :2] = 0.0
        return BankState(JointState(z, Z), wide.log_weights)

    unknown, known = with_map_variance(5.0), with_map_variance(1e-8)
    eta, map_var = f.nonlinearity(unknown)
    assert map_var[0] > eta[0] > 0.01
    assert f.split(unknown, 0.01).size == 1
    eta, map_var = f.nonlinearity(known)
    assert map_var[0] < 1e-6 < 0.01 < eta[0]
    assert f.split(known, 0.01).size == 9


def test_the_pipeline_relocalizes_a_bank_through_its_joint_filter() -> None:
    # docs/bank.md §5: a wrong, confident fix (1.6 m off, σ 0.1 m) makes the depths disagree;
    # the relocalization seeds joint-filter hypotheses from the mixture's moments and hands
    # the winner back as a bank of one component
    survey = synthetic_survey(700, seed=0)
    mapper = OnlineMapper(replace(survey.config, bank_components=45))
    feed(mapper, survey, stop=300)
    wrong = survey.positions[299] + np.array([1.2, -1.0])
    mapper.set_pose(int(survey.depth_ns[299]), wrong, 0.01 * np.eye(2))
    updates = feed(mapper, survey, start=300)
    assert mapper.stats().relocalizations >= 1
    assert isinstance(mapper._state, BankState) and healthy(mapper.state)
    assert all(np.isfinite(u.position).all() for u in updates)
    assert np.hypot(*(updates[-1].position - survey.positions[-1])) < 0.5


def test_the_mode_publishes_the_heaviest_component_and_its_neighbours_only() -> None:
    # two components 2 m apart (σ 0.1 m) and one 0.1 m from the heavier: the mixture's
    # covariance holds the 2 m spread, the mode's only the close pair (docs/bank.md §4)
    k = BASIS.size
    Z = np.zeros((3, k + 2, k + 2))
    Z[:, :2, :2] = 0.01 * np.eye(2)
    Z[:, 2:, 2:] = 0.01 * np.eye(k)
    z = np.zeros((3, k + 2))
    z[:, 2] = 60.0
    z[1, :2] = [2.0, 0.0]
    z[2, :2] = [0.1, 0.0]
    state = BankState(JointState(z, Z), np.log([0.5, 0.4, 0.1]))
    inner = JointFilter(BASIS, 0.002, 0.01)
    mixture = JointBankFilter(inner, 45, 1.0, 12.0, 1.0).summary(state)
    mode = JointBankFilter(inner, 45, 1.0, 12.0, 1.0, publish='mode').summary(state)
    assert mixture.position_cov[0, 0] > 0.9
    np.testing.assert_allclose(mode.position, [0.1 * 0.1 / 0.6, 0.0], atol=1e-12)
    # weights 5/6 and 1/6 renormalized: 0.01 m² + w₁w₂·(0.1 m)²
    assert mode.position_cov[0, 0] == pytest.approx(0.01 + (5 / 6) * (1 / 6) * 0.1 ** 2,
                                                    rel=1e-9)
    with pytest.raises(ValidationError, match='publish'):
        JointBankFilter(inner, 45, 1.0, 12.0, 1.0, publish='dominant')


def test_one_component_pings_as_the_joint_filter() -> None:
    # a ping of five beams: a bank of one component is the joint filter's ping update, and its
    # predictive innovation per beam is the joint filter's
    design = ThesisDesign(n_steps=20, sigma_w2=0.01, seed=5)
    prior = FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean, design.step_cov)
    joint = JointFilter(BASIS, design.process_noise_density, design.sigma_v2, saturation=2.0)
    bank = JointBankFilter(joint, 1, 1.0, 12.0, 1.0)
    offsets = np.array([[-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    truth = design.x0_mean + np.array([0.3, -0.2])
    depths = BASIS.features(truth + offsets) @ design.theta(0)
    a, ia = joint.update_points(joint.initial(prior), depths, offsets)
    b, ib = bank.update_points(bank.initial(prior), depths, offsets)
    assert b.size == 1 and np.shape(ib.innovation) == (5,)
    np.testing.assert_allclose(ib.innovation, ia.innovation, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ib.innovation_var, ia.innovation_var, rtol=1e-9)
    np.testing.assert_array_equal(ib.accepted, ia.accepted)
    np.testing.assert_allclose(bank.summary(b).position, joint.summary(a).position,
                               rtol=0, atol=1e-10)


def _two_children(separation: float, sigma: float) -> BankState:
    """Two equally weighted components ``separation`` m apart along x, position std ``sigma``
    m each, the map known (θ of the thesis basis, Σθ = 10⁻⁶ I)."""
    k = BASIS.size
    z = np.zeros((2, 2 + k))
    z[:, 2] = 60.0
    z[0, 0], z[1, 0] = -0.5 * separation, 0.5 * separation
    Z = np.zeros((2, 2 + k, 2 + k))
    Z[:, :2, :2] = sigma ** 2 * np.eye(2)
    Z[:, 2:, 2:] = 1e-6 * np.eye(k)
    lw = np.log(np.full(2, 0.5))
    return BankState(JointState(z, Z), lw)


def _assessed(f: JointBankFilter, state: BankState) -> Health:
    h = HealthMonitor(HealthThresholds(accuracy=1.5))
    g = f.summary(state)
    h.observe(0.1, g.position_cov, 0.1, exceedance=f.position_exceedance(state, 1.5))
    return h.assess()


def test_two_close_equal_children_are_not_lost_but_two_far_modes_are() -> None:
    f = _bank()
    # children 1.5 m apart, std 0.2 m: the mixture's covariance is 0.04 + 0.75² = 0.60 m² along
    # x, its 95 % radius 1.90 m > 1.5 m (the moment-matched rule's ERROR), but each child is
    # 0.75 m from the published mean: P(farther than 1.5 m) ≈ Φ(−0.75/0.2) = 9·10⁻⁵
    close = _two_children(1.5, 0.2)
    got = _assessed(f, close)
    assert got.position_radius > 1.5
    assert got.position_exceedance < 1e-3
    assert 'accuracy' not in got.codes and got.level != ERROR
    # modes 8 m apart (a lattice cell off): the published mean lies 4 m from either, the
    # truth is farther than 1.5 m from it with probability ≈ 1
    far = _assessed(f, _two_children(8.0, 0.2))
    assert far.position_exceedance > 0.999
    assert far.level == ERROR and far.codes[:far.errors] == ('accuracy',)
    # the weights matter: a 99:1 split of the far modes publishes a mean 0.08 m from the
    # heavier one, and only the light mode (and the heavier one's tail) lies beyond 1.5 m
    state = _two_children(8.0, 0.2)
    state = BankState(state.components, np.log(np.array([0.99, 0.01])))
    p = f.position_exceedance(state, 1.5)
    assert p == pytest.approx(0.01, abs=1e-4)


def test_a_bank_that_never_splits_reports_the_joint_filters_level() -> None:
    # the same seeded survey through the pipeline: the joint filter (health from its
    # covariance) and a bank held at one component (health from the bank's exceedance,
    # handed over by the pipeline): the same exceedance and level at every pair
    survey = synthetic_survey(150, seed=6)
    runs = []
    for extra in ({}, {'bank_components': 45, 'bank_split_threshold': 1e12}):
        cfg = replace(survey.config, initial_covariance=(0.6,), **extra)
        mapper = OnlineMapper(cfg)
        seen = []
        every = np.searchsorted(survey.velocity_ns, survey.depth_ns)
        k = 0
        for j in range(len(survey.depth_ns)):
            for k in range(k, every[j] + 1):
                mapper.add_velocity(int(survey.velocity_ns[k]), *survey.velocity[k], 'map')
            k = every[j] + 1
            if mapper.add_depth(int(survey.depth_ns[j]), survey.depth[j], 0.0, 0.5, 200.0,
                                'sonar'):
                h = mapper.health()
                seen.append((h.level, h.codes, h.position_exceedance, h.position_radius))
        runs.append(seen)
    joint, bank = runs
    assert len(joint) == len(bank) > 100
    assert [s[:2] for s in joint] == [s[:2] for s in bank]
    np.testing.assert_allclose([s[2] for s in bank], [s[2] for s in joint], rtol=1e-9,
                               atol=1e-12)
    # the start (σ0² = 0.6 m², round: r95 = 1.9 m) is ERROR by both rules, then it clears
    assert joint[0][0] == ERROR and 'accuracy' in joint[0][1]
    assert 'accuracy' not in joint[-1][1]
    # where the exact level and the round bound (r95 > 1.5 m) part, the covariance is
    # elongated: the exact probability is below 5 % while the worst axis's bound is above
    for level, codes, p, r95 in joint:
        assert ('accuracy' in codes) == (p > 0.05)
        if r95 > 1.5 and 'accuracy' not in codes:
            assert p < 0.05 < math.exp(-1.5 ** 2 * CHI2_2_95 / (2.0 * r95 ** 2))

"""The pipeline's companion cloud (OnlineMapper, companion_particles): a filter put one lattice
period off is re-centred on the cloud and keeps its map; off by default."""

from __future__ import annotations

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.mapper import MapperConfig, OnlineMapper

import pytest

from helpers import feed, synthetic_survey

PERIOD_X = 10.0     # the thesis basis's lattice period along x (m)


def _put_off(mapper: OnlineMapper, offset: np.ndarray) -> None:
    """Move the filter's position by ``offset`` and nothing else: the cloud, the health and the
    kept pairs are left as they were (a slide that no input explains)."""
    g = mapper.state
    mapper._state = mapper._reseat(g, np.asarray(g.position) + offset,  # noqa: SLF001
                                   np.asarray(g.position_cov))
    mapper._summary = mapper._filter.summary(mapper._state)  # noqa: SLF001


def _run(particles: int, seed: int) -> tuple[OnlineMapper, np.ndarray, np.ndarray]:
    # recovery off: only the cloud can bring the filter back
    survey = synthetic_survey(220, seed=seed, q=0.01, velocity_frame='map',
                              depth_frame='sonar', recovery=False,
                              companion_particles=particles)
    k = survey.config.model.size
    mapper = OnlineMapper(survey.config, map_prior=(survey.theta, np.full(k, 1e-8)))
    feed(mapper, survey, stop=100)
    theta_before = np.array(mapper.state.theta)
    _put_off(mapper, np.array([PERIOD_X, 0.0]))
    updates = feed(mapper, survey, start=100)
    return mapper, np.array(updates[-1].position) - survey.positions[-1], theta_before


@pytest.mark.parametrize('seed', [0, 1])
def test_a_filter_put_a_period_off_is_re_centred_on_the_cloud(seed: int) -> None:
    mapper, error, theta = _run(1000, seed)
    st = mapper.stats()
    assert st.recentres >= 1
    assert st.relocalizations >= st.recentres
    # back on the track: within the cloud's radius, far from the 10 m period
    assert np.hypot(*error) < 1.0
    # the map was kept (known, variance 1e-8: it cannot have moved by more than noise)
    np.testing.assert_allclose(mapper.state.theta, theta, atol=1e-3)
    events = [e.message for e in mapper.pop_events() if e.kind == 'relocalized']
    assert any('re-centred on the position cloud' in m for m in events)
    # the move was a period: reported as the relocalization's jump, ERROR until a clean window
    assert mapper.health().relocalizations >= 1


def test_without_the_cloud_the_filter_stays_a_period_off() -> None:
    mapper, error, _ = _run(0, 0)
    assert mapper.stats().recentres == 0
    assert abs(abs(error[0]) - PERIOD_X) < 1.0


def test_the_cloud_is_off_by_default_and_refused_where_it_has_no_map_to_follow() -> None:
    assert MapperConfig().companion_particles == 0
    with pytest.raises(ValidationError, match='companion_particles'):
        MapperConfig(filter='rbpf', companion_particles=100)
    with pytest.raises(ValidationError, match='companion_alpha'):
        MapperConfig(companion_alpha=0.0)


def test_a_relocalization_trigger_with_no_kept_pairs_waits_for_the_next_pair() -> None:
    # a re-centring drops the kept pairs at the pair whose health may also trigger the bank
    # (nominal A mild seed 2 of bench/surveys.py raised IndexError there)
    survey = synthetic_survey(20, seed=0, velocity_frame='map', depth_frame='sonar',
                              companion_particles=100)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey, stop=10)
    mapper._history.clear()  # noqa: SLF001
    mapper._relocalize()  # noqa: SLF001
    assert mapper.hypotheses() == 1 and mapper.stats().relocalizations == 0
    feed(mapper, survey, start=10)
    assert len(mapper._history) == 10  # noqa: SLF001

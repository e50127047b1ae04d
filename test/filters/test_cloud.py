"""The companion position cloud (filters.cloud): it follows a known track on a known map and
finds the heavier of two modes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.cloud import CloudMode, PositionCloud
from wiener_mapping.models.fourier import FourierBasis

from helpers import synthetic_survey

#: χ²₂(0.9): the median of the truth's squared Mahalanobis distance from a consistent Gaussian
#: posterior is χ²₂(0.5) = 1.39, so a median above χ²₂(0.9) means the cloud is overconfident or
#: off the track (the checks of one run are correlated, so their median is not tighter).
CHI2_2_90 = -2.0 * math.log(0.1)


def _pair_steps(survey: object) -> np.ndarray:
    """The displacement between consecutive pings (zero-order hold of the velocity)."""
    every = np.searchsorted(survey.velocity_ns, survey.depth_ns)
    dt = np.diff(survey.velocity_ns) / 1e9
    step = survey.velocity[:-1] * dt[:, None]
    cum = np.vstack([np.zeros(2), np.cumsum(step, axis=0)])
    return np.diff(cum[every], axis=0)


@pytest.mark.parametrize('seed', [0, 1])
def test_cloud_follows_a_known_track_on_a_known_map(seed: int) -> None:
    q = 0.01
    survey = synthetic_survey(300, seed=seed, q=q)
    cfg = survey.config
    cloud = PositionCloud(cfg.model, q, 1000, outlier_probability=0.02, outlier_width=20.0,
                          seed=seed)
    cloud.start(cfg.initial_position_vector, cfg.initial_covariance_matrix)
    theta_cov = 1e-8 * np.eye(cfg.model.size)          # the map known
    dt = 0.5
    steps = _pair_steps(survey)
    d2 = []
    for j in range(len(survey.depth)):
        if j:
            cloud.predict(steps[j - 1], dt)
        cloud.update(float(survey.depth[j]), 0.01, survey.theta, theta_cov)
        if j >= 20 and j % 10 == 0:
            mode = cloud.main_mode(2.0)
            d = survey.positions[j] - mode.mean
            assert mode.weight > 0.9
            assert np.hypot(*d) < 2.0           # the truth inside the main mode at every check
            d2.append(float(d @ np.linalg.solve(mode.cov, d)))
    # the position posterior on a curved seabed is not Gaussian, so no χ² bound per check
    # holds; the typical distance does (measured medians 1.1-2.2 on seeds 0-2)
    assert np.median(d2) < CHI2_2_90
    # and the cloud is narrower than dead reckoning after 150 s (q·t = 1.5 m² per axis)
    assert np.linalg.eigvalsh(cloud.main_mode(2.0).cov).max() < 0.1


def test_main_mode_is_the_heavier_of_two_modes_a_period_apart() -> None:
    model = FourierBasis.preset('thesis')
    cloud = PositionCloud(model, 0.01, 2000, outlier_probability=0.0, outlier_width=1.0, seed=3)
    rng = np.random.default_rng(3)
    a = np.array([5.0, 2.0]) + 0.3 * rng.standard_normal((1400, 2))
    b = np.array([15.0, 2.0]) + 0.3 * rng.standard_normal((600, 2))
    cloud.particles = np.vstack([b, a])
    mode = cloud.main_mode(2.0)
    assert isinstance(mode, CloudMode)
    # 1400 of 2000 within 2 m (6.7 σ) of the heavy blob's centre: 0.7 up to the sampling error
    assert abs(mode.weight - 0.7) < 1e-3
    assert np.linalg.norm(mode.mean - [5.0, 2.0]) < 4 * 0.3 / math.sqrt(1400)
    np.testing.assert_allclose(mode.cov, 0.09 * np.eye(2), atol=0.02)
    # the weights decide, not the particle counts
    lw = np.r_[np.full(600, math.log(0.8 / 600)), np.full(1400, math.log(0.2 / 1400))]
    cloud.log_weights = lw
    assert np.linalg.norm(cloud.main_mode(2.0).mean - [15.0, 2.0]) < 0.1


def test_distance_is_the_mahalanobis_distance_of_the_difference() -> None:
    mode = CloudMode(1.0, np.array([1.0, 2.0]), np.diag([0.5, 1.0]))
    d2 = PositionCloud.distance(mode, np.array([2.0, 0.0]), np.diag([0.5, 1.0]))
    assert d2 == pytest.approx(1.0 / 1.0 + 4.0 / 2.0)
    assert PositionCloud.distance(mode, np.zeros(2), -np.diag([0.5, 1.0])) == math.inf


def test_bad_arguments_are_refused_by_name() -> None:
    model = FourierBasis.preset('thesis')
    with pytest.raises(ValidationError, match='particles'):
        PositionCloud(model, 0.01, 0, outlier_probability=0.0, outlier_width=1.0)
    with pytest.raises(ValidationError, match='outlier_probability'):
        PositionCloud(model, 0.01, 10, outlier_probability=1.0, outlier_width=1.0)
    cloud = PositionCloud(model, 0.01, 10, outlier_probability=0.0, outlier_width=1.0)
    with pytest.raises(ValidationError, match='mean'):
        cloud.start([math.nan, 0.0], np.eye(2))
    with pytest.raises(ValidationError, match='radius'):
        cloud.main_mode(0.0)

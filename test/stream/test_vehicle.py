"""Vehicle inputs converted into the mapper's samples (wiener_mapping.stream.vehicle,
docs/vehicle.md, docs/multibeam.md §1, §4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wiener_mapping.filters.points import error_covariance
from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper
from wiener_mapping.stream.samples import DepthSample
from wiener_mapping.stream.vehicle import (STANDARD_GRAVITY, VehicleConfig, VehicleInputs,
                                           pressure_depth, quaternion_matrix, quaternion_yaw,
                                           yaw_quaternion)

T0 = 1_700_000_000 * NS_PER_S
MS = 1_000_000


class Recorder:
    """A stand-in mapper sink: the real mapper's ``add`` with every offered sample recorded."""

    def __init__(self, **config: object) -> None:
        self.mapper = OnlineMapper(MapperConfig(**config))
        self.samples: list[object] = []
        add = self.mapper.add

        def record(sample: object, **options: object) -> list[object]:
            self.samples.append(sample)
            return add(sample, **options)  # type: ignore[arg-type]

        self.mapper.add = record  # type: ignore[method-assign]


def test_quaternions_give_rep103_yaw_and_rotation() -> None:
    for yaw in (0.0, 0.3, -2.0, math.pi - 1e-9):
        q = yaw_quaternion(yaw)
        assert quaternion_yaw(*q) == pytest.approx(math.remainder(yaw, 2 * math.pi), abs=1e-9)
        R = quaternion_matrix(*q)
        np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [math.cos(yaw), math.sin(yaw), 0.0],
                                   atol=1e-12)


def test_pressure_to_depth_uses_density_gravity_and_the_atmosphere() -> None:
    assert pressure_depth(101325.0 + 1025.0 * STANDARD_GRAVITY * 12.5, 101325.0,
                          1025.0) == pytest.approx(12.5)


def test_body_velocity_waits_for_the_attitude_and_is_rotated_by_the_interpolated_yaw() -> None:
    rec = Recorder()
    v = VehicleInputs(rec.mapper, VehicleConfig(motion_input='body_twist',
                                                heading_variance=1e-4))
    v.add_attitude(T0, yaw_quaternion(0.0))
    # a velocity between two attitudes waits until the later one arrives
    assert v.add_body_velocity(T0 + 50 * MS, 2.0, 0.0) == []
    assert rec.samples == []
    v.add_attitude(T0 + 100 * MS, yaw_quaternion(math.pi / 2))
    (s,) = rec.samples
    yaw = math.pi / 4                           # halfway
    assert (s.vx, s.vy) == pytest.approx((2.0 * math.cos(yaw), 2.0 * math.sin(yaw)))
    # the first sample has no period yet; the next one carries σψ²|v|² h
    v.add_body_velocity(T0 + 150 * MS, 2.0, 0.0, np.diag([0.01, 0.04]))
    v.add_attitude(T0 + 200 * MS, yaw_quaternion(math.pi / 2))
    s = rec.samples[-1]
    assert s.variance == pytest.approx(1e-4 * 4.0 * 0.1 + 0.04 * 0.1)


def test_body_velocity_without_an_attitude_is_rejected_by_name() -> None:
    rec = Recorder()
    v = VehicleInputs(rec.mapper, VehicleConfig(motion_input='body_twist', heading_max_age=0.2))
    v.add_body_velocity(T0, 1.0, 0.0)
    v.add_body_velocity(T0 + 300 * MS, 1.0, 0.0)      # newer data: the first stops waiting
    assert v.rejected['body_velocity']['no_attitude'] == 1
    v.add_body_velocity(T0, math.nan, 0.0)
    v.add_body_velocity(0, 1.0, 0.0)
    assert v.rejected['body_velocity']['non_finite'] == 1
    assert v.rejected['body_velocity']['zero_stamp'] == 1
    assert rec.samples == []


def test_odometry_increments_are_reproduced_exactly() -> None:
    rec = Recorder(velocity_frame='odom')
    v = VehicleInputs(rec.mapper, VehicleConfig(motion_input='odometry'))
    rng = np.random.default_rng(0)
    xy = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    for k, (x, y) in enumerate(xy):
        v.add_odometry(T0 + k * 100 * MS, float(x), float(y), yaw_quaternion(0.1 * k),
                       np.diag([0.01, 0.02]), 'odom')
    vel = rec.samples
    assert len(vel) == 29
    # each sample, held over its period, moves by exactly the pose increment
    for k, s in enumerate(vel):
        assert s.stamp_ns == T0 + k * 100 * MS
        np.testing.assert_allclose(np.array([s.vx, s.vy]) * 0.1, xy[k + 1] - xy[k], rtol=1e-12)
        assert s.variance == pytest.approx(0.02 * 0.1)
    # and the orientation is an attitude
    assert v.attitude_at(T0 + 500 * MS) is not None


def test_altitude_plus_vehicle_depth_is_the_seabed_depth() -> None:
    rec = Recorder(measurement_variance=0.02)
    v = VehicleInputs(rec.mapper, VehicleConfig(vehicle_depth_input='pressure',
                                                vehicle_depth_slop=0.02))
    p = 101325.0 + 1025.0 * STANDARD_GRAVITY * 30.0
    v.add_pressure(T0, p, (1025.0 * STANDARD_GRAVITY) ** 2 * 1e-4)
    v.add_altitude(DepthSample(T0 + 5 * MS, 8.0, 0.01, 0.5, 100.0, 'alt'))
    v.add_pressure(T0 + 100 * MS, p, 0.0)                  # releases the pair
    (d,) = rec.samples
    assert d.range == pytest.approx(38.0)
    assert d.variance == pytest.approx(0.01 + 1e-4)
    assert (d.min_range, d.max_range) == pytest.approx((30.5, 130.0))
    # an invalid altitude reaches the mapper unshifted and is counted there by its reason
    v.add_altitude(DepthSample(T0 + 200 * MS, math.inf, 0.01, 0.5, 100.0, 'alt'))
    assert rec.mapper.stats().rejected['depth']['range_no_return'] == 1


def test_the_vehicle_depth_is_interpolated_to_the_sounding_stamp() -> None:
    """A vehicle diving at 1 m/s sampled at 10 Hz: a sounding 30 ms after a sample is paired
    with it (the nearest) but gets the depth 30 ms later, linear between the two samples; a
    sounding after the newest sample keeps the paired one."""
    rec = Recorder(measurement_variance=0.02)
    v = VehicleInputs(rec.mapper, VehicleConfig(vehicle_depth_input='depth',
                                                vehicle_depth_slop=0.05))
    for k in range(3):
        v.add_vehicle_depth(T0 + k * 100 * MS, 30.0 + 0.1 * k, 1e-4)
        if k == 0:
            v.add_altitude(DepthSample(T0 + 30 * MS, 8.0, 0.01, 0.5, 100.0, 'alt'))
    (d,) = rec.samples
    assert d.range == pytest.approx(38.03, abs=1e-12)
    assert d.variance == pytest.approx(0.01 + 1e-4)
    assert v.vehicle_depth_at(T0 + 230 * MS, 30.2) == 30.2
    assert v.vehicle_depth_at(T0 + 150 * MS, 0.0) == pytest.approx(30.15, abs=1e-12)


def test_multibeam_returns_become_a_ping_in_the_map_frame() -> None:
    rec = Recorder()
    cfg = VehicleConfig(sonar_input='multibeam', multibeam_range_variance=0.01,
                        multibeam_angle_variance=1e-4, heading_variance=4e-6)
    v = VehicleInputs(rec.mapper, cfg)
    yaw = 0.5
    v.add_attitude(T0, yaw_quaternion(yaw))
    v.add_attitude(T0 + 20 * MS, yaw_quaternion(yaw))
    alpha = np.array([-0.8, 0.0, 0.6])
    rho = np.array([20.0, 15.0, 18.0])
    pts = np.stack([np.zeros(3), rho * np.sin(alpha), -rho * np.cos(alpha)], axis=1)
    pts = np.vstack([pts, [math.nan, 0.0, -1.0], [0.0, 0.0, 2.0]])   # bad and above the sonar
    v.add_returns(T0 + 10 * MS, pts, 'mb')
    (ping,) = rec.samples
    np.testing.assert_allclose(ping.depths, rho * np.cos(alpha))
    port = np.array([-math.sin(yaw), math.cos(yaw)])
    np.testing.assert_allclose(ping.offsets, (rho * np.sin(alpha))[:, None] * port, atol=1e-12)
    # on a flat seabed (g = 0) the residual variance grows with the beam angle: the range
    # error along the beam, the pointing error across it (docs/multibeam.md §4)
    diag, dense = error_covariance(ping.errors, np.zeros((3, 2)))
    np.testing.assert_allclose(diag, 0.01 * np.cos(alpha) ** 2 + 1e-4 * (rho * np.sin(alpha)) ** 2)
    np.testing.assert_allclose(dense, 0.0, atol=1e-15)
    # on a slope the heading error turns the footprints: a shared, rank-one term
    g = np.tile([0.3, -0.2], (3, 1))
    _, dense = error_covariance(ping.errors, g)
    turn = np.einsum('bd,bd->b', g, np.stack([-ping.offsets[:, 1], ping.offsets[:, 0]], axis=1))
    np.testing.assert_allclose(dense, 4e-6 * np.outer(turn, turn), rtol=1e-12, atol=1e-15)
    assert v.rejected['beams']['non_finite'] == 1 and v.rejected['beams']['above_sonar'] == 1
    assert v.received['beams'] == 5 and v.received['ping'] == 1
    # the mapper paired it like a reading (its first pair initializes the filter)
    assert rec.mapper.stats().received['depth'] == 1


def test_a_ping_updates_the_mapper_and_an_empty_one_is_rejected() -> None:
    mapper = OnlineMapper(MapperConfig(depth_min_period=0.0, sync_slop=0.06))
    offsets = np.stack([np.zeros(8), np.linspace(-5.0, 5.0, 8)], axis=1)
    theta = mapper.config.prior.mean
    from wiener_mapping.stream.samples import PingSample
    updates = []
    for k in range(20):
        t = T0 + k * 100 * MS
        mapper.add_velocity(t, 0.5, 0.0)
        x = np.array([0.05 * k, 0.0])
        y = mapper.basis.features(x + offsets) @ theta
        updates += mapper.add(PingSample(t, y, offsets, np.full(8, 0.01), ''))
    assert len(updates) >= 18
    assert all(u.accepted for u in updates)
    before = mapper.stats().rejected['depth']['no_valid_beams']
    mapper.add(PingSample(T0 + 30 * 100 * MS, np.full(3, math.nan), np.zeros((3, 2)),
                          np.ones(3)))
    assert mapper.stats().rejected['depth']['no_valid_beams'] == before + 1


def _ping_survey(mapper: OnlineMapper, n: int, start: int = 0) -> list[object]:
    from wiener_mapping.stream.samples import PingSample
    offsets = np.stack([np.zeros(8), np.linspace(-5.0, 5.0, 8)], axis=1)
    theta = mapper.config.prior.mean
    updates: list[object] = []
    for k in range(start, start + n):
        t = T0 + k * 100 * MS
        updates += mapper.add_velocity(t, 0.5, 0.0)
        y = mapper.basis.features(np.array([0.05 * k, 0.0]) + offsets) @ theta
        updates += mapper.add(PingSample(t, y, offsets, np.full(8, 0.01), ''),
                              shed=k == start + n - 1 and start > 0)
    return updates


def test_pings_pass_the_stamp_gate_and_can_be_shed() -> None:
    from wiener_mapping.stream.samples import PingSample
    mapper = OnlineMapper(MapperConfig(depth_min_period=0.0, sync_slop=0.06))
    assert len(_ping_survey(mapper, 20)) >= 18
    before = mapper.state
    # a lone ping stamped an hour ahead is held by the gate, never processed ...
    far = T0 + 3600 * 10**9
    offsets = np.zeros((2, 2))
    assert mapper.add(PingSample(far, np.full(2, 40.0), offsets, np.full(2, 0.01), '')) == []
    # ... and rejected as a time outlier once the streams carry on; a shed ping gets the
    # time update only
    updates = _ping_survey(mapper, 5, start=20)
    assert mapper.stats().rejected['depth']['time_outlier'] == 1
    assert updates[-1].status == 'shed' and not updates[-1].accepted
    assert mapper.stats().shed == 1
    assert all(u.status == 'accepted' for u in updates[:-1])
    assert np.isfinite(mapper.state.position).all() and before is not mapper.state


def test_the_spike_test_drops_gross_range_errors_and_counts_them() -> None:
    """A beam 5 m off the median of its fan neighbours is dropped (docs/multibeam.md §10); a
    sloping fan and a single beam are left alone."""
    from wiener_mapping.stream.vehicle import spikes
    depths = 40.0 + 0.3 * np.linspace(-7.0, 7.0, 32)          # a 0.3 slope across the fan
    assert not spikes(depths, 1.0).any()
    bad = depths.copy()
    bad[[0, 10, 11, 31]] += [5.0, -4.0, 3.0, 2.5]
    assert np.flatnonzero(spikes(bad, 1.0)).tolist() == [0, 10, 11, 31]


def test_the_spike_test_does_not_take_coarsely_sampled_relief_for_spikes() -> None:
    """32 beams 1.6 m apart over relief of 3 m periods differ from their neighbours' median by
    metres everywhere: the robust scale of those differences keeps every beam, and a 10 m
    range error still stands out."""
    from wiener_mapping.stream.vehicle import spikes
    x = np.linspace(-26.0, 26.0, 32)
    depths = 40.0 + 1.5 * np.sin(2 * np.pi * x / 3.1) + 0.8 * np.cos(2 * np.pi * x / 4.7)
    assert spikes(depths, 1.0).sum() == 0
    bad = depths.copy()
    bad[7] += 10.0
    assert np.flatnonzero(spikes(bad, 1.0)).tolist() == [7]

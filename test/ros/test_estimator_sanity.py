"""Time and motion sanity of estimator_node over real DDS (docs/health.md §4).

The reproductions: one pair stamped 10⁶ s ahead, or three pairs stamped 10 s back, must not move
the estimate (the node is compared with the ROS-free pipeline fed only the good messages); a
100 m/s velocity sample is rejected; a 60 s data gap is flagged ERROR on /diagnostics; and
``use_sim_time`` cannot change while the node runs.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from helpers import synthetic_survey
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from test_estimator_node import NODE, Session, _assert_pose_ok, node_params, open_session

from wiener_mapping.stream.mapper import NS_PER_S

# a stamp outlier must not move the estimate by more than this (m); the node and the offline
# pipeline process the same good messages, so they agree to rounding
MAX_MOVE_M = 0.1


@pytest.fixture(scope='module')
def session() -> Iterator[Session]:
    survey = synthetic_survey(200, 8, velocity_frame='map', depth_frame='sonar',
                              time_jump_threshold=5.0)
    params = node_params(survey.config, diagnostics_rate_hz=20.0, path_rate_hz=1.0,
                         map_rate_hz=0.2)
    with open_session(survey, params, 'sanity_test') as s:
        s.publish_pairs(40)
        s.wait_updates()
        yield s


def _position(s: Session) -> np.ndarray:
    p = s.poses.messages[-1].pose.pose.position
    return np.array([p.x, p.y])


def _estimate_status(s: Session) -> tuple[int, str]:
    for status in s.diags.messages[-1].status:
        if status.name.endswith(': estimate'):
            return int.from_bytes(status.level, 'little') if isinstance(status.level, bytes) \
                else int(status.level), status.message
    raise AssertionError('no estimate status')


def _next_stamps(s: Session) -> tuple[int, int]:
    """Stamps of the next ping and of its first velocity tick."""
    j = s.next_pair
    ticks = np.searchsorted(s.survey.velocity_ns, s.survey.depth_ns)
    return int(s.survey.depth_ns[j]), int(s.survey.velocity_ns[ticks[j - 1] + 1])


@pytest.mark.parametrize(('offset_s', 'pairs'), [(1e6, 1), (-10.0, 3)])
def test_far_stamped_pairs_are_rejected_not_obeyed(session: Session, offset_s: float,
                                                   pairs: int) -> None:
    s = session
    base = s.diagnostics()
    t_dep, t_vel = _next_stamps(s)
    off = round(offset_s * NS_PER_S)
    for k in range(pairs):
        s.velocity(t_vel + off + k * NS_PER_S // 5, 1.0, 0.0)
        s.depth(t_dep + off + k * NS_PER_S // 5, 40.0)
    s.publish_pairs(10)
    s.wait_updates()
    d = s.wait_diag({'resets': int(base['resets']), 'updates': s.pairs_sent},
                    'the pairs after the far stamps processed, no reset')
    # a far message is voided by the next normal one of either stream (time_outlier); one that
    # the other topic overtook waits in the stamp-order merge until that topic goes silent,
    # and is counted only then: the count depends on delivery order, the estimate must not
    outliers = [int(d[f'rejected.{st}.time_outlier']) - int(base[f'rejected.{st}.time_outlier'])
                for st in ('velocity', 'depth')]
    assert all(0 <= n <= pairs for n in outliers), outliers
    move = float(np.hypot(*(_position(s) - s.offline.state.position)))
    assert move < MAX_MOVE_M, move
    np.testing.assert_allclose(np.asarray(s.thetas.messages[-1].data), s.offline.state.theta,
                               rtol=0, atol=1e-9)


def test_an_implausible_velocity_is_rejected(session: Session) -> None:
    s = session
    base = s.diagnostics()
    _, t_vel = _next_stamps(s)
    s.velocity(t_vel - NS_PER_S // 100, 1e9, 0.0)          # 10⁹ m/s, after the last pair
    s.publish_pairs(5)
    s.wait_updates()
    s.wait_diag({'rejected.velocity.too_fast': int(base['rejected.velocity.too_fast']) + 1,
                 'updates': s.pairs_sent}, 'the fast sample rejected')
    assert float(np.hypot(*(_position(s) - s.offline.state.position))) < MAX_MOVE_M


def test_use_sim_time_cannot_change_at_runtime(session: Session) -> None:
    s = session
    client = s.probe.node.create_client(SetParameters, f'{NODE}/set_parameters')
    s.probe.wait_for(client.service_is_ready, 15.0, what='set_parameters', process=s.proc)
    req = SetParameters.Request(parameters=[Parameter(
        name='use_sim_time', value=ParameterValue(type=ParameterType.PARAMETER_BOOL,
                                                  bool_value=True))])
    res = s.call(client, req).results[0]
    assert not res.successful and 'use_sim_time' in res.reason
    n = len(s.diags)
    s.probe.wait_for(lambda: len(s.diags) > n + 2, 15.0, what='diagnostics keep coming',
                     process=s.proc)


def test_a_60_s_gap_is_flagged_error(session: Session) -> None:
    s = session
    s.publish_pairs(12, offset_ns=-60 * NS_PER_S, window=20)    # forward: held until confirmed
    s.wait_updates()

    def lost() -> bool:
        level, _ = _estimate_status(s)
        return level == 2 and 'no velocity for 60' in s.diagnostics().get('reasons', '')
    s.probe.wait_for(lost, 15.0, what='ERROR with the velocity gap', process=s.proc)
    assert s.proc.poll() is None
    for msg in s.poses.snapshot():
        _assert_pose_ok(msg)

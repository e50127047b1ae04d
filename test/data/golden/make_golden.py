"""Regenerate the golden trajectories in this folder (run from the repository root).

    python test/data/golden/make_golden.py

Each ``.npz`` holds a small seeded record (displacements, step lengths, depths, variances), the
priors it was run with, and the estimator's outputs recorded to full float64 precision:

* ``point_filter.npz``: the parallel point filter (thesis Algorithm 6) — θ̂_t, Σθ_t, m_t, P_t
  after every step of two records (the thesis design at σw² = 0.01, and an irregularly sampled
  record with per-pair variances);
* ``joint_filter.npz``: the joint filter (docs/model.md §8) with 2σ innovation saturation on the
  same records;
* ``pipeline.npz``: the online mapper (pairing, integration, rejection, the default joint
  filter) fed the sample bag ``bags/lawnmower_2hz`` in log-time order — stamp, status,
  position, its covariance and θ̂ of every update, for each online filter;
* ``dual_estimator.npz``: the dual estimator (thesis Algorithm 1) iterates θ̂⁽ᵏ⁾, Σθ⁽ᵏ⁾, x̂⁽ᵏ⁾
  for k = 1..K on a short record (iterate k is the result of a run capped at k iterations).

The tests (``test/test_golden.py``) rerun the estimators on the stored records and compare to
1e-9, so any change of the arithmetic that the algorithms define shows up, however small its
effect on accuracy.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))

from wiener_mapping_sim.survey import ThesisDesign  # noqa: E402


def _records() -> dict[str, dict[str, np.ndarray]]:
    """Two small records: the thesis design, and an irregular one with per-pair variances."""
    design = ThesisDesign(n_steps=150, sigma_w2=0.01, seed=11)
    rec = design.record(0, 0)
    thesis = {'displacements': rec.displacements, 'dts': rec.dts, 'depths': rec.depths,
              'variances': rec.variances, 'theta_true': design.theta(0),
              'theta_mean': design.prior.mean, 'theta_cov': design.prior.cov,
              'x0_mean': np.asarray(design.x0_mean, float), 'x0_cov': design.step_cov,
              'process_noise': design.process_noise_density}
    rng = np.random.default_rng(20261217)
    t1 = 120
    dts = rng.uniform(0.05, 0.4, t1)
    dts[0] = 0.0
    vel = np.stack([np.cos(np.linspace(0, 6, t1)), 0.6 * np.sin(np.linspace(0, 9, t1))], axis=1)
    disp = vel * dts[:, None]
    q = np.array([[0.02, 0.004], [0.004, 0.01]])
    steps = disp + np.einsum('ij,tj->ti', np.linalg.cholesky(q),
                             rng.standard_normal((t1, 2))) * np.sqrt(dts)[:, None]
    x = np.array([1.5, -0.5]) + np.cumsum(steps, axis=0)
    theta_true = np.concatenate([[40.0], rng.uniform(0.2, 0.8, 10)])
    from wiener_mapping.models import FourierBasis
    basis = FourierBasis.preset('thesis')
    var = rng.uniform(0.005, 0.03, t1)
    y = basis.depth(theta_true, x) + np.sqrt(var) * rng.standard_normal(t1)
    irregular = {'displacements': disp, 'dts': dts, 'depths': y, 'variances': var,
                 'theta_true': theta_true,
                 'theta_mean': np.concatenate([[40.0], np.full(10, 0.5)]),
                 'theta_cov': np.diag(np.concatenate([[100.0 / 12], np.full(10, 0.36 / 12)])),
                 'x0_mean': np.array([1.5, -0.5]), 'x0_cov': np.diag([0.04, 0.02]),
                 'process_noise': q}
    return {'thesis': thesis, 'irregular': irregular}


def _run_filter(make, rec: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """θ̂, Σθ, m, P, innovation and its variance after every step of ``make(rec)``'s filter."""
    from wiener_mapping.filters import FilterPrior
    f = make(rec)
    state = f.initial(FilterPrior(rec['theta_mean'], rec['theta_cov'], rec['x0_mean'],
                                  rec['x0_cov']))
    out: dict[str, list[np.ndarray]] = {'theta': [], 'theta_cov': [], 'position': [],
                                        'position_cov': [], 'innovation': [],
                                        'innovation_var': []}
    for t in range(rec['depths'].shape[0]):
        state = f.predict(state, rec['displacements'][t], rec['dts'][t])
        state, info = f.update(state, rec['depths'][t], rec['variances'][t])
        g = f.summary(state)
        out['theta'].append(np.array(g.theta))
        out['theta_cov'].append(np.array(g.theta_cov))
        out['position'].append(np.array(g.position))
        out['position_cov'].append(np.array(g.position_cov))
        out['innovation'].append(np.float64(info.innovation))
        out['innovation_var'].append(np.float64(info.innovation_var))
    return {k: np.stack(v) for k, v in out.items()}


#: MapperConfig of the pipeline golden (config/estimator.yaml's values), per filter.
PIPELINE_CONFIG = {'velocity_frame': 'map', 'depth_frame': 'sonar',
                   'prior_lower': [35.0] + [0.2] * 10, 'prior_upper': [45.0] + [0.8] * 10}
PIPELINE_FILTERS = ('joint', 'thesis')


def bag_inputs(path: Path) -> list[tuple[str, tuple]]:
    """The velocity and depth messages of a bag as mapper arguments, in log-time order.

    Read with rosbags alone (not the package's bag layer), so the golden does not depend on it.
    """
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    out: list[tuple[str, tuple]] = []
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic in ('/auv/velocity', '/auv/sonar/depth')]
        for conn, _, raw in reader.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            h = msg.header
            stamp = int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)
            if conn.topic == '/auv/velocity':
                out.append(('velocity', (stamp, float(msg.twist.linear.x),
                                         float(msg.twist.linear.y), h.frame_id)))
            else:
                out.append(('depth', (stamp, float(msg.range), float(msg.variance),
                                      float(msg.min_range), float(msg.max_range), h.frame_id)))
    return out


def run_pipeline(mapper, inputs: list[tuple[str, tuple]]) -> dict[str, np.ndarray]:
    """Feed ``inputs`` to ``mapper``; every update's stamp, status, position, cov and θ̂."""
    rows: dict[str, list] = {'stamp_ns': [], 'status': [], 'position': [], 'position_cov': [],
                             'theta': []}
    for kind, fields in inputs:
        updates = mapper.add_velocity(*fields) if kind == 'velocity' else mapper.add_depth(*fields)
        for u in updates:
            rows['stamp_ns'].append(u.stamp_ns)
            rows['status'].append(u.status)
            rows['position'].append(np.array(u.position))
            rows['position_cov'].append(np.array(u.position_cov))
            rows['theta'].append(np.array(u.theta))
    return {'stamp_ns': np.array(rows['stamp_ns'], dtype=np.int64),
            'status': np.array(rows['status']),
            **{k: np.stack(rows[k]) for k in ('position', 'position_cov', 'theta')}}


def main() -> None:
    from wiener_mapping.batch.dual_estimator import dual_estimate
    from wiener_mapping.filters import make_filter
    from wiener_mapping.models import FourierBasis
    from wiener_mapping.record import Record

    basis = FourierBasis.preset('thesis')
    records = _records()

    def args(rec: dict[str, np.ndarray]) -> tuple:
        return (basis, rec['process_noise'], float(np.median(rec['variances'])))

    for name, make in (('point_filter', lambda r: make_filter('thesis', *args(r))),
                       ('joint_filter', lambda r: make_filter('joint', *args(r), gate=4.0,
                                                              saturation=2.0))):
        data: dict[str, np.ndarray] = {}
        for rname, rec in records.items():
            data.update({f'{rname}/{k}': v for k, v in rec.items()})
            data.update({f'{rname}/out/{k}': v for k, v in _run_filter(make, rec).items()})
        np.savez_compressed(HERE / f'{name}.npz', **data)

    # dual estimator: the first 40 steps of the irregular record
    rec = {k: (v[:40] if v.ndim and v.shape[0] == 120 else v)
           for k, v in records['irregular'].items()}
    record = Record.create(rec['displacements'], rec['dts'], rec['depths'], rec['variances'])
    iterates: dict[str, list[np.ndarray]] = {'theta': [], 'theta_cov': [], 'states': []}
    k = 0
    while True:
        k += 1
        res = dual_estimate(basis, record, rec['x0_mean'], rec['x0_cov'], rec['theta_mean'],
                            rec['theta_cov'], rec['process_noise'], epsilon=1e-6,
                            max_iterations=k)
        iterates['theta'].append(res.theta)
        iterates['theta_cov'].append(res.theta_cov)
        iterates['states'].append(res.states)
        if res.converged or k >= 30:
            break
    data = {f'record/{k}': v for k, v in rec.items()}
    data.update({f'iterates/{k}': np.stack(v) for k, v in iterates.items()})
    np.savez_compressed(HERE / 'dual_estimator.npz', **data)
    from wiener_mapping.stream.mapper import MapperConfig, OnlineMapper
    inputs = bag_inputs(HERE.parents[2] / 'bags' / 'lawnmower_2hz')
    data = {}
    for name in PIPELINE_FILTERS:
        out = run_pipeline(OnlineMapper(MapperConfig(filter=name, **PIPELINE_CONFIG)), inputs)
        data.update({f'{name}/{k}': v for k, v in out.items()})
    np.savez_compressed(HERE / 'pipeline.npz', **data)
    print(f'wrote {HERE}: dual estimator converged after {k} iterations')


if __name__ == '__main__':
    main()

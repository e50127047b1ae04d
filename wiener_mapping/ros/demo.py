"""``wiener-mapping demo``: the simulator and the estimator as processes, end to end.

There is no ``ros2 launch`` here, so this module does what ``launch/mapping.launch.py`` does for a
full ROS install and then evaluates the run:

1. starts ``estimator_node`` (``config/estimator.yaml``) and, once it is up, ``sim_node``
   (``config/sim.yaml``) with a duration and a speed factor (the estimator must see the first
   ping: its initial-position prior applies to the first pair), optionally ``bag_record``;
2. listens to the ground truth and the estimates with its own node until the simulator ends;
3. calls ``/estimator_node/refine`` and collects the refined θ and path;
4. prints θ error and position RMSE for the filter and for the refinement, stops every process
   (SIGINT, then SIGTERM, then SIGKILL) and returns 0 on success.

Position errors are also given modulo the seabed's period lattice (docs/model.md §7).

``--seabed real`` flies a rescaled elevation model instead (``sim_node`` ``seabed: real``,
docs/real_seabed.md §1) with the lawnmower of ``config/real_seabed.yaml``'s box
(:data:`REAL_SURVEY`) and maps it with that file's local model, which step 3 refines as well
(docs/refinement.md §10); the map RMSE is not measured (no true coefficients to compare).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.metrics import CHI2_2_3SIGMA, theta_error, track_errors
from wiener_mapping.stream.mapper import FILTERS

SIM_MODULE = 'wiener_mapping_sim.sim_node'
ESTIMATOR_MODULE = 'wiener_mapping.ros.estimator_node'
RECORD_MODULE = 'wiener_mapping.ros.bag_record'

#: Longest wait for the estimator's services (s): its imports alone took over 30 s on a
#: 2-core machine at load 11.
STARTUP_S = 120.0
#: After the simulator stopped, estimates are drained until none came for this long (s) ...
DRAIN_QUIET_S = 2.0
#: ... or for at most this long (s).
DRAIN_MAX_S = 60.0


#: sim_node settings of ``--seabed real``: the 60 m x 60 m box of config/real_seabed.yaml,
#: lines 4 m apart (docs/real_seabed.md §6), with the benchmark's relief.
REAL_SURVEY: dict[str, object] = {
    'seabed': 'real', 'terrain_source': 'jacksboro', 'terrain_relief_std': 1.5,
    'terrain_mean_depth': 40.0, 'terrain_box': [0.0, 60.0, 0.0, 60.0],
    'lawnmower_leg_length': 60.0, 'lawnmower_leg_spacing': 4.0, 'lawnmower_n_legs': 16,
}


def _ros_value(value: object) -> str:
    """``value`` as the right-hand side of ``-p name:=value`` (floats keep their point)."""
    if isinstance(value, list):
        return '[' + ', '.join(_ros_value(v) for v in value) + ']'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def config_file(name: str) -> Path:
    """Locate ``config/<name>``: the source tree (editable install) or ``share/wiener_mapping``."""
    here = Path(__file__).resolve().parents[2] / 'config' / name
    candidates = [here, Path(sys.prefix) / 'share' / 'wiener_mapping' / 'config' / name]
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / 'share' / 'wiener_mapping' / 'config' / name)
    for path in candidates:
        if path.is_file():
            return path
    msg = f'config file {name} not found (looked in {", ".join(str(c.parent) for c in candidates)})'
    raise FileNotFoundError(msg)


class _Process:
    """A child node process with gentle stopping; output goes to a log file, never a pipe."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict[str, str]) -> None:
        self.name = name
        self.log_path = log_dir / f'{name}.log'
        self._log = self.log_path.open('wb')
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, env=env)

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 30.0) -> int:
        """Stop the node (SIGINT, then SIGTERM, then SIGKILL, ``timeout`` seconds apart) and
        return its exit code. A node finishing its queued messages on a loaded machine can take
        more than a few seconds after SIGINT; a SIGTERM then loses its clean shutdown."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                continue
        self._log.close()
        return int(self.proc.wait())

    def tail(self, lines: int = 15) -> str:
        try:
            return '\n'.join(self.log_path.read_text(errors='replace').splitlines()[-lines:])
        except OSError:
            return ''


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


@dataclass
class _Observed:
    truth_stamps: list[int] = field(default_factory=list)
    truth_xy: list[tuple[float, float]] = field(default_factory=list)
    est_stamps: list[int] = field(default_factory=list)
    est_xy: list[tuple[float, float]] = field(default_factory=list)
    est_cov: list[tuple[float, float, float]] = field(default_factory=list)
    theta_true: np.ndarray | None = None
    frequencies: np.ndarray | None = None
    theta_est: np.ndarray | None = None
    refined_theta: np.ndarray | None = None
    refined_path: list[tuple[int, float, float]] = field(default_factory=list)


def _position_errors(obs: _Observed, stamps: np.ndarray, xy: np.ndarray,
                     basis: FourierBasis | None, cov: np.ndarray | None = None
                     ) -> dict[str, float]:
    """RMSE and final error of estimates against the ground-truth track (metres), plain and
    modulo the lattice, and the share of poses within 3σ when covariances are given."""
    if len(obs.truth_stamps) < 2 or stamps.size == 0:
        return {}
    e = track_errors(stamps, xy, np.asarray(obs.truth_stamps, dtype=np.int64),
                     np.asarray(obs.truth_xy), model=basis, covariances=cov)
    if not e.inside.any():
        return {}
    out = {'rmse': e.rmse(), 'final': e.final(), 'n': int(e.inside.sum())}
    if basis is not None:
        out['rmse_lattice'] = e.rmse(wrapped=True)
        out['final_lattice'] = e.final(wrapped=True)
    if e.nees is not None:
        out['within_3sigma'] = float(np.mean(e.nees <= CHI2_2_3SIGMA))
    return out


def run_demo(args: argparse.Namespace) -> int:  # noqa: C901, PLR0915
    """Run the demo described in the module docstring; returns the exit code."""
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if args.domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(args.domain_id)
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID') if k in env})
    import rclpy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Path as PathMsg
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    log_dir = Path(args.log_dir) if args.log_dir else Path(tempfile.mkdtemp(prefix='wiener-mapping-demo-'))
    log_dir.mkdir(parents=True, exist_ok=True)
    sim_cfg = Path(args.sim_params) if args.sim_params else config_file('sim.yaml')
    real = args.seabed == 'real'
    est_cfg = Path(args.estimator_params) if args.estimator_params else config_file(
        'real_seabed.yaml' if real else 'estimator.yaml')
    py = sys.executable
    procs: list[_Process] = []
    obs = _Observed()

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('wiener_mapping_demo', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    # deep queues: at a high speed factor the streams outrun a Python spin loop in bursts
    reliable = QoSProfile(depth=100_000, reliability=ReliabilityPolicy.RELIABLE)
    latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

    def on_truth(msg: PoseStamped) -> None:
        obs.truth_stamps.append(_stamp(msg))
        obs.truth_xy.append((msg.pose.position.x, msg.pose.position.y))

    def on_pose(msg: PoseWithCovarianceStamped) -> None:
        c = msg.pose.covariance
        obs.est_stamps.append(_stamp(msg))
        obs.est_xy.append((msg.pose.pose.position.x, msg.pose.pose.position.y))
        obs.est_cov.append((c[0], c[1], c[7]))

    def setter(name: str, reshape: bool = False) -> Any:
        def cb(msg: Float64MultiArray) -> None:
            arr = np.asarray(msg.data, dtype=float)
            if reshape and msg.layout.dim:
                arr = arr.reshape([d.size for d in msg.layout.dim])
            setattr(obs, name, arr)
        return cb

    def on_refined_path(msg: PathMsg) -> None:
        obs.refined_path = [(_stamp(p), p.pose.position.x, p.pose.position.y) for p in msg.poses]

    node.create_subscription(PoseStamped, '/auv/ground_truth/pose', on_truth, reliable)
    node.create_subscription(Float64MultiArray, '/auv/ground_truth/theta', setter('theta_true'), latched)
    node.create_subscription(Float64MultiArray, '/auv/ground_truth/frequencies',
                             setter('frequencies', reshape=True), latched)
    node.create_subscription(PoseWithCovarianceStamped, '/estimator_node/pose', on_pose, reliable)
    node.create_subscription(Float64MultiArray, '/estimator_node/theta', setter('theta_est'), latest)
    node.create_subscription(Float64MultiArray, '/estimator_node/refined/theta', setter('refined_theta'), latched)
    node.create_subscription(PathMsg, '/estimator_node/refined/path', on_refined_path, latched)
    client = node.create_client(Trigger, '/estimator_node/refine')

    def spin_until(pred: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline:
                msg = f'timed out after {timeout:.0f} s waiting for {what}'
                raise TimeoutError(msg)
            for p in procs:
                if not p.running() and p.name != 'sim_node':
                    msg = f'{p.name} exited early (code {p.proc.returncode}):\n{p.tail()}'
                    raise RuntimeError(msg)
            executor.spin_once(timeout_sec=0.05)

    stop_requested = False

    def on_signal(signum: int, frame: Any) -> None:  # noqa: ARG001
        nonlocal stop_requested
        stop_requested = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    result: dict[str, Any] = {}
    code = 0
    try:
        print(f'demo: logs in {log_dir}')
        est_argv = [py, '-m', ESTIMATOR_MODULE, '--ros-args', '--params-file', str(est_cfg)]
        if args.filter:
            est_argv += ['-p', f'filter:={args.filter}']
        procs.append(_Process('estimator_node', est_argv, log_dir, env))
        spin_until(lambda: client.service_is_ready(), STARTUP_S, 'the estimator node')
        if args.record:
            rec_argv = [py, '-m', RECORD_MODULE, '--output', str(args.record), '--all']
            procs.append(_Process('bag_record', rec_argv, log_dir, env))
            time.sleep(1.0)  # let the recorder discover the estimator topics before data flows
        sim_argv = [py, '-m', SIM_MODULE, '--ros-args', '--params-file', str(sim_cfg),
                    '-p', f'duration_sec:={float(args.duration)}',
                    '-p', f'speed_factor:={float(args.speed)}',
                    '-p', f'trajectory:={args.trajectory}',
                    '-p', f'sonar_rate_hz:={float(args.sonar_rate)}', '-p', f'seed:={int(args.seed)}',
                    # start only once the estimator (and the recorder) listen: the estimator's
                    # initial-position prior applies to the first ping it receives
                    '-p', f'wait_for_subscribers:={2 if args.record else 1}',
                    '-p', f'wait_for_ground_truth_subscribers:={2 if args.record else 1}']
        if real:
            for name, value in REAL_SURVEY.items():
                sim_argv += ['-p', f'{name}:={_ros_value(value)}']
        sim = _Process('sim_node', sim_argv, log_dir, env)
        procs.append(sim)
        t0 = time.monotonic()
        print(f'demo: simulating {args.duration:.0f} s of {args.trajectory} survey at {args.speed:g}x '
              f'(sonar {args.sonar_rate:g} Hz)')
        spin_until(lambda: not sim.running() or stop_requested,
                   args.duration / args.speed + 60.0, 'the simulator to finish')
        if sim.proc.returncode not in (0, None):
            msg = f'sim_node failed (code {sim.proc.returncode}):\n{sim.tail()}'
            raise RuntimeError(msg)
        n_before = len(obs.est_stamps)
        spin_until(lambda: True, 0.0, '')
        # drain the last estimates: on a loaded machine the estimator's worker can run behind
        # the simulator by seconds, so wait until no new estimate came for DRAIN_QUIET_S
        quiet_since, seen = time.monotonic(), len(obs.est_stamps)
        deadline = quiet_since + DRAIN_MAX_S
        while time.monotonic() < deadline and time.monotonic() - quiet_since < DRAIN_QUIET_S:
            executor.spin_once(timeout_sec=0.05)
            if len(obs.est_stamps) != seen:
                quiet_since, seen = time.monotonic(), len(obs.est_stamps)
        print(f'demo: simulation done in {time.monotonic() - t0:.1f} s wall, '
              f'{len(obs.est_stamps)} pose estimates ({n_before} when the sim stopped)')
        future = client.call_async(Trigger.Request())
        spin_until(future.done, 300.0, 'the refinement')
        resp = future.result()
        spin_until(lambda: obs.refined_theta is not None or not resp.success, 10.0,
                   'the refined theta')
        spin_until(lambda: bool(obs.refined_path) or not resp.success, 10.0, 'the refined path')
        result['refine'] = {'success': bool(resp.success), 'message': resp.message}

        basis = FourierBasis(obs.frequencies) if obs.frequencies is not None else None
        est_stamps = np.asarray(obs.est_stamps, dtype=np.int64)
        est_xy = np.asarray(obs.est_xy, dtype=float).reshape(-1, 2)
        cov = None
        if obs.est_cov:
            c = np.asarray(obs.est_cov)          # (xx, xy, yy) per pose
            cov = np.stack([c[:, [0, 1]], c[:, [1, 2]]], axis=1)
        filt = _position_errors(obs, est_stamps, est_xy, basis, cov)
        result['filter'] = filt
        if obs.theta_true is not None and obs.theta_est is not None:
            result['filter']['theta_error'] = float(theta_error(obs.theta_true, obs.theta_est))
        if obs.refined_path:
            rp = np.asarray(obs.refined_path)
            ref = _position_errors(obs, rp[:, 0].astype(np.int64), rp[:, 1:], basis)
            result['refined'] = ref
            # the filter over the same window, for a like-for-like comparison
            first = int(rp[0, 0])
            sel = est_stamps >= first
            same = _position_errors(obs, est_stamps[sel], est_xy[sel], basis)
            result['filter_on_refine_window'] = same
        if obs.theta_true is not None and obs.refined_theta is not None:
            result.setdefault('refined', {})['theta_error'] = float(
                theta_error(obs.theta_true, obs.refined_theta))
        result['seabed'] = args.seabed
        _print_result(result)
        if not result['refine']['success']:
            code = 1
        elif not result['filter']:
            print('wiener-mapping demo: error: no pose estimate matched the ground truth',
                  file=sys.stderr)
            code = 1
    except (TimeoutError, RuntimeError, FileNotFoundError) as exc:
        print(f'wiener-mapping demo: error: {exc}', file=sys.stderr)
        code = 1
    finally:
        for p in reversed(procs):
            rc = p.stop()
            result.setdefault('exit_codes', {})[p.name] = rc
        for s, h in old.items():
            signal.signal(s, h)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=2))
    return code


def _fmt(d: dict[str, Any], key: str, unit: str = '') -> str:
    v = d.get(key)
    return 'n/a' if v is None or (isinstance(v, float) and math.isnan(v)) else f'{v:.3g}{unit}'


def _print_result(res: dict[str, Any]) -> None:
    f, r = res.get('filter', {}), res.get('refined', {})
    w = res.get('filter_on_refine_window', {})
    print(f"refine     : {res['refine']['message']}")
    print(f"filter     : |theta - theta_hat|^2 = {_fmt(f, 'theta_error')}, position RMSE = "
          f"{_fmt(f, 'rmse', ' m')} (modulo the seabed lattice {_fmt(f, 'rmse_lattice', ' m')}), "
          f"final error {_fmt(f, 'final', ' m')}, within 3 sigma {_fmt(f, 'within_3sigma')}")
    print(f"refinement : |theta - theta_hat|^2 = {_fmt(r, 'theta_error')}, position RMSE over its window = "
          f"{_fmt(r, 'rmse', ' m')} (filter on the same window {_fmt(w, 'rmse', ' m')})")


def add_parser(sub: Any) -> None:
    """Register the ``demo`` subcommand on an argparse subparsers object."""
    p = sub.add_parser('demo', help='run sim_node and estimator_node end to end, refine, report errors')
    p.add_argument('--duration', type=float, default=120.0, help='simulated seconds (default 120)')
    p.add_argument('--speed', type=float, default=10.0, help='simulation speed factor (default 10)')
    p.add_argument('--trajectory', default='lawnmower', choices=['lawnmower', 'multisine', 'random_walk'])
    p.add_argument('--seabed', default='fourier', choices=['fourier', 'real'],
                   help="fourier: config/sim.yaml's periodic seabed and config/estimator.yaml; real: a "
                        "rescaled elevation model mapped with config/real_seabed.yaml (module "
                        "docstring; default fourier)")
    p.add_argument('--sonar-rate', type=float, default=10.0, help='sonar rate in Hz (default 10)')
    p.add_argument('--seed', type=int, default=0, help='simulator seed (default 0)')
    p.add_argument('--filter', choices=FILTERS,
                   help='online filter of the estimator (default: as in its parameters file)')
    p.add_argument('--sim-params', help='sim_node parameters file (default config/sim.yaml)')
    p.add_argument('--estimator-params', help='estimator_node parameters file (default config/estimator.yaml)')
    p.add_argument('--record', help='also record every topic into this new bag folder')
    p.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID for all processes (default: inherited)')
    p.add_argument('--log-dir', help='folder for the node logs (default: a new temporary folder)')
    p.add_argument('--json', help='write the results as JSON to this file')
    p.set_defaults(func=run_demo)

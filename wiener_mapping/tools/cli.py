"""Command-line entry point ``wiener-mapping``.

Subcommands:

* ``demo``: start ``sim_node`` and ``estimator_node`` as processes, survey, call ``~/refine``,
  print θ error and position RMSE for the filter and the refinement (needs rclpy).
* ``survey``: run the estimation core end to end on a simulated thesis-preset survey (no ROS):
  the parallel point filter online over the whole record and the batch dual estimator on its
  first samples; prints θ error, position error and timing.
* ``map``: map a bag offline with the estimator node's pipeline (no DDS) and write its products
  (estimates bag, summary.json, map.nc, report.png); see :mod:`wiener_mapping.tools.offline`.
* ``bag-recover``: rewrite the complete messages of an unfinished or cut-short bag (a killed
  recorder's) into a valid bag; see :func:`wiener_mapping.io.bags.recover_bag`.
"""

from __future__ import annotations

import os

# One BLAS thread unless the user sets another count (before numpy loads OpenBLAS): the dual
# estimator's matrices are a few hundred wide, where threads cost more than they give
# (docs/benchmarks.md).
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse
import contextlib
import sys
from collections.abc import Iterator, Sequence

import numpy as np

from wiener_mapping.errors import WienerMappingError


def _survey(args: argparse.Namespace) -> int:
    from wiener_mapping.batch.dual_estimator import dual_estimate
    from wiener_mapping.filters import FilterPrior, make_filter, run
    from wiener_mapping.metrics import position_rmse, theta_error
    from wiener_mapping.record import Record
    from wiener_mapping_sim.survey import ThesisDesign

    design = ThesisDesign(n_steps=args.steps, sigma_w2=args.sigma_w2, seed=args.seed)
    basis, prior = design.basis, design.prior
    x = design.trajectory(0)
    theta = design.theta(0)
    rec = design.record(0, 0, trajectory=x)
    print(f'survey: thesis preset ({basis.size} terms), T = {args.steps} steps of {design.dt} s, '
          f'sigma_w^2 = {args.sigma_w2}, sigma_v^2 = {design.sigma_v2}, seed {args.seed}')

    f = make_filter('thesis', basis, design.process_noise_density, design.sigma_v2)
    state = f.initial(FilterPrior(prior.mean, prior.cov, design.x0_mean, design.step_cov))
    out = run(f, state, rec.displacements, rec.dts, rec.depths, record_steps=range(len(rec)))
    pf_s = out.seconds
    dr = rec.dead_reckoning(np.array(design.x0_mean))
    print(f'point filter : |theta - theta_hat|^2 = {theta_error(theta, out.summary.theta):.3g}, '
          f'position RMSE = {position_rmse(x, out.position):.3f} m (dead reckoning {position_rmse(x, dr):.3f} m), '
          f'{pf_s:.2f} s ({pf_s / len(rec) * 1e6:.1f} us/step)')

    n = min(args.batch_steps + 1, len(rec))
    sub = Record.create(rec.displacements[:n], rec.dts[:n], rec.depths[:n], rec.variances[:n])
    res = dual_estimate(basis, sub, design.x0_mean, design.step_cov, prior.mean, prior.cov,
                        design.process_noise_density)
    print(f'dual (first {n - 1} steps): |theta - theta_hat|^2 = {theta_error(theta, res.theta):.3g}, '
          f'position RMSE = {position_rmse(x[:n], res.states):.3f} m, {res.iterations} iterations, '
          f'converged={res.converged}, {res.seconds:.2f} s')
    return 0


@contextlib.contextmanager
def _interrupt_on_sigterm() -> Iterator[None]:
    """While inside, SIGTERM raises KeyboardInterrupt like SIGINT, so ``map`` removes its
    partial output; the previous handler is restored on exit (only in the main thread)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_interrupt(signum: int, frame: object) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _map(args: argparse.Namespace) -> int:
    from wiener_mapping.tools.offline import run_map, summary_text

    try:
        with _interrupt_on_sigterm():
            summary, ignored = run_map(args.bag, args.out, params_file=args.params,
                                       velocity_topic=args.velocity_topic,
                                       depth_topic=args.depth_topic, refine=args.refine,
                                       overwrite=args.overwrite,
                                       progress=not args.no_progress,
                                       skip_corrupt=args.skip_corrupt)
    except KeyboardInterrupt:
        print('wiener-mapping: interrupted; nothing was written', file=sys.stderr)
        return 130
    if ignored:
        print(f'wiener-mapping: note: ignored parameters not used by the estimator: '
              f'{", ".join(ignored)}', file=sys.stderr)
    print(summary_text(summary, args.out))
    return 0


def _fit_prior(args: argparse.Namespace) -> int:
    from wiener_mapping.tools.fit_prior import fit_bag, yaml_lines

    fit, depths = fit_bag(args.bag, args.params, length_range=tuple(args.length_range),
                          max_samples=args.max_samples)
    print(yaml_lines(fit, depths), end='')
    return 0


def _map_folder(args: argparse.Namespace) -> int:
    from wiener_mapping.tools.offline import map_folder

    failed = 0
    for bag, out, summary, error in map_folder(args.folder, args.out, params_file=args.params,
                                          refine=args.refine, overwrite=args.overwrite,
                                          workers=args.workers, scheduler=args.scheduler):
        if error is not None:
            failed += 1
            print(f'{bag}: error: {error}', file=sys.stderr)
        else:
            assert summary is not None
            print(f'{bag}: {summary["samples"]} updates -> {out}')
    return 1 if failed else 0


def _bag_recover(args: argparse.Namespace) -> int:
    from wiener_mapping.io.bags import NS_PER_S, open_bag, recover_bag

    report = recover_bag(args.bag, args.out, overwrite=args.overwrite)
    with open_bag(args.out) as bag:
        span = bag.duration_ns / NS_PER_S
    per_topic = ', '.join(f'{t} {n}' for t, n in sorted(report.topics.items()))
    print(f'{args.out}: {report.messages} messages ({per_topic}), {span:.3f} s of log time, '
          f'from {report.bytes_read} of {report.bytes_total} bytes of {args.bag}')
    if report.stopped:
        print(f'wiener-mapping: note: {report.stopped}; what followed is lost', file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``wiener-mapping``."""
    parser = argparse.ArgumentParser(prog='wiener-mapping', description=__doc__.split('\n\n')[0])
    sub = parser.add_subparsers(dest='command', required=True)
    p = sub.add_parser('survey', help='run the estimation core on a simulated thesis-preset survey')
    p.add_argument('--steps', type=int, default=20_000, help='survey length T in 0.1 s steps (default 20000)')
    p.add_argument('--sigma-w2', type=float, default=0.001, help='process-noise variance per step (default 0.001)')
    p.add_argument('--batch-steps', type=int, default=300, help='steps given to the dual estimator (default 300)')
    p.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    p.set_defaults(func=_survey)
    p = sub.add_parser('map', help='map a bag offline with the estimator pipeline (no DDS)',
                       description='Run the estimator node\'s pipeline on a bag and write '
                       'estimates/ (the node\'s output topics), summary.json, map.nc and '
                       'report.png into DIR. The inputs are the node\'s: --params chooses '
                       'them as for estimator_node (motion_input, sonar_input, '
                       'vehicle_depth_input and their topics; docs/vehicle.md).')
    p.add_argument('bag', metavar='BAG',
                   help='rosbag2 folder (metadata.yaml + .mcap) or .mcap file')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory (must not '
                   'exist or be empty, unless --overwrite)')
    p.add_argument('--params', '--params-file', dest='params', metavar='FILE', default=None,
                   help='estimator parameters YAML, '
                   'as for estimator_node --params-file (e.g. config/estimator.yaml)')
    p.add_argument('--velocity-topic', metavar='TOPIC', help='velocity (DVL) topic (default: '
                   'from --params, else /auv/velocity)')
    p.add_argument('--depth-topic', metavar='TOPIC', help='Range (altimeter) topic (default: '
                   'from --params, else /auv/sonar/depth)')
    p.add_argument('--refine', action='store_true', help='also refine the map and the path '
                   '(refine_method over the refine window: the survey since the last reset)')
    p.add_argument('--overwrite', action='store_true', help='replace DIR if it holds earlier '
                   'output of this command')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--skip-corrupt', action='store_true', help='skip velocity and depth '
                   'messages that cannot be decoded (counted in summary.json '
                   '"corrupt_skipped") instead of stopping at the first one')
    p.set_defaults(func=_map)
    p = sub.add_parser('fit-prior', help="estimate the seabed prior (length scale, relief "
                       "std, mean depth) from a bag's depths",
                       description='Maximum marginal likelihood of the depths at their '
                       'dead-reckoned positions under the reduced-rank GP (docs/real_seabed.md '
                       '§8); prints the lines to paste into config/real_seabed.yaml.')
    p.add_argument('bag', metavar='BAG', help='rosbag2 folder (metadata.yaml + .mcap) or '
                   '.mcap file')
    p.add_argument('--params', '--params-file', dest='params', metavar='FILE', default=None,
                   help='estimator parameters YAML: topics, initial_position, seabed_kernel, '
                   'map_bounds')
    p.add_argument('--length-range', type=float, nargs=2, default=(2.0, 40.0),
                   metavar=('MIN', 'MAX'), help='length scales searched, m (default 2 40)')
    p.add_argument('--max-samples', type=int, default=3000,
                   help='depths used at most, evenly along the track (default 3000)')
    p.set_defaults(func=_fit_prior)
    p = sub.add_parser('map-folder', help='map every bag of a folder (in parallel)',
                       description='Run `map` on every bag directly inside FOLDER (rosbag2 '
                       'folders and .mcap files), writing OUT/<bag name>/; local worker '
                       'processes by default, a dask.distributed cluster with --scheduler.')
    p.add_argument('folder', metavar='FOLDER', help='folder holding the bags')
    p.add_argument('--out', required=True, metavar='DIR', help='parent of the output folders')
    p.add_argument('--params', '--params-file', dest='params', metavar='FILE', default=None,
                   help='estimator parameters YAML for every bag')
    p.add_argument('--refine', action='store_true', help='also run the batch refinement')
    p.add_argument('--overwrite', action='store_true', help='replace earlier output of map')
    p.add_argument('--workers', type=int, default=None,
                   help='local worker processes (default: the number of CPUs)')
    p.add_argument('--scheduler', default=None, metavar='ADDRESS',
                   help='dask.distributed scheduler (tcp://host:8786) to run the bags on')
    p.set_defaults(func=_map_folder)
    p = sub.add_parser('bag-recover', help='rewrite the complete messages of an unfinished '
                       'bag into a valid one',
                       description='Read the .mcap file(s) of BAG front to back (no footer, '
                       'index or metadata.yaml needed) and write every complete message into a '
                       'new, finalized bag OUT, e.g. after bag_record was killed (SIGKILL, '
                       'power loss). Reading stops at the first incomplete or damaged record.')
    p.add_argument('bag', metavar='BAG', help='bag folder or .mcap file to recover')
    p.add_argument('out', metavar='OUT', help='bag folder to create (must not exist)')
    p.add_argument('--overwrite', action='store_true', help='replace an existing bag at OUT')
    p.set_defaults(func=_bag_recover)
    from wiener_mapping.ros.demo import add_parser as add_demo_parser
    add_demo_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except WienerMappingError as exc:
        print(f'wiener-mapping: error: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())

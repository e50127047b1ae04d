#!/usr/bin/env python3
"""Single beam against multibeam on the same survey: map RMSE, position RMSE, cost per ping.

Each run simulates one vehicle survey (:class:`~wiener_mapping_sim.trajectories.VehicleSimulator`:
a lawnmower with process noise, terrain following at 15 m altitude, a pressure sensor, an AHRS
with heading noise, and a multibeam of B beams over a 120° swath) and maps it through the code
``estimator_node`` runs — :class:`~wiener_mapping.stream.vehicle.VehicleInputs` feeding
:class:`~wiener_mapping.stream.mapper.OnlineMapper` with the default joint filter — once per
sonar: the single-beam altimeter (altitude + pressure depth) and the multibeam with 32 and 128
beams (returns + pressure depth + attitude). All sonars see the same truth, velocity, heading
and pressure realisations (independent random streams).

Measured per run:

* **map RMSE**: RMS of ``h_θ̂(x) − h(x)`` on a 0.5 m grid over the surveyed rectangle (the
  true track's bounding box), m;
* **position RMSE**: RMS of the position error over all updates, m (plain; the start is known,
  so a lattice slip counts as an error);
* **cost per ping**: the mapper's filter time per update (predict + ping update, from
  ``MapperStats.filter_seconds``), and the best-of-N time of one 128-beam ``update_points``
  measured separately (``--timing``).

The terrain comes from :func:`terrain`, a switch: ``survey`` is the thesis-frequency seabed of the
simulator (the model's own frequencies); ``detail`` adds relief the model cannot represent
(short-wavelength terms at 1.7 m and 2.9 m periods, 0.3 m amplitude), so the map cannot fit
it exactly. The real-terrain seabeds (DEMs) are measured by ``bench/real_seabed.py beams``
(docs/multibeam.md §9).

Usage::

    python bench/multibeam.py --seeds 3                    # survey and detail, all sonars
    python bench/multibeam.py --terrain detail --seeds 5 --json out.json
    python bench/multibeam.py --timing                     # 128-beam update cost only
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from wiener_mapping.filters import FilterPrior, make_filter
from wiener_mapping.filters.points import PingErrors
from wiener_mapping.metrics import track_errors
from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper
from wiener_mapping.stream.samples import DepthSample
from wiener_mapping.stream.vehicle import VehicleConfig, VehicleInputs, yaw_quaternion
from wiener_mapping_sim.trajectories import (LawnmowerVelocity, Seabed, SurveySimulator,
                                             VehicleSimulator, make_seabed)

T0_NS = 1_700_000_000 * NS_PER_S
SONARS = ('single', 'mb32', 'mb128')


@dataclass(frozen=True)
class Terrain:
    """A true seabed (``depth(x)`` in m for points ``(..., 2)``), the map model's seabed (its
    basis and prior box) and a name."""

    name: str
    depth: Any
    model: Seabed


class _Detailed:
    """The survey seabed plus relief outside the model's frequencies."""

    def __init__(self, base: Seabed, seed: int) -> None:
        rng = np.random.default_rng([seed, 77])
        self.base = base
        k = np.array([[2 * math.pi / 1.7, 0.0], [0.0, 2 * math.pi / 2.9],
                      [2 * math.pi / 2.3, 2 * math.pi / 4.1]])
        self.freq = k
        self.phase = rng.uniform(0, 2 * math.pi, k.shape[0])
        self.amp = 0.3

    def depth(self, x: object) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        extra = self.amp * np.cos(x @ self.freq.T + self.phase).sum(axis=-1)
        return self.base.depth(x) + extra


def terrain(name: str, seed: int) -> Terrain:
    """The seabed of a run (module docstring): ``survey`` or ``detail``."""
    base = make_seabed('survey', seed=seed)
    if name == 'survey':
        return Terrain(name, base.depth, base)
    if name == 'detail':
        return Terrain(name, _Detailed(base, seed).depth, base)
    msg = f'terrain: unknown {name!r} (survey, detail)'
    raise SystemExit(msg)


class _Truth:
    """Adapter giving a SurveySimulator the terrain's depth function as its seabed."""

    def __init__(self, t: Terrain) -> None:
        self._t = t
        self.basis = t.model.basis
        self.theta = t.model.theta

    def depth(self, x: object) -> np.ndarray:
        return self._t.depth(x)


#: Survey geometries: legs 2.3 m apart over 40 m × 21 m (a single-beam design: the legs sample
#: every seabed period), or 11.3 m apart over 80 m × 57 m (a multibeam design: the 120° swath at
#: 15 m altitude, about 50 m wide, overlaps the neighbouring legs by two thirds).
SURVEYS = {'dense': {'leg_length': 40.0, 'leg_spacing': 2.3, 'n_legs': 10},
           'swath': {'leg_length': 80.0, 'leg_spacing': 11.3, 'n_legs': 6}}


def simulate(t: Terrain, seed: int, duration: float, beams: int,
             geometry: str = 'swath') -> list[Any]:
    """The vehicle ticks of one survey (``beams`` = 0: no multibeam)."""
    velocity = LawnmowerVelocity(speed=1.5, **SURVEYS[geometry])
    survey = SurveySimulator(velocity, _Truth(t), dt=0.1, process_noise_density=0.002,  # type: ignore[arg-type]
                             sonar_rate_hz=5.0, sonar_variance=0.01, seed=seed)
    vehicle = VehicleSimulator(survey, beams=beams)
    return [vehicle.tick() for _ in range(int(round(duration / 0.1)))]


def run(t: Terrain, seed: int, sonar: str, duration: float,
        geometry: str = 'swath') -> dict[str, Any]:
    """Map one survey with one sonar; returns the metrics of the module docstring."""
    beams = {'single': 0, 'mb32': 32, 'mb128': 128}[sonar]
    ticks = simulate(t, seed, duration, beams, geometry)
    prior = t.model.prior
    assert prior is not None
    cfg = MapperConfig(prior_lower=tuple(prior.lower), prior_upper=tuple(prior.upper),
                       initial_position=(0.0, 0.0), initial_covariance=(0.01,),
                       process_noise=(0.002,), measurement_variance=0.01, sync_slop=0.06,
                       depth_min_period=0.0)
    mapper = OnlineMapper(cfg)
    vcfg = VehicleConfig(sonar_input='multibeam' if beams else 'range',
                         vehicle_depth_input='pressure', heading_variance=0.005 ** 2)
    inputs = VehicleInputs(mapper, vcfg)
    p_var = 50.0 ** 2
    truth_ns, truth_xy = [], []
    n_pings = sum(len(vt.pings) for vt in ticks)
    for vt in ticks:
        tk = vt.tick
        stamp = T0_NS + round(tk.time * NS_PER_S)
        truth_ns.append(stamp)
        truth_xy.append(tk.position)
        inputs.add_attitude(stamp, yaw_quaternion(vt.measured_heading), 0.005 ** 2)
        inputs.add_pressure(stamp, vt.pressure, p_var)
        mapper.add_velocity(stamp, float(tk.velocity[0]), float(tk.velocity[1]))
        for ping in vt.pings:
            ps = T0_NS + round(ping.sonar.time * NS_PER_S)
            if beams:
                inputs.add_returns(ps, ping.returns)
            else:
                inputs.add_altitude(DepthSample(ps, ping.altitude, 0.01, 0.5, 200.0))
    stamps, path = mapper.path()
    err = track_errors(stamps, path, np.array(truth_ns), np.array(truth_xy))
    truth_xy_arr = np.array(truth_xy)
    lo, hi = truth_xy_arr.min(axis=0), truth_xy_arr.max(axis=0)
    gx = np.arange(lo[0], hi[0] + 1e-9, 0.5)
    gy = np.arange(lo[1], hi[1] + 1e-9, 0.5)
    pts = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    theta = mapper.state.theta
    h_hat = t.model.basis.features(pts) @ theta
    st = mapper.stats()
    return {
        'terrain': t.name, 'survey': geometry, 'seed': seed, 'sonar': sonar, 'duration_s': duration,
        'updates': st.updates,
        'map_rmse_m': float(np.sqrt(np.mean((h_hat - t.depth(pts)) ** 2))),
        'position_rmse_m': float(np.sqrt(np.mean(np.sum(err.error ** 2, axis=1)))),
        'filter_ms_per_ping': 1e3 * st.filter_seconds / max(st.updates, 1),
        # share of the returned beams the spike test dropped (docs/multibeam.md §10)
        'spike_share': inputs.rejected['beams']['spike'] / max(beams * n_pings, 1),
    }


def timing(beams: int = 128, repeats: int = 200) -> dict[str, float]:
    """Best-of-``repeats`` and median time of one ``update_points`` with ``beams`` beams (ms)."""
    seabed = make_seabed('survey', seed=0)
    prior = seabed.prior
    assert prior is not None
    filt = make_filter('joint', seabed.basis, 0.002, 0.01, gate=4.0, saturation=2.0)
    state = filt.initial(FilterPrior(prior.mean, prior.cov, [3.2, 2.8], 0.05 * np.eye(2)))
    angles = np.linspace(-math.pi / 3, math.pi / 3, beams)
    offsets = np.stack([np.zeros(beams), 10.0 * np.tan(angles)], axis=1)
    y = seabed.depth(np.array([3.2, 2.8]) + offsets)
    r = np.full(beams, 1e-6)
    # the error sources VehicleInputs attaches to a ping (docs/multibeam.md §4): range and
    # pointing per beam, heading and vehicle depth shared, so S gets its dense term
    rng = np.random.default_rng(0)
    errors = PingErrors(rng.normal(0, 0.05, (beams, 2)), rng.normal(0, 0.05, (beams, 2, 2)),
                        np.tile([0.0, 0.005], (beams, 1)),
                        np.concatenate([0.005 * offsets[:, ::-1, None] * [[1.0], [-1.0]],
                                        np.zeros((beams, 2, 1))], axis=2))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        filt.update_points(state, y, offsets, r, errors)
        times.append(time.perf_counter() - t0)
    return {'beams': beams, 'best_ms': 1e3 * min(times), 'median_ms': 1e3 * float(np.median(times))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--terrain', choices=('survey', 'detail', 'both'), default='both')
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument('--duration', type=float, default=300.0, help='survey length (s)')
    ap.add_argument('--sonars', nargs='+', choices=SONARS, default=list(SONARS))
    ap.add_argument('--survey', choices=(*SURVEYS, 'both'), default='both',
                    help='survey geometry (SURVEYS)')
    ap.add_argument('--timing', action='store_true', help='only time a 128-beam update')
    ap.add_argument('--json', help='write the per-run results here')
    args = ap.parse_args(argv)
    load = os.getloadavg()
    print(f'load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}')
    t = timing()
    print(f'update_points, {t["beams"]} beams: best {t["best_ms"]:.2f} ms, median '
          f'{t["median_ms"]:.2f} ms (of 200)')
    if args.timing:
        return 0
    names = ('survey', 'detail') if args.terrain == 'both' else (args.terrain,)
    geometries = tuple(SURVEYS) if args.survey == 'both' else (args.survey,)
    rows = []
    for geometry in geometries:
        for name in names:
            for seed in range(args.seeds):
                tr = terrain(name, seed)
                for sonar in args.sonars:
                    row = run(tr, seed, sonar, args.duration, geometry)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    print('\n| survey | terrain | sonar | map RMSE (m) | position RMSE (m) | filter ms/ping |')
    print('|---|---|---|---|---|---|')
    for geometry in geometries:
        for name in names:
            for sonar in args.sonars:
                sel = [r for r in rows if r['terrain'] == name and r['sonar'] == sonar
                       and r['survey'] == geometry]
                if not sel:
                    continue
                med = {k: float(np.median([r[k] for r in sel]))
                       for k in ('map_rmse_m', 'position_rmse_m', 'filter_ms_per_ping')}
                print(f'| {geometry} | {name} | {sonar} | {med["map_rmse_m"]:.3f} | '
                      f'{med["position_rmse_m"]:.3f} | {med["filter_ms_per_ping"]:.2f} |')
    print(f'(medians over {args.seeds} seeds)')
    if args.json:
        with open(args.json, 'w') as f:
            json.dump({'load': load, 'timing': t, 'runs': rows}, f, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Generate the sample bags of ``bags/``: seeded simulated surveys, written without DDS.

Usage::

    python -m wiener_mapping_sim.make_sample_bags bags/                 # every sample bag
    python -m wiener_mapping_sim.make_sample_bags OUT --only lawnmower_2hz --overwrite

Each bag holds exactly what ``sim_node`` publishes with the parameters listed in
:data:`SAMPLE_BAGS`, as a zero-latency recording would store it. The simulator is built by the
node's own code (``SimNode._build_simulator``) and every message by the node's own publishing
code (``SimNode._publish_tick``, ``SimNode._publish_ground_truth``), run against stand-ins that
keep what would be published; nothing touches DDS. So the types, frames and field conventions
are the node's by construction, and the output depends only on the parameters (seeded): running
the command again gives the same messages.

Timing: the simulation starts at :data:`SAMPLE_START_TIME_SEC` (sim_node's ``start_time_sec``),
so stamps are epoch-sized as in a live run. Messages of tick ``k`` are logged at the tick's
stamp, in the order the node publishes them (velocity, ground-truth pose, then the pings of that
tick, each stamped with its own ping time, which is at or before the tick). The latched
ground-truth topics are logged at the start time, before the first tick. Every topic stores the
QoS the node offers: reliable, volatile, keep-last ``qos_depth`` for the streams; reliable,
transient-local, keep-last 1 for the latched ground truth.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.serialization import serialize_message

from wiener_mapping.io.bags import BagWriter, make_qos
from wiener_mapping.errors import ValidationError, WienerMappingError
from wiener_mapping_sim.sim_node import PARAMETERS, SimConfig, SimNode

#: sim_node ``start_time_sec`` of every sample bag: 2026-01-01T00:00:00Z.
SAMPLE_START_TIME_SEC = 1_767_225_600.0

_NS = 1_000_000_000

#: What each publisher attribute of the node publishes: topic (the node's relative names in the
#: root namespace) and whether it is latched (reliable + transient-local, depth 1).
_PUBLISHERS: dict[str, tuple[str, bool]] = {
    '_pub_velocity': ('/auv/velocity', False),
    '_pub_pose': ('/auv/ground_truth/pose', False),
    '_pub_sonar': ('/auv/sonar/depth', False),
    '_pub_theta': ('/auv/ground_truth/theta', True),
    '_pub_freq': ('/auv/ground_truth/frequencies', True),
    '_pub_prior': ('/auv/ground_truth/prior_box', True),
    '_pub_seabed': ('/auv/ground_truth/seabed', True),
}

#: The vehicle sensors' publishers (``vehicle_sensors``, docs/vehicle.md §5).
_VEHICLE_PUBLISHERS: dict[str, tuple[str, bool]] = {
    '_pub_dvl': ('/auv/dvl/twist', False),
    '_pub_imu': ('/auv/imu', False),
    '_pub_odom': ('/auv/odometry', False),
    '_pub_alt': ('/auv/altimeter', False),
    '_pub_pressure': ('/auv/pressure', False),
    '_pub_vdepth': ('/auv/ground_truth/vehicle_depth', False),
    '_pub_mb': ('/auv/multibeam/points', False),
}
_CLOCK = ('/clock', False)


@dataclass(frozen=True)
class SampleBag:
    """One sample bag: a name, what it shows, how long, and the sim_node parameters.

    Attributes:
        name: folder name under the output directory.
        description: one line for ``bags/README.md`` and ``--list``.
        duration_sec: simulated time in seconds (sim_node ``duration_sec``).
        parameters: sim_node parameter overrides (names and types of
            :data:`wiener_mapping_sim.sim_node.PARAMETERS`); ``start_time_sec`` defaults to
            :data:`SAMPLE_START_TIME_SEC`.
    """

    name: str
    description: str
    duration_sec: float
    parameters: Mapping[str, Any] = field(default_factory=dict)


SAMPLE_BAGS: tuple[SampleBag, ...] = (
    SampleBag(
        'thesis_survey',
        "thesis online input (multisine, A = 4.5 m/s) on the thesis frequencies, 10 Hz velocity "
        "and sonar, 300 s; 'survey' seabed (40 m mean depth, relief 0.2-0.8 m) because the "
        'thesis seabed has negative depths (docs/model.md §7)',
        300.0,
        {'trajectory': 'multisine', 'multisine_amplitude': 4.5, 'seabed': 'survey',
         'velocity_rate_hz': 10.0, 'sonar_rate_hz': 10.0, 'seed': 1}),
    SampleBag(
        'lawnmower_2hz',
        'lawnmower survey (40 m legs, 2.3 m apart, 1.5 m/s), 10 Hz velocity, 2 Hz sonar with '
        '+-50 ms stamp jitter, 5 % dropouts and 2 % outliers of 5 m, 600 s',
        600.0,
        {'trajectory': 'lawnmower', 'seabed': 'survey', 'velocity_rate_hz': 10.0,
         'sonar_rate_hz': 2.0, 'sonar_jitter_sec': 0.05, 'dropout_probability': 0.05,
         'outlier_probability': 0.02, 'outlier_magnitude': 5.0, 'seed': 2}),
    SampleBag(
        'real_seabed',
        "lawnmower survey (40 m legs, 4 m apart, 1.5 m/s) over a real elevation model "
        "(matplotlib's jacksboro DEM, 1 m per cell, relief std 1.5 m, mean depth 40 m), 10 Hz "
        'velocity, 5 Hz sonar with +-20 ms stamp jitter, 5 % dropouts and 2 % outliers of 5 m, '
        '150 s; no coefficients: the truth is the pose and the depth grid (ground_truth/seabed)',
        150.0,
        {'trajectory': 'lawnmower', 'seabed': 'real', 'terrain_source': 'jacksboro',
         'terrain_relief_std': 1.5, 'terrain_mean_depth': 40.0, 'lawnmower_leg_length': 40.0,
         'lawnmower_leg_spacing': 4.0, 'lawnmower_n_legs': 5, 'velocity_rate_hz': 10.0,
         'sonar_rate_hz': 5.0, 'sonar_jitter_sec': 0.02, 'process_noise_density': 0.012,
         'dropout_probability': 0.05, 'outlier_probability': 0.02, 'outlier_magnitude': 5.0,
         'seed': 3}),
)


def sim_config(parameters: Mapping[str, Any]) -> SimConfig:
    """sim_node's configuration: its defaults with ``parameters`` applied.

    Each value is checked by its parameter spec, as strictly as the node's declaration checks
    it (a float parameter needs a float, not an int; ranges and choices); the consistency of the
    whole is checked when the simulator is built.

    Raises:
        ValidationError: an unknown parameter or a value of the wrong type.
    """
    values = {name: (list(spec.default) if isinstance(spec.default, list) else spec.default)
              for name, spec in PARAMETERS.items()}
    values['theta'] = []
    values['start_time_sec'] = SAMPLE_START_TIME_SEC
    for name, value in parameters.items():
        spec = PARAMETERS.get(name)
        if spec is None:
            msg = f'{name}: not a sim_node parameter'
            raise ValidationError(msg)
        values[name] = spec.check(name, value)
    if values['start_time_sec'] <= 0.0:
        msg = 'start_time_sec: a bag needs a fixed start time (0 means wall time in sim_node)'
        raise ValidationError(msg)
    return SimConfig(values)


class _Capture:
    """Stands in for one of the node's publishers: keeps what would be published."""

    def __init__(self, topic: str, sink: list[tuple[str, Any]]) -> None:
        self.topic = topic
        self._sink = sink

    def publish(self, msg: Any) -> None:
        self._sink.append((self.topic, msg))


class _NodeStandIn:
    """The attributes ``SimNode._publish_tick``/``_publish_ground_truth`` use, without a node."""

    def __init__(self, config: SimConfig, seabed: Any, start_ns: int,
                 sink: list[tuple[str, Any]]) -> None:
        self.config = config
        self.seabed = seabed
        self._start_ns = start_ns
        for attr, (topic, _) in _PUBLISHERS.items():
            setattr(self, attr, _Capture(topic, sink))
        self._pub_clock = _Capture(_CLOCK[0], sink) if config.publish_clock else None
        if config.vehicle_sensors:
            # the node's vehicle state: its odometry starts at the initial position
            self._dt = 1.0 / config.velocity_rate_hz
            self._odom = np.array(config.initial_position, dtype=float)
            for attr, (topic, _) in _VEHICLE_PUBLISHERS.items():
                setattr(self, attr, _Capture(topic, sink))
            if not config.multibeam_beams:
                self._pub_mb = None


def msgtype_of(msg: Any) -> str:
    """``pkg/msg/Name`` of an rclpy message instance."""
    cls = type(msg)
    return f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'


def survey_messages(config: SimConfig, duration_sec: float) -> Iterator[tuple[str, int, Any]]:
    """What sim_node publishes over ``duration_sec`` simulated seconds, in publish order.

    Yields:
        ``(topic, log_time_ns, rclpy message)``; the log time is the tick's stamp (the latched
        ground truth: the start time).

    Raises:
        ValidationError: the parameters do not give a valid simulator.
    """
    seabed, simulator = SimNode._build_simulator(config)  # noqa: SLF001 - the node's own code
    start_ns = round(config.start_time_sec * _NS)
    sink: list[tuple[str, Any]] = []
    node = _NodeStandIn(config, seabed, start_ns, sink)
    SimNode._publish_ground_truth(node)  # type: ignore[arg-type]  # noqa: SLF001
    for topic, msg in sink:
        yield topic, start_ns, msg
    dt = 1.0 / config.velocity_rate_hz
    vehicle = (SimNode._build_vehicle(config, simulator)  # noqa: SLF001
               if config.vehicle_sensors else None)
    # sim_node's stopping rule: every tick with t_k <= duration is published.
    while simulator.time <= duration_sec + 1e-9 * dt:
        sink.clear()
        vt = None if vehicle is None else vehicle.tick()
        tick = simulator.tick() if vt is None else vt.tick
        SimNode._publish_tick(node, tick)  # type: ignore[arg-type]  # noqa: SLF001
        if vt is not None:
            SimNode._publish_vehicle(node, vt)  # type: ignore[arg-type]  # noqa: SLF001
        log_ns = start_ns + round(tick.time * _NS)
        for topic, msg in sink:
            yield topic, log_ns, msg


@dataclass(frozen=True)
class BagSummary:
    """What :func:`write_survey_bag` wrote: path, messages per topic, size, wall time."""

    path: Path
    counts: dict[str, int]
    size_bytes: int
    seconds: float


def write_survey_bag(path: str | Path, parameters: Mapping[str, Any], duration_sec: float, *,
                     overwrite: bool = False) -> BagSummary:
    """Simulate a survey and write it as a rosbag2 MCAP bag (see the module docstring).

    Args:
        path: bag folder to create.
        parameters: sim_node parameter overrides.
        duration_sec: simulated seconds (ticks with ``t_k <= duration_sec`` are written).
        overwrite: replace an existing bag folder.

    Raises:
        ValidationError: invalid parameters.
        BagError: the output exists (without ``overwrite``) or cannot be written.
    """
    t0 = time.perf_counter()
    config = sim_config(parameters)
    if not duration_sec > 0:
        msg = f'duration_sec: expected a positive number of seconds, got {duration_sec!r}'
        raise ValidationError(msg)
    messages = survey_messages(config, float(duration_sec))
    stream = make_qos('reliable', 'volatile', 'keep_last', depth=int(config.qos_depth))
    latched = make_qos('reliable', 'transient_local', 'keep_last', depth=1)
    qos_of = {topic: (latched if is_latched else stream) for topic, is_latched in
              [*_PUBLISHERS.values(), *_VEHICLE_PUBLISHERS.values(), _CLOCK]}
    counts: dict[str, int] = {}
    out = Path(path)
    with BagWriter(out, overwrite=overwrite) as writer:
        for topic, log_ns, msg in messages:
            if topic not in counts:
                writer.add_topic(topic, msgtype_of(msg), qos=qos_of[topic])
                counts[topic] = 0
            writer.write_raw(topic, log_ns, serialize_message(msg))
            counts[topic] += 1
    size = sum(f.stat().st_size for f in out.iterdir())
    return BagSummary(out, counts, size, time.perf_counter() - t0)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser."""
    p = argparse.ArgumentParser(
        prog='python -m wiener_mapping_sim.make_sample_bags',
        description='Write the seeded sample bags (simulated surveys, no DDS needed).')
    p.add_argument('out', type=Path, help='directory that receives one bag folder per sample')
    p.add_argument('--only', nargs='+', metavar='NAME', choices=[b.name for b in SAMPLE_BAGS],
                   help='write only these samples (default: all)')
    p.add_argument('--overwrite', action='store_true', help='replace existing sample bags')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Write the sample bags; returns the exit status (0, or 2 on an error)."""
    args = build_parser().parse_args(argv)
    names = set(args.only or [b.name for b in SAMPLE_BAGS])
    try:
        for sample in SAMPLE_BAGS:
            if sample.name not in names:
                continue
            res = write_survey_bag(args.out / sample.name, sample.parameters,
                                   sample.duration_sec, overwrite=args.overwrite)
            listed = ', '.join(f'{t} {n}' for t, n in res.counts.items())
            print(f'{res.path}: {res.size_bytes / 1e6:.2f} MB in {res.seconds:.1f} s ({listed})')
    except WienerMappingError as exc:   # BagError, ValidationError: one line, no traceback
        print(f'make_sample_bags: error: {exc}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())

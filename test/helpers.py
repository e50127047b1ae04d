"""Small ROS-free helpers shared by the tests: synthetic surveys, decoded messages as builtins,
bench scripts as modules."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType
from dataclasses import dataclass
from typing import Any

import numpy as np

from wiener_mapping.models import FourierBasis
from wiener_mapping.record import Record
from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper

BENCH = Path(__file__).resolve().parents[1] / 'bench'


def plain(obj: Any) -> Any:
    """A decoded message as nested builtins, for rosbags dataclasses and mcap_ros2 objects."""
    if isinstance(obj, np.ndarray):
        return [plain(x) for x in obj.tolist()]
    if isinstance(obj, (list, tuple)):
        return [plain(x) for x in obj]
    if isinstance(obj, (bool, int, float, str, bytes)) or obj is None:
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    names = getattr(obj, '__slots__', None) or list(getattr(obj, '__dataclass_fields__'))
    # ROS 2 field names are lower case; rosbags also lists constants (upper case) and __msgtype__
    return {n: plain(getattr(obj, n)) for n in names if n.islower() and not n.startswith('__')}


def load_bench_script(name: str) -> ModuleType:
    """Import ``bench/<name>.py`` as module ``name`` (registered, so its dataclasses resolve)."""
    spec = importlib.util.spec_from_file_location(name, BENCH / f'{name}.py')
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


T0_NS = 1_700_000_000 * NS_PER_S


# ------------------------------------------------------------------------------ survey data


def _lissajous(t: np.ndarray) -> np.ndarray:
    # Covers a 16 m x 10 m box with incommensurate phases (docs/model.md §7: no lawnmower aliasing).
    return np.stack([8.0 * np.sin(0.11 * t), 5.0 * np.sin(0.17 * t + 0.5)], axis=-1)


def _lissajous_velocity(t: np.ndarray) -> np.ndarray:
    return np.stack([0.88 * np.cos(0.11 * t), 0.85 * np.cos(0.17 * t + 0.5)], axis=-1)


@dataclass(frozen=True)
class Survey:
    """A seeded synthetic survey of the Wiener model (docs/model.md §1) as two message streams.

    The truth moves by ``v_k·dt + w_k`` per velocity tick (zero-order hold, ``w ~ N(0, q·dt)``),
    the sonar pings at every ``sonar_every``-th tick with ``y = θᵀφ(x) + v``.
    """

    config: MapperConfig
    theta: np.ndarray
    velocity_ns: np.ndarray      # (n_v,) stamps
    velocity: np.ndarray         # (n_v, 2) m/s
    depth_ns: np.ndarray         # (n_d,) stamps
    depth: np.ndarray            # (n_d,) m
    positions: np.ndarray        # (n_d, 2) true positions at the pings


def synthetic_survey(n_pairs: int, seed: int, *, velocity_rate: float = 10.0,
                     sonar_every: int = 5, q: float = 0.002, sigma_v2: float = 0.01,
                     p0: float = 0.25, **config: object) -> Survey:
    """Velocity at ``velocity_rate`` Hz, sonar every ``sonar_every`` ticks, ``n_pairs`` pings."""
    rng = np.random.default_rng(seed)
    start = _lissajous(np.zeros(1))[0]
    cfg = MapperConfig(process_noise=q, initial_position=tuple(start), initial_covariance=p0,
                       measurement_variance=sigma_v2, **config)  # type: ignore[arg-type]
    theta = cfg.prior.sample(rng)
    n_v = (n_pairs - 1) * sonar_every + 1
    dt = 1.0 / velocity_rate
    tv = np.arange(n_v) * dt
    vel = _lissajous_velocity(tv)
    steps = vel[:-1] * dt + math.sqrt(q * dt) * rng.standard_normal((n_v - 1, 2))
    x = np.vstack([start + math.sqrt(p0) * rng.standard_normal(2), steps]).cumsum(axis=0)
    xs = x[::sonar_every]
    y = cfg.basis.depth(theta, xs) + math.sqrt(sigma_v2) * rng.standard_normal(xs.shape[0])
    ns = T0_NS + np.round(tv * NS_PER_S).astype(np.int64)
    return Survey(cfg, theta, ns, vel, ns[::sonar_every], y, xs)


def feed(mapper: OnlineMapper, survey: Survey, *, depth_first: bool = False,
         start: int = 0, stop: int | None = None) -> list:
    """Offer pings ``start..stop`` and the velocity ticks up to each, in stamp order."""
    updates = []
    every = np.searchsorted(survey.velocity_ns, survey.depth_ns)
    stop = len(survey.depth_ns) if stop is None else stop
    first_v = 0 if start == 0 else every[start - 1] + 1
    for j in range(start, stop):
        for k in range(first_v, every[j] + 1):
            if depth_first and k == every[j]:
                updates += mapper.add_depth(int(survey.depth_ns[j]), survey.depth[j], 0.0, 0.5,
                                            200.0, 'sonar')
            updates += mapper.add_velocity(int(survey.velocity_ns[k]), *survey.velocity[k], 'map')
        if not depth_first:
            updates += mapper.add_depth(int(survey.depth_ns[j]), survey.depth[j], 0.0, 0.5,
                                        200.0, 'sonar')
        first_v = every[j] + 1
    return updates
def line_survey_grid(resolution: float = 0.25, margin: float = 3.0) -> tuple[Any, Any]:
    """``(mapper, grid)`` after a short noise-free survey along a bent line: the grid's far
    corners are unobserved, so its ``observed`` flags are mixed."""
    from wiener_mapping.stream.mapper import OnlineMapper

    mapper = OnlineMapper(MapperConfig(depth_min_period=0.0))
    t0 = 1_700_000_000 * NS_PER_S
    theta = mapper.config.prior.mean
    for k in range(60):
        t = t0 + k * NS_PER_S // 10
        mapper.add_velocity(t, 1.0, 0.2 * (k > 30))
        x = np.array([0.1 * k, 0.02 * max(k - 30, 0)])
        mapper.add_depth(t, float(mapper.basis.features(x) @ theta), 0.01, 0.5, 200.0)
    return mapper, mapper.seabed_grid(resolution, margin, 100_000)


def known_state_survey(n: int, seed: int) -> tuple[Record, np.ndarray, np.ndarray]:
    """``(record, θ, positions)``: ``n`` thesis-basis depths (noise 0.1 m) along large random
    steps from (3.2, 2.8), θ ~ U[2, 8]^11 (a survey whose states the depths pin down)."""
    basis = FourierBasis.preset('thesis')
    rng = np.random.default_rng(seed)
    theta = rng.uniform(2, 8, 11)
    disp = np.zeros((n, 2))
    disp[1:] = rng.uniform(-20, 20, size=(n - 1, 2))
    x = np.array([3.2, 2.8]) + np.cumsum(disp, axis=0)
    y = basis.depth(theta, x) + 0.1 * rng.standard_normal(n)
    dts = np.full(n, 0.1)
    dts[0] = 0.0
    return Record.create(disp, dts, y, 0.01), theta, x


def filter_arrays(mapper: OnlineMapper) -> list[np.ndarray]:
    """Every array of the mapper's filter state, its summary and (during a relocalization) the
    hypothesis bank's state: what an update record must not share memory with."""
    out: list[np.ndarray] = []
    bank = mapper._bank  # noqa: SLF001
    for obj in (mapper._state, mapper._summary, None if bank is None else bank.state):  # noqa: SLF001
        if obj is not None:
            values = [getattr(obj, f.name) for f in dataclasses.fields(obj)]
            out += [v for v in values if isinstance(v, np.ndarray)]
    return out


def record_arrays(update: Any) -> list[np.ndarray]:
    """The arrays an :class:`~wiener_mapping.stream.mapper.EstimateUpdate` holds."""
    return [a for a in (update.theta, update.theta_cov, update.position, update.position_cov,
                        update.displacement, update.theta_index) if a is not None]


def shares_filter_memory(update: Any, mapper: OnlineMapper) -> bool:
    """Whether a record holds a view of the mapper's current filter state."""
    return any(np.shares_memory(a, b) for a in record_arrays(update)
               for b in filter_arrays(mapper))

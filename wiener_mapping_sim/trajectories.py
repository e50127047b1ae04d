"""ROS-free survey simulation: velocity profiles, seabeds and a tick-driven survey simulator.

Everything here is numpy only; :mod:`wiener_mapping_sim.sim_node` merely converts the output to
messages. Positions are planar ``[east, north]`` in metres in the ENU ``map`` frame (REP-103),
velocities are in m/s in the same frame, times are seconds since the start of the simulation.

The simulator implements the Wiener model of docs/model.md §1 with ``A = I`` and ``B = dt·I``::

    x_{k+1} = x_k + v(t_k)·dt + w_k,     w_k ~ N(0, q·dt·I)
    y(τ)    = h_θ(x(τ)) + e,             e ~ N(0, σv²)

``v(t_k)`` is the *measured* velocity (what a DVL would report, published at ``t_k`` and held
until ``t_{k+1}``); the true displacement differs from ``v(t_k)·dt`` by the process noise ``w_k``
whose density ``q`` is in m²/s. Sonar pings happen at their own times ``τ`` (a separate rate, with
optional jitter) and see the true position linearly interpolated between the two ticks around
``τ``.

Seabeds (docs/model.md §7): ``'survey'`` is physically meaningful (mean depth 40 m, metre-scale relief, every
range positive) and states the prior box that matches it; ``'thesis'`` draws ``θ ~ U[2, 8]^11`` as
in the thesis's Monte Carlo studies and is negative at roughly 40 % of positions, so it cannot be
carried by ``sensor_msgs/Range`` unless negative ranges are explicitly allowed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from wiener_mapping.models import FourierBasis, UniformPrior
from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_float_array, as_int, as_positive, as_real
from wiener_mapping_sim.survey import MULTISINE_FREQUENCIES

#: Seabed kinds accepted by :func:`make_seabed`.
SEABED_KINDS = ('survey', 'thesis', 'explicit')

#: Trajectory kinds accepted by :func:`make_velocity_profile`.
TRAJECTORY_KINDS = ('multisine', 'lawnmower', 'random_walk')

#: Half-width in metres of the prior box on θ₀ around the mean depth of the ``'survey'`` seabed.
SURVEY_MEAN_DEPTH_HALF_WIDTH = 5.0

# Independent random streams under one seed: switching one feature on (e.g. dropouts) must not
# change the realisation of another (e.g. the trajectory's process noise).
_STREAM_SEABED = 0
_STREAM_PROCESS = 1
_STREAM_SONAR_NOISE = 2
_STREAM_JITTER = 3
_STREAM_DROPOUT = 4
_STREAM_OUTLIER = 5
_STREAM_RANDOM_WALK = 6

# Noise is drawn in blocks to keep a tick cheap; block boundaries do not affect the values.
_BLOCK = 1024


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), stream])


def _check_seed(seed: object) -> int:
    return as_int(seed, 'seed', 0)


def _check_probability(value: object, name: str) -> float:
    return as_real(value, name, minimum=0.0, maximum=1.0)


def _as_times(t: object) -> np.ndarray:
    return as_float_array(t, 't', ndim=None)


class VelocityProfile(Protocol):
    """A planar velocity as a function of time: ``v(t)`` in m/s for ``t`` in seconds.

    Implementations accept a scalar or an array of times of shape ``(...)`` and return ``(..., 2)``.
    """

    def __call__(self, t: object) -> np.ndarray:
        """Velocity ``[v_east, v_north]`` (m/s) at times ``t`` (s)."""
        ...


@dataclass(frozen=True)
class MultisineVelocity:
    """The thesis's online input ``u(t) = A Σ_v [cos(v t), sin(v t)]`` (docs/model.md §6, Section 6-4).

    ``t`` is the time in seconds (not the step index: docs/model.md §6 shows the thesis's numbers need
    time). With the default ``A = 4.5`` m/s the speed reaches 22.5 m/s, far above an AUV's: this
    profile reproduces the thesis, it is not a realistic survey.

    Attributes:
        amplitude: ``A`` in m/s.
        frequencies: angular frequencies ``v`` in rad/s.
    """

    amplitude: float = 4.5
    frequencies: tuple[float, ...] = MULTISINE_FREQUENCIES

    def __post_init__(self) -> None:
        as_positive(self.amplitude, 'amplitude')
        as_float_array(self.frequencies, 'frequencies', shape=(None,))

    def __call__(self, t: object) -> np.ndarray:
        """Velocity (m/s) at times ``t`` (s), shape ``(..., 2)``."""
        vt = np.multiply.outer(_as_times(t), np.asarray(self.frequencies, dtype=float))
        return self.amplitude * np.stack([np.cos(vt).sum(axis=-1), np.sin(vt).sum(axis=-1)],
                                         axis=-1)

    def position(self, t: object) -> np.ndarray:
        """Exact integral ``∫₀ᵗ u`` (m) of the velocity from ``t = 0``, shape ``(..., 2)``."""
        f = np.asarray(self.frequencies, dtype=float)
        vt = np.multiply.outer(_as_times(t), f)
        return self.amplitude * np.stack([(np.sin(vt) / f).sum(axis=-1),
                                          ((1.0 - np.cos(vt)) / f).sum(axis=-1)], axis=-1)


@dataclass(frozen=True)
class _Segment:
    start: float        # arc length at the segment start (m)
    length: float       # m
    origin: np.ndarray  # straight: start point; arc: centre (m)
    direction: float    # straight: +1 east / -1 west; arc: +1 counter-clockwise / -1 clockwise
    angle0: float       # arc only: start angle (rad)


@dataclass(frozen=True)
class LawnmowerVelocity:
    """A boustrophedon ("lawnmower") survey of a rectangle, legs along x, at constant speed.

    Leg ``i`` runs along ``y = origin_y + i·leg_spacing``, east for even ``i`` and west for odd
    ``i``. Consecutive legs are joined by semicircles of diameter ``leg_spacing`` that stay
    inside the rectangle, so the path and the velocity direction are continuous and the
    acceleration is bounded by ``speed² / (leg_spacing / 2)``. The first leg starts at
    ``origin``; after the last leg the vehicle turns around on the spot and flies the pattern
    backwards, so the survey can run forever inside :attr:`bounds`.

    Pick ``leg_spacing`` incommensurate with the seabed periods (docs/model.md §7): 2.3 m, not 3 m for the
    thesis seabed's 6 m y-period, which would see only two phases of every y-term.

    Attributes:
        leg_length: rectangle extent along x in metres (> ``leg_spacing``).
        leg_spacing: distance between legs in metres.
        n_legs: number of legs (≥ 1).
        speed: along-track speed in m/s.
        origin: south-west corner of the rectangle (m), where the first leg starts.
    """

    leg_length: float = 40.0
    leg_spacing: float = 2.3
    n_legs: int = 10
    speed: float = 1.5
    origin: tuple[float, float] = (0.0, 0.0)
    _segments: tuple[_Segment, ...] = field(init=False, repr=False, compare=False)
    _starts: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        length = as_positive(self.leg_length, 'leg_length')
        spacing = as_positive(self.leg_spacing, 'leg_spacing')
        as_positive(self.speed, 'speed')
        if isinstance(self.n_legs, bool) or int(self.n_legs) != self.n_legs or self.n_legs < 1:
            msg = f'n_legs: expected a positive integer, got {self.n_legs!r}'
            raise ValidationError(msg)
        if length <= spacing:
            msg = (f'leg_length: must exceed leg_spacing ({spacing} m) so the turns fit inside '
                   f'the rectangle, got {length} m')
            raise ValidationError(msg)
        org = as_float_array(self.origin, 'origin', shape=(2,))
        object.__setattr__(self, 'origin', (float(org[0]), float(org[1])))
        segs = self._build(org, length, spacing, int(self.n_legs))
        object.__setattr__(self, '_segments', segs)
        object.__setattr__(self, '_starts', np.array([seg.start for seg in segs]))

    @staticmethod
    def _build(org: np.ndarray, length: float, spacing: float, n: int) -> tuple[_Segment, ...]:
        r = 0.5 * spacing
        x0, x1 = org[0], org[0] + length
        segs: list[_Segment] = []
        s = 0.0
        for i in range(n):
            d = 1.0 if i % 2 == 0 else -1.0
            y = org[1] + i * spacing
            if i == 0:
                a = x0
            else:
                a = x0 + r if d > 0 else x1 - r
            if i == n - 1:
                b = x1 if d > 0 else x0
            else:
                b = x1 - r if d > 0 else x0 + r
            seg_len = abs(b - a)
            segs.append(_Segment(s, seg_len, np.array([a, y]), d, 0.0))
            s += seg_len
            if i < n - 1:
                # east-going legs turn left (counter-clockwise), west-going legs turn right
                segs.append(_Segment(s, math.pi * r, np.array([b, y + r]), d, -0.5 * math.pi))
                s += math.pi * r
        return tuple(segs)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """The surveyed rectangle ``(x_min, x_max, y_min, y_max)`` in metres."""
        x0, y0 = self.origin
        return (x0, x0 + float(self.leg_length), y0,
                y0 + (int(self.n_legs) - 1) * float(self.leg_spacing))

    @property
    def leg_ordinates(self) -> np.ndarray:
        """The y of every leg (m), shape ``(n_legs,)``."""
        return self.origin[1] + np.arange(int(self.n_legs)) * float(self.leg_spacing)

    @property
    def path_length(self) -> float:
        """Length of one pass over all legs in metres."""
        last = self._segments[-1]
        return last.start + last.length

    @property
    def pass_duration(self) -> float:
        """Time of one pass over all legs in seconds (the motion repeats every 2 passes)."""
        return self.path_length / float(self.speed)

    def _arc_length(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        total = self.path_length
        u = np.mod(float(self.speed) * t, 2.0 * total)
        back = u > total
        return np.where(back, 2.0 * total - u, u), np.where(back, -1.0, 1.0)

    def _evaluate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        last = len(self._segments) - 1
        idx = np.clip(np.searchsorted(self._starts, s, side='right') - 1, 0, last)
        pos = np.empty(s.shape + (2,))
        tan = np.empty(s.shape + (2,))
        r = 0.5 * float(self.leg_spacing)
        for j in np.unique(idx).tolist():
            seg = self._segments[j]
            m = idx == j
            ds = s[m] - seg.start
            if j % 2 == 0:  # straight leg
                pos[m, 0] = seg.origin[0] + seg.direction * ds
                pos[m, 1] = seg.origin[1]
                tan[m, 0] = seg.direction
                tan[m, 1] = 0.0
            else:           # semicircle
                phi = seg.angle0 + seg.direction * ds / r
                pos[m, 0] = seg.origin[0] + r * np.cos(phi)
                pos[m, 1] = seg.origin[1] + r * np.sin(phi)
                tan[m, 0] = -seg.direction * np.sin(phi)
                tan[m, 1] = seg.direction * np.cos(phi)
        return pos, tan

    def position(self, t: object) -> np.ndarray:
        """Position on the nominal path (m) at times ``t`` (s), shape ``(..., 2)``."""
        s, _ = self._arc_length(_as_times(t))
        return self._evaluate(s)[0]

    def __call__(self, t: object) -> np.ndarray:
        """Velocity (m/s) at times ``t`` (s), shape ``(..., 2)``."""
        s, sign = self._arc_length(_as_times(t))
        return float(self.speed) * sign[..., None] * self._evaluate(s)[1]


class RandomWalkVelocity:
    """A smooth, seeded random walk: Ornstein-Uhlenbeck speed and heading rate.

    Knots every ``knot_interval`` seconds carry a speed ``s_k`` (OU around ``mean_speed``) and a
    heading ``ψ_k`` whose rate ``ω_k`` is OU around zero; the velocity ``s_k [cos ψ_k, sin ψ_k]``
    is interpolated linearly between knots. Speed changes are limited to ``max_acceleration``,
    the speed to ``[0, mean_speed + 4·speed_std]`` and the heading rate to ``±4·turn_rate_std``,
    so the acceleration never exceeds :attr:`acceleration_bound`.

    Knots are generated lazily in blocks, each block from its own random stream and the state at
    its start, so ``v(t)`` depends only on the seed (never on the order of queries) and memory
    stays bounded on an endless run.

    Args:
        seed: random seed (non-negative integer).
        mean_speed: long-run mean speed in m/s.
        speed_std: stationary standard deviation of the speed in m/s.
        turn_rate_std: stationary standard deviation of the heading rate in rad/s.
        correlation_time: OU time constant of speed and heading rate in seconds.
        max_acceleration: limit on the along-track acceleration in m/s².
        initial_heading: heading at ``t = 0`` in rad (ENU: 0 = east, counter-clockwise).
        knot_interval: knot spacing in seconds.
    """

    _CACHE_BLOCKS = 8

    def __init__(self, seed: int = 0, mean_speed: float = 1.5, speed_std: float = 0.3,
                 turn_rate_std: float = 0.1, correlation_time: float = 10.0,
                 max_acceleration: float = 0.5, initial_heading: float = 0.0,
                 knot_interval: float = 0.1) -> None:
        self.seed = _check_seed(seed)
        self.mean_speed = as_positive(mean_speed, 'mean_speed')
        self.speed_std = as_positive(speed_std, 'speed_std', allow_zero=True)
        self.turn_rate_std = as_positive(turn_rate_std, 'turn_rate_std', allow_zero=True)
        self.correlation_time = as_positive(correlation_time, 'correlation_time')
        self.max_acceleration = as_positive(max_acceleration, 'max_acceleration')
        self.initial_heading = float(as_float_array(initial_heading, 'initial_heading', shape=()))
        self.knot_interval = as_positive(knot_interval, 'knot_interval')
        self.max_speed = self.mean_speed + 4.0 * self.speed_std
        self.max_turn_rate = 4.0 * self.turn_rate_std
        # (speed, heading rate, heading) at the first knot of every block generated so far
        self._block_starts: list[tuple[float, float, float]] = [
            (self.mean_speed, 0.0, self.initial_heading)]
        self._cache: dict[int, np.ndarray] = {}

    @property
    def acceleration_bound(self) -> float:
        """Upper bound on ``|dv/dt|`` in m/s²: speed-change limit plus the largest turn."""
        return self.max_acceleration + self.max_speed * self.max_turn_rate

    def _generate(self, b: int) -> np.ndarray:
        """Velocities of knots ``b·B .. (b+1)·B`` (``B + 1`` rows); records block b+1's start."""
        h = self.knot_interval
        a = math.exp(-h / self.correlation_time)
        c = math.sqrt(1.0 - a * a)
        dv = self.max_acceleration * h
        eps = np.random.default_rng([self.seed, _STREAM_RANDOM_WALK, b]).standard_normal(
            (_BLOCK, 2))
        s, w, p = self._block_starts[b]
        knots = np.empty((_BLOCK + 1, 3))
        knots[0] = s, w, p
        for k in range(_BLOCK):
            target = self.mean_speed + a * (s - self.mean_speed) + c * self.speed_std * eps[k, 0]
            s_new = min(max(target, s - dv, 0.0), s + dv, self.max_speed)
            w_new = min(max(a * w + c * self.turn_rate_std * eps[k, 1], -self.max_turn_rate),
                        self.max_turn_rate)
            p += h * w
            s, w = s_new, w_new
            knots[k + 1] = s, w, p
        if len(self._block_starts) == b + 1:
            self._block_starts.append((s, w, p))
        return knots[:, :1] * np.stack([np.cos(knots[:, 2]), np.sin(knots[:, 2])], axis=-1)

    def _block(self, b: int) -> np.ndarray:
        vel = self._cache.get(b)
        if vel is None:
            while len(self._block_starts) <= b:  # earlier blocks fix this block's start state
                self._generate(len(self._block_starts) - 1)
            vel = self._generate(b)
            if len(self._cache) >= self._CACHE_BLOCKS:
                self._cache.pop(next(iter(self._cache)))
            self._cache[b] = vel
        return vel

    def __call__(self, t: object) -> np.ndarray:
        """Velocity (m/s) at times ``t`` (s, ≥ 0), shape ``(..., 2)``."""
        t = _as_times(t)
        if np.any(t < 0):
            msg = f't: the random walk starts at t = 0, got {float(np.min(t))}'
            raise ValidationError(msg)
        u = t / self.knot_interval
        k = np.floor(u).astype(np.int64)
        frac = (u - k)[..., None]
        blocks, offsets = np.divmod(k, _BLOCK)
        out = np.empty(t.shape + (2,))
        for b in np.unique(blocks):
            m = blocks == b
            vel = self._block(int(b))
            j = offsets[m]
            out[m] = (1.0 - frac[m]) * vel[j] + frac[m] * vel[j + 1]
        return out


def make_velocity_profile(kind: str, *, seed: int = 0, origin: Sequence[float] = (0.0, 0.0),
                          **options: float) -> VelocityProfile:
    """Build a velocity profile by name.

    Args:
        kind: one of :data:`TRAJECTORY_KINDS`.
        seed: seed of the random walk (ignored by the others).
        origin: start of the lawnmower rectangle (m; ignored by the others).
        **options: keyword arguments of the chosen class (e.g. ``leg_spacing=2.3``).

    Raises:
        ValidationError: unknown kind or invalid option.
    """
    try:
        if kind == 'multisine':
            return MultisineVelocity(**options)
        if kind == 'lawnmower':
            return LawnmowerVelocity(origin=(float(origin[0]), float(origin[1])), **options)
        if kind == 'random_walk':
            return RandomWalkVelocity(seed=seed, **options)
    except TypeError as exc:
        msg = f'trajectory {kind!r}: {exc}'
        raise ValidationError(msg) from None
    msg = f'trajectory: unknown kind {kind!r}; known: {", ".join(TRAJECTORY_KINDS)}'
    raise ValidationError(msg)


@dataclass(frozen=True)
class DepthRange:
    """Extremes of a seabed's depth over the plane.

    Attributes:
        min: smallest depth (m), attained at ``argmin``.
        argmin: position ``[x, y]`` (m) of the smallest depth.
        max: largest depth (m), attained at ``argmax``.
        argmax: position ``[x, y]`` (m) of the largest depth.
        exact: True when found on a fine grid over one lattice cell of a periodic seabed (accurate
            to the grid spacing); False when it is the bound ``θ₀ ± 2Σ|θₙ|`` of a non-periodic one.
    """

    min: float
    argmin: np.ndarray
    max: float
    argmax: np.ndarray
    exact: bool


@dataclass(frozen=True)
class Seabed:
    """A Fourier seabed ``h_θ(x) = θᵀφ(x)`` (depth in metres, positive down) with its provenance.

    Build one with :meth:`survey`, :meth:`thesis`, :meth:`explicit` or :func:`make_seabed`.

    Attributes:
        basis: the Fourier basis (frequencies in rad/m).
        theta: ``(K,)`` true coefficients (m).
        kind: ``'survey'``, ``'thesis'`` or ``'explicit'``.
        prior: the uniform prior box that matches how θ was drawn, or None (explicit θ).
    """

    basis: FourierBasis
    theta: np.ndarray
    kind: str
    prior: UniformPrior | None = None

    def __post_init__(self) -> None:
        th = self.basis.check_theta(self.theta).copy()
        th.setflags(write=False)
        object.__setattr__(self, 'theta', th)
        if self.prior is not None and self.prior.size != self.basis.size:
            msg = f'prior: has {self.prior.size} coefficients, the basis {self.basis.size}'
            raise ValidationError(msg)

    @classmethod
    def survey(cls, seed: int = 0, mean_depth: float = 40.0,
               relief: tuple[float, float] = (0.2, 0.8),
               basis: FourierBasis | None = None) -> Seabed:
        """A physically meaningful seabed (docs/model.md §7): ``θ₀ = mean_depth``, ``θₙ ~ U[relief]``.

        With the thesis frequencies and the defaults the depth stays within
        ``40 ± 2·Σθₙ ⊂ [24, 56]`` m. The matching prior box is
        ``θ₀ ∈ [mean_depth ± 5]``, ``θₙ ∈ relief``.

        Args:
            seed: random seed of the relief coefficients.
            mean_depth: θ₀ in metres (> 0).
            relief: ``(low, high)`` bounds of θ₁..θ_N in metres, ``0 ≤ low < high``.
            basis: frequencies (default: the thesis preset).
        """
        b = basis if basis is not None else FourierBasis.preset('thesis')
        depth = as_positive(mean_depth, 'mean_depth')
        lo, hi = (float(v) for v in as_float_array(relief, 'relief', shape=(2,)))
        if lo < 0 or hi <= lo:
            msg = f'relief: expected 0 <= low < high, got ({lo}, {hi})'
            raise ValidationError(msg)
        lower = np.full(b.size, lo)
        upper = np.full(b.size, hi)
        lower[0] = depth - SURVEY_MEAN_DEPTH_HALF_WIDTH
        upper[0] = depth + SURVEY_MEAN_DEPTH_HALF_WIDTH
        prior = UniformPrior(lower, upper)
        theta = np.empty(b.size)
        theta[0] = depth
        theta[1:] = _rng(_check_seed(seed), _STREAM_SEABED).uniform(lo, hi, size=b.size - 1)
        return cls(b, theta, 'survey', prior)

    @classmethod
    def thesis(cls, seed: int = 0, low: float = 2.0, high: float = 8.0) -> Seabed:
        """The thesis's seabed: ``θ ~ U[low, high]^11`` on the thesis frequencies.

        Its depth is negative over a large part of the plane (docs/model.md §7).
        """
        b = FourierBasis.preset('thesis')
        prior = UniformPrior.from_bounds(low, high, b.size)
        return cls(b, prior.sample(_rng(_check_seed(seed), _STREAM_SEABED)), 'thesis', prior)

    @classmethod
    def explicit(cls, theta: object, basis: FourierBasis | None = None,
                 prior: UniformPrior | None = None) -> Seabed:
        """A seabed with given coefficients (default basis: the thesis preset, K = 11)."""
        b = basis if basis is not None else FourierBasis.preset('thesis')
        return cls(b, b.check_theta(theta), 'explicit', prior)

    def depth(self, x: object) -> np.ndarray:
        """Depth ``h_θ(x)`` in metres at positions ``(..., 2)``."""
        return self.basis.depth(self.theta, x)

    def depth_range(self, max_grid_step: float = 0.02) -> DepthRange:
        """Smallest and largest depth over the whole plane.

        A periodic seabed is scanned on a grid (spacing at most ``max_grid_step`` metres, at most
        1024 points per axis) over one lattice cell, which covers every depth it takes.

        Args:
            max_grid_step: largest grid spacing in metres.
        """
        periods = self.basis.periods
        th = self.theta
        if np.all(np.isfinite(periods)):
            n = np.clip(np.ceil(periods / as_positive(max_grid_step, 'max_grid_step')), 16, 1024)
            gx = np.linspace(0.0, periods[0], int(n[0]), endpoint=False)
            gy = np.linspace(0.0, periods[1], int(n[1]), endpoint=False)
            pts = np.stack(np.meshgrid(gx, gy, indexing='ij'), axis=-1)
            h = self.depth(pts)
            i_min = np.unravel_index(np.argmin(h), h.shape)
            i_max = np.unravel_index(np.argmax(h), h.shape)
            return DepthRange(float(h[i_min]), pts[i_min].copy(), float(h[i_max]),
                              pts[i_max].copy(), True)
        relief = 2.0 * float(np.sum(np.abs(th[1:])))
        nan = np.full(2, np.nan)
        return DepthRange(float(th[0]) - relief, nan, float(th[0]) + relief, nan.copy(), False)

    def describe(self) -> str:
        """One line naming the seabed, its depth range and its matching prior box."""
        rng = self.depth_range()
        text = (f'seabed {self.kind!r}: K={self.basis.size}, depth in [{rng.min:.2f}, '
                f'{rng.max:.2f}] m, theta={np.round(self.theta, 4).tolist()}')
        if self.prior is None:
            return text + ', no matching prior box (explicit theta)'
        return (text + f', prior box lower={self.prior.lower.tolist()} '
                f'upper={self.prior.upper.tolist()}')


def make_seabed(kind: str, *, seed: int = 0, theta: object = None, mean_depth: float = 40.0,
                relief: tuple[float, float] = (0.2, 0.8)) -> Seabed:
    """Build a seabed by name (see :class:`Seabed`).

    Args:
        kind: ``'survey'`` (default physically meaningful seabed), ``'thesis'`` (θ ~ U[2, 8]^11)
            or ``'explicit'`` (``theta`` given, thesis frequencies).
        seed: random seed for ``'survey'`` and ``'thesis'``.
        theta: the K = 11 coefficients (m) for ``'explicit'``.
        mean_depth: θ₀ of ``'survey'`` (m).
        relief: bounds of θ₁..θ_N of ``'survey'`` (m).

    Raises:
        ValidationError: unknown kind, or ``theta`` missing or mis-sized for ``'explicit'``.
    """
    if kind == 'survey':
        return Seabed.survey(seed, mean_depth, relief)
    if kind == 'thesis':
        return Seabed.thesis(seed)
    if kind == 'explicit':
        if theta is None or np.size(theta) == 0:  # type: ignore[arg-type]
            msg = "theta: seabed 'explicit' needs the coefficients (11 values, metres)"
            raise ValidationError(msg)
        return Seabed.explicit(theta)
    msg = f'seabed: unknown kind {kind!r}; known: {", ".join(SEABED_KINDS)}'
    raise ValidationError(msg)


def check_ranges_representable(seabed: Seabed, min_range: float, max_range: float) -> DepthRange:
    """Refuse a seabed whose depths cannot be published as valid ``sensor_msgs/Range`` values.

    REP-117 makes negative and out-of-limit ranges invalid, so a simulator must not emit them
    silently. Measurement noise and outliers can still cross the limits; those readings are
    reported as ``-inf`` / ``+inf`` by :class:`SurveySimulator`.

    Args:
        seabed: the seabed to check.
        min_range: smallest valid range of the sonar (m).
        max_range: largest valid range of the sonar (m).

    Returns:
        The seabed's :class:`DepthRange`.

    Raises:
        ValidationError: the seabed reaches a depth outside ``[min_range, max_range]``.
    """
    rng = seabed.depth_range()
    if rng.min < min_range:
        where = '' if not rng.exact else f' at x={np.round(rng.argmin, 3).tolist()}'
        if rng.min < 0:
            problem = 'negative depths'
            fix = "use seabed 'survey' or set allow_negative_ranges to publish raw depths anyway"
        else:
            problem = f'depths below min_range {min_range} m'
            fix = 'lower min_range'
        msg = (f'seabed {seabed.kind!r} has {problem} (minimum {rng.min:.2f} m{where}), which '
               f'sensor_msgs/Range cannot carry (REP-117); {fix}')
        raise ValidationError(msg)
    if rng.max > max_range:
        msg = (f'seabed {seabed.kind!r} reaches {rng.max:.2f} m, beyond max_range {max_range} m; '
               'raise max_range')
        raise ValidationError(msg)
    return rng


@dataclass(frozen=True)
class SonarSample:
    """One sonar ping.

    Attributes:
        time: ping time τ in seconds since the start (jittered, not aligned with ticks).
        depth: measured range in metres: ``h_θ(x(τ)) + noise (+ outlier)``; with range limits
            set, ``-inf`` below the minimum and ``+inf`` above the maximum (REP-117).
        true_depth: noise-free ``h_θ(x(τ))`` in metres.
        position: true position ``x(τ)`` in metres.
        outlier: True when an outlier offset was added.
    """

    time: float
    depth: float
    true_depth: float
    position: np.ndarray
    outlier: bool


@dataclass(frozen=True)
class Tick:
    """The simulator's output at one base tick ``t_k = k·dt``.

    Attributes:
        index: tick number k.
        time: ``t_k`` in seconds.
        velocity: measured velocity ``v(t_k)`` in m/s, held over ``[t_k, t_{k+1})``.
        position: true position ``x_k`` in metres.
        sonar: pings with ``t_{k-1} < τ ≤ t_k`` (earliest first) that were not dropped.
    """

    index: int
    time: float
    velocity: np.ndarray
    position: np.ndarray
    sonar: tuple[SonarSample, ...]


@dataclass(frozen=True)
class SurveyLog:
    """Arrays of a simulated run (see :meth:`SurveySimulator.run`).

    Attributes:
        times: ``(T,)`` tick times (s).
        velocities: ``(T, 2)`` measured velocities (m/s).
        positions: ``(T, 2)`` true positions (m).
        sonar_times: ``(M,)`` ping times (s).
        sonar_depths: ``(M,)`` measured depths (m).
        sonar_true_depths: ``(M,)`` noise-free depths (m).
        sonar_positions: ``(M, 2)`` true positions at the pings (m).
        sonar_outliers: ``(M,)`` outlier flags.
    """

    times: np.ndarray
    velocities: np.ndarray
    positions: np.ndarray
    sonar_times: np.ndarray
    sonar_depths: np.ndarray
    sonar_true_depths: np.ndarray
    sonar_positions: np.ndarray
    sonar_outliers: np.ndarray


class SurveySimulator:
    """Tick-driven simulator of the Wiener model (module docstring), seeded, numpy only.

    Each :meth:`tick` returns the measured velocity and the true position at ``t_k = k·dt``
    plus the sonar pings that happened since the previous tick, then advances the truth by
    ``v(t_k)·dt + w_k``. Every random effect has its own stream under ``seed``, so e.g. turning
    dropouts on leaves the trajectory unchanged.

    Args:
        velocity: the velocity profile ``v(t)`` (m/s).
        seabed: the true seabed.
        dt: base tick in seconds (the velocity sampling period).
        process_noise_density: ``q`` in m²/s; ``w_k ~ N(0, q·dt·I)``.
        sonar_rate_hz: nominal ping rate in Hz (independent of ``dt``).
        sonar_variance: ``σv²`` in m².
        sonar_jitter: pings happen at ``j / sonar_rate_hz + U(-J, J)`` seconds (clipped at 0);
            ``J < 0.5 / sonar_rate_hz`` keeps them in order.
        dropout_probability: probability that a ping is lost.
        outlier_probability: probability that a ping gets an outlier offset.
        outlier_magnitude: size of the offset in metres (random sign).
        initial_position: ``x_0`` in metres (exact).
        range_limits: ``(min, max)`` valid ranges in metres; readings outside become ∓inf
            (REP-117). None returns raw values (also negative ones).
        seed: random seed.

    Raises:
        ValidationError: any argument out of range.
    """

    def __init__(self, velocity: VelocityProfile, seabed: Seabed, *, dt: float = 0.1,
                 process_noise_density: float = 0.01, sonar_rate_hz: float = 10.0,
                 sonar_variance: float = 0.01, sonar_jitter: float = 0.0,
                 dropout_probability: float = 0.0, outlier_probability: float = 0.0,
                 outlier_magnitude: float = 5.0, initial_position: object = (0.0, 0.0),
                 range_limits: tuple[float, float] | None = None, seed: int = 0) -> None:
        self.velocity = velocity
        self.seabed = seabed
        self.dt = as_positive(dt, 'dt')
        self.process_noise_density = as_positive(process_noise_density, 'process_noise_density',
                                                 allow_zero=True)
        self.sonar_period = 1.0 / as_positive(sonar_rate_hz, 'sonar_rate_hz')
        self.sonar_variance = as_positive(sonar_variance, 'sonar_variance', allow_zero=True)
        self.sonar_jitter = as_positive(sonar_jitter, 'sonar_jitter', allow_zero=True)
        if self.sonar_jitter >= 0.5 * self.sonar_period:
            msg = (f'sonar_jitter: must be below half the sonar period '
                   f'({0.5 * self.sonar_period:g} s) so pings stay in order, got {sonar_jitter} s')
            raise ValidationError(msg)
        self.dropout_probability = _check_probability(dropout_probability, 'dropout_probability')
        self.outlier_probability = _check_probability(outlier_probability, 'outlier_probability')
        self.outlier_magnitude = as_positive(outlier_magnitude, 'outlier_magnitude',
                                             allow_zero=True)
        self.initial_position = as_float_array(initial_position, 'initial_position', shape=(2,))
        if range_limits is not None:
            lo, hi = (float(v) for v in as_float_array(range_limits, 'range_limits', shape=(2,)))
            if hi <= lo:
                msg = f'range_limits: max ({hi}) must exceed min ({lo})'
                raise ValidationError(msg)
            range_limits = (lo, hi)
        self.range_limits = range_limits
        self.seed = _check_seed(seed)
        self._rng_process = _rng(self.seed, _STREAM_PROCESS)
        self._rng_noise = _rng(self.seed, _STREAM_SONAR_NOISE)
        self._rng_jitter = _rng(self.seed, _STREAM_JITTER)
        self._rng_dropout = _rng(self.seed, _STREAM_DROPOUT)
        self._rng_outlier = _rng(self.seed, _STREAM_OUTLIER)
        self._process_block = np.empty((0, 2))
        self._k = 0
        self._x = self.initial_position.copy()
        self._x_prev = self.initial_position.copy()
        self._ping = 0
        self._ping_time = self._draw_ping_time(0)
        self.pings = 0
        self.dropped = 0
        self.outliers = 0

    @property
    def tick_index(self) -> int:
        """Index k of the next tick."""
        return self._k

    @property
    def time(self) -> float:
        """Time ``t_k`` (s) of the next tick."""
        return self._k * self.dt

    def _draw_ping_time(self, j: int) -> float:
        jitter = self._rng_jitter.uniform(-1.0, 1.0) * self.sonar_jitter
        return max(j * self.sonar_period + jitter, 0.0)

    def _process_noise(self) -> np.ndarray:
        if self._process_block.shape[0] == 0:
            self._process_block = self._rng_process.standard_normal((_BLOCK, 2))
        w, self._process_block = self._process_block[0], self._process_block[1:]
        return w * math.sqrt(self.process_noise_density * self.dt)

    def _sonar(self, t_now: float) -> tuple[SonarSample, ...]:
        out: list[SonarSample] = []
        t_prev = t_now - self.dt
        # a ping due exactly at t_now belongs to this tick despite rounding of j·T vs k·dt
        while self._ping_time <= t_now + 1e-9 * self.dt:
            tau = self._ping_time
            a = 1.0 if self._k == 0 else min(max((tau - t_prev) / self.dt, 0.0), 1.0)
            if a >= 1.0 - 1e-9:  # a ping on a tick sees exactly the tick's position
                pos = self._x.copy()
            else:
                pos = (1.0 - a) * self._x_prev + a * self._x
            # every stream is consumed once per ping whatever the outcome (stable realisations)
            noise = self._rng_noise.standard_normal() * math.sqrt(self.sonar_variance)
            lost = self._rng_dropout.uniform() < self.dropout_probability
            u_out, sign = self._rng_outlier.uniform(size=2)
            self.pings += 1
            self._ping += 1
            self._ping_time = self._draw_ping_time(self._ping)
            if lost:
                self.dropped += 1
                continue
            true_depth = float(self.seabed.depth(pos))
            y = true_depth + noise
            is_outlier = bool(u_out < self.outlier_probability)
            if is_outlier:
                self.outliers += 1
                y += self.outlier_magnitude if sign < 0.5 else -self.outlier_magnitude
            if self.range_limits is not None:
                if y < self.range_limits[0]:
                    y = -math.inf
                elif y > self.range_limits[1]:
                    y = math.inf
            out.append(SonarSample(tau, y, true_depth, pos, is_outlier))
        return tuple(out)

    def tick(self) -> Tick:
        """Emit tick k (velocity, true position, pings since tick k-1) and advance to k+1."""
        t = self._k * self.dt
        v = np.asarray(self.velocity(t), dtype=float).reshape(2)
        sonar = self._sonar(t)
        out = Tick(self._k, t, v, self._x.copy(), sonar)
        self._x_prev = self._x
        self._x = self._x + v * self.dt + self._process_noise()
        self._k += 1
        return out

    def run(self, n_ticks: int) -> SurveyLog:
        """Run ``n_ticks`` ticks and return their output as arrays."""
        if isinstance(n_ticks, bool) or int(n_ticks) != n_ticks or n_ticks < 1:
            msg = f'n_ticks: expected a positive integer, got {n_ticks!r}'
            raise ValidationError(msg)
        ticks = [self.tick() for _ in range(int(n_ticks))]
        pings = [p for tk in ticks for p in tk.sonar]
        return SurveyLog(
            times=np.array([tk.time for tk in ticks]),
            velocities=np.array([tk.velocity for tk in ticks]),
            positions=np.array([tk.position for tk in ticks]),
            sonar_times=np.array([p.time for p in pings]),
            sonar_depths=np.array([p.depth for p in pings]),
            sonar_true_depths=np.array([p.true_depth for p in pings]),
            sonar_positions=np.array([p.position for p in pings]).reshape(-1, 2),
            sonar_outliers=np.array([p.outlier for p in pings], dtype=bool),
        )


# Vehicle sensors: heading, vehicle depth (terrain following), altitude, pressure, multibeam.
# They extend a SurveySimulator without changing its realisation: their noise comes from
# streams of their own.
_STREAM_HEADING = 7
_STREAM_PRESSURE = 8
_STREAM_MULTIBEAM = 9

#: Standard gravity (m/s²), as the estimator converts pressure (docs/vehicle.md §3).
GRAVITY = 9.80665


def beam_angles(beams: int, swath: float) -> np.ndarray:
    """``(B,)`` across-track beam angles from the vertical (rad, positive to port), evenly over
    ``swath`` (rad); one beam points straight down."""
    b = as_int(beams, 'beams', 1)
    width = as_real(swath, 'swath', minimum=0.0, maximum=math.pi, open_maximum=True)
    return np.zeros(1) if b == 1 else np.linspace(-0.5 * width, 0.5 * width, b)


def trace_beams(depth_of: object, position: np.ndarray, heading: float,
                vehicle_depth: float, angles: np.ndarray, max_range: float | None = None,
                step: float = 0.5) -> np.ndarray:
    """Slant ranges (m) at which the beams of a vehicle at ``position`` (m), ``heading`` (rad,
    ENU) and ``vehicle_depth`` (m, positive down) first meet the seabed ``depth_of(points)``.

    Beam i runs across the track at ``angles[i]`` from the vertical (positive to port); the
    first crossing is found by marching in ``step`` metres and bisecting (NaN: none within
    ``max_range``, by default four times the flat-seabed range of the outer beam), so a steep
    or rough seabed gives the nearest return, as a sonar would.
    """
    port = np.array([-math.sin(heading), math.cos(heading)])
    s, c = np.sin(angles), np.cos(angles)
    if max_range is None:
        below = max(float(depth_of(position)) - vehicle_depth, step)
        max_range = 4.0 * below / max(float(np.min(c)), 0.05) + 10.0
    n = int(math.ceil(max_range / step)) + 1
    rho = np.arange(n) * step                                          # (n,)
    pts = position + (rho[:, None] * s[None, :])[..., None] * port     # (n, B, 2)
    gap = depth_of(pts) - (vehicle_depth + rho[:, None] * c[None, :])  # > 0 above the seabed
    below = gap <= 0.0
    first = np.where(below.any(axis=0), below.argmax(axis=0), -1)
    out = np.full(angles.shape, np.nan)
    hit = first > 0
    lo = rho[np.maximum(first - 1, 0)]
    hi = rho[np.maximum(first, 0)]
    for _ in range(30):                                               # bisection to step / 2³⁰
        mid = 0.5 * (lo + hi)
        g = depth_of(position + (mid * s)[:, None] * port) - (vehicle_depth + mid * c)
        above = g > 0.0
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    out[hit] = 0.5 * (lo + hi)[hit]
    return out


@dataclass(frozen=True)
class VehicleTick:
    """The vehicle sensors at one base tick (see :class:`VehicleSimulator`).

    Attributes:
        tick: the survey tick (map-frame velocity, true position, sonar pings).
        heading: true heading ψ (rad, ENU), along the measured velocity.
        measured_heading: the AHRS yaw: ψ + noise (rad).
        body_velocity: ``(2,)`` the measured velocity in the body frame (m/s): ``R(ψ)ᵀ v``.
        vehicle_depth: true vehicle depth below the surface (m).
        pressure: measured absolute pressure (Pa).
        pings: per sonar ping of the tick, a :class:`VehiclePing`.
    """

    tick: Tick
    heading: float
    measured_heading: float
    body_velocity: np.ndarray
    vehicle_depth: float
    pressure: float
    pings: tuple[VehiclePing, ...]


@dataclass(frozen=True)
class VehiclePing:
    """One ping seen from the vehicle.

    Attributes:
        sonar: the survey's ping (``depth``: the seabed depth below the surface, with noise).
        altitude: measured range from the vehicle to the seabed below it (m):
            ``sonar.depth − vehicle depth``.
        vehicle_depth: true vehicle depth at the ping (m).
        heading: true heading at the ping (rad).
        returns: ``(B, 3)`` multibeam returns in the sonar frame (m, x forward, y left, z up;
            NaN rows for beams without a return), or None without a multibeam.
        true_points: ``(B, 2)`` true footprints in the map frame (m), or None.
        true_depths: ``(B,)`` true seabed depths at the footprints (m), or None.
    """

    sonar: SonarSample
    altitude: float
    vehicle_depth: float
    heading: float
    returns: np.ndarray | None
    true_points: np.ndarray | None
    true_depths: np.ndarray | None


class VehicleSimulator:
    """A :class:`SurveySimulator` with the sensors of a real vehicle (docs/vehicle.md §5).

    * **Heading** ψ points along the measured velocity (no crab); the AHRS reports
      ``ψ + N(0, heading_std²)``, and the DVL the body-frame velocity ``R(ψ)ᵀ v``.
    * **Terrain following**: the vehicle depth tracks ``h(x) − altitude`` through a first-order
      lag of time constant ``depth_time_constant`` (s), so the vehicle changes depth along the
      survey and its altitude varies around the target; the pressure sensor reads
      ``p_atm + ρ g z + N(0, pressure_std²)``.
    * **Multibeam** (``beams > 0``): ``beams`` beams across ``swath`` (rad), traced to the first
      return on the true seabed (:func:`trace_beams`); each return gets range noise
      ``N(0, range_std²)`` along its nominal beam, whose true direction is off by
      ``N(0, angle_std²)`` (a pointing error).

    The map-frame survey (``sonar.depth = h(x) + noise``) is unchanged, so the same truth can be
    mapped from the map-frame inputs and from the vehicle's.
    """

    def __init__(self, survey: SurveySimulator, *, altitude: float = 15.0,
                 depth_time_constant: float = 2.0, heading_std: float = 0.005,
                 pressure_std: float = 50.0, water_density: float = 1025.0,
                 atmospheric_pressure: float = 101325.0, beams: int = 0,
                 swath: float = 2.0 * math.pi / 3.0, range_std: float = 0.05,
                 angle_std: float = 0.0035) -> None:
        self.survey = survey
        self.altitude = as_positive(altitude, 'altitude')
        self.depth_time_constant = as_positive(depth_time_constant, 'depth_time_constant')
        self.heading_std = as_positive(heading_std, 'heading_std', allow_zero=True)
        self.pressure_std = as_positive(pressure_std, 'pressure_std', allow_zero=True)
        self.water_density = as_positive(water_density, 'water_density')
        self.atmospheric_pressure = as_positive(atmospheric_pressure, 'atmospheric_pressure',
                                                allow_zero=True)
        self.beams = as_int(beams, 'beams', 0)
        self.angles = beam_angles(self.beams, swath) if self.beams else np.zeros(0)
        self.range_std = as_positive(range_std, 'range_std', allow_zero=True)
        self.angle_std = as_positive(angle_std, 'angle_std', allow_zero=True)
        seed = survey.seed
        self._rng_heading = _rng(seed, _STREAM_HEADING)
        self._rng_pressure = _rng(seed, _STREAM_PRESSURE)
        self._rng_beams = _rng(seed, _STREAM_MULTIBEAM)
        x0 = survey.initial_position
        self._z = float(survey.seabed.depth(x0)) - self.altitude
        self._z_prev = self._z
        self._heading = 0.0

    def tick(self) -> VehicleTick:
        """Advance the survey one tick and read the vehicle's sensors."""
        tick = self.survey.tick()
        v = tick.velocity
        speed = math.hypot(float(v[0]), float(v[1]))
        psi_prev = self._heading
        if speed > 1e-9:
            self._heading = math.atan2(float(v[1]), float(v[0]))
        psi = self._heading
        c, s = math.cos(psi), math.sin(psi)
        body = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]])
        dt = self.survey.dt
        z_prev, z = self._z_prev, self._z
        pings = tuple(self._ping(p, tick, z_prev, z, psi_prev, psi) for p in tick.sonar)
        measured = psi + self._rng_heading.standard_normal() * self.heading_std
        pressure = (self.atmospheric_pressure + self.water_density * GRAVITY * z
                    + self._rng_pressure.standard_normal() * self.pressure_std)
        out = VehicleTick(tick, psi, measured, body, z, pressure, pings)
        # terrain following: the depth relaxes towards h(x) − altitude over the next tick
        target = float(self.survey.seabed.depth(tick.position)) - self.altitude
        self._z_prev = z
        self._z = z + (target - z) * (1.0 - math.exp(-dt / self.depth_time_constant))
        return out

    def _ping(self, ping: SonarSample, tick: Tick, z_prev: float, z: float,
              psi_prev: float, psi: float) -> VehiclePing:
        # the vehicle depth and heading at the ping: linear between the ticks, as the position
        # (the heading the shortest way round); a ping between two ticks must not take the
        # later tick's heading, which a jittered ping time would turn into a pointing error of
        # the yaw rate times the offset from the tick
        a = 1.0 if tick.index == 0 else min(max((ping.time - (tick.time - self.survey.dt))
                                                / self.survey.dt, 0.0), 1.0)
        zv = (1.0 - a) * z_prev + a * z if tick.index else z
        psi = psi_prev + a * math.remainder(psi - psi_prev, 2.0 * math.pi)
        altitude = ping.depth - zv
        returns = points = depths = None
        if self.beams:
            rng = self._rng_beams
            err_angle = rng.standard_normal(self.beams) * self.angle_std
            err_range = rng.standard_normal(self.beams) * self.range_std
            true_angles = self.angles + err_angle
            rho = trace_beams(self.survey.seabed.depth, ping.position, psi, zv, true_angles)
            port = np.array([-math.sin(psi), math.cos(psi)])
            points = ping.position + (rho * np.sin(true_angles))[:, None] * port
            depths = self.survey.seabed.depth(np.nan_to_num(points))
            depths = np.where(np.isfinite(rho), depths, np.nan)
            measured = rho + err_range
            returns = np.stack([np.zeros(self.beams), measured * np.sin(self.angles),
                                -measured * np.cos(self.angles)], axis=1)
        return VehiclePing(ping, altitude, zv, psi, returns, points, depths)

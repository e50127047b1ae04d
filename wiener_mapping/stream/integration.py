"""Velocity integration: the displacement between two pairs from every buffered velocity sample.

Policies
--------
* **Time of a pair** is the depth stamp (the measurement time); ``dt`` is the time since the
  previous pair's depth stamp. The first pair (and the first after a reset) has displacement 0
  and ``dt = 0``: the prior of the first position applies to that first measurement
  (docs/model.md §3 "Start").
* **Integration rule** (``velocity_integration``). The displacement is the exact integral over
  ``[previous pair, this pair]`` of a velocity signal built from *all* buffered samples (m/s, in
  a frame aligned with the map frame; a body-frame twist would need a heading this pipeline
  does not take):

  - ``'zero_order_hold'`` (default): each sample holds until the next one (the first also
    before it). This is the model of docs/model.md §1 (``x_{t+1} = x_t + B u_t``) and of the
    simulator, whose truth moves by ``v(t_k)·dt`` over ``[t_k, t_{k+1})``.
  - ``'trapezoid'``: piecewise-linear interpolation between samples, held before the first and
    after the last; exact for piecewise-linear velocity, second-order accurate for a smooth one
    (a better choice for a real DVL).

  Only samples stamped at or before the pair's own velocity sample are used, so the result does
  not depend on how arrivals on the two streams interleave.
* **Velocity gap.** Every step also reports the longest interval without a velocity sample that
  the integration spans (seconds); the mapper counts a gap above ``max_velocity_gap`` and
  inflates the position covariance for it (:mod:`wiener_mapping.stream.mapper`).
* **Bridging.** Under ``'zero_order_hold'``, an interval between two samples longer than
  ``bridge_gap`` seconds is integrated with the mean of its two neighbouring samples instead of
  holding the earlier one (a sample that is not followed by another within the step holds, as
  always): over a real gap the displacement comes from the velocities on both sides.
  ``'trapezoid'`` interpolates between the neighbours anyway.
* **Velocity noise.** A sample may carry an extra process-noise density ``q_k`` (m²/s, per
  axis) for the time it holds, e.g. from a DVL's covariance or the heading error of a rotated
  body-frame velocity (docs/vehicle.md §2). A step's displacement then has the extra variance
  ``Σ_k q_k · h_k`` with ``h_k`` the time sample k holds within the step
  (:meth:`VelocityIntegrator.noise_variance`), which the mapper adds to the position
  covariance.
* **Trimming.** After a pair, only the last sample at or before it is kept from the older ones:
  it brackets the start of the next interval. The buffer is also capped at
  :data:`VELOCITY_BUFFER_MAX` samples, so a stream without sonar cannot grow memory forever.

Stamps are integer nanoseconds; the buffer is strictly increasing in stamp (the input checks of
:mod:`wiener_mapping.stream.inputs` reject duplicate and backward stamps).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Final

import numpy as np

from wiener_mapping.validation import as_choice

NS_PER_S: Final = 1_000_000_000

#: Accepted values of ``MapperConfig.velocity_integration``.
INTEGRATION_RULES: Final[tuple[str, ...]] = ('zero_order_hold', 'trapezoid')

#: Hard cap on buffered velocity samples, so a stream without sonar cannot grow memory forever.
VELOCITY_BUFFER_MAX: Final = 100_000

VelocityTuple = tuple[int, float, float]
"""A buffered velocity sample: ``(stamp_ns, vx, vy)`` in ns and m/s."""


class VelocityIntegrator:
    """The velocity buffer and the displacement of each step between two pairs.

    Args:
        rule: one of :data:`INTEGRATION_RULES`.
        max_samples: cap on buffered samples (the oldest is dropped beyond it).
        bridge_gap: sample interval (s) beyond which ``'zero_order_hold'`` bridges with the mean
            of the neighbours (``inf``: never).
    """

    def __init__(self, rule: str = 'zero_order_hold', max_samples: int = VELOCITY_BUFFER_MAX,
                 bridge_gap: float = math.inf) -> None:
        self.rule = as_choice(rule, 'velocity_integration', INTEGRATION_RULES)
        self._bridge = float(bridge_gap)
        self._trapezoid = rule == 'trapezoid'
        self._max = max_samples
        self._buffer: deque[VelocityTuple] = deque()
        #: ``(stamp_ns, density m²/s)`` of the buffered samples that carry extra noise.
        self._noise: deque[tuple[int, float]] = deque()
        #: Depth stamp of the last pair (ns), the start of the next step; None before the first.
        self.last_pair_ns: int | None = None

    def __len__(self) -> int:
        return len(self._buffer)

    def append(self, stamp_ns: int, vx: float, vy: float, variance: float = 0.0
               ) -> VelocityTuple:
        """Buffer one accepted sample (stamps strictly increasing) and return it as a tuple.

        ``variance`` (m²/s, per axis) is the sample's extra process-noise density while it
        holds (0: none beyond ``process_noise``)."""
        sample = (stamp_ns, vx, vy)
        buf = self._buffer
        buf.append(sample)
        if len(buf) > self._max:
            buf.popleft()
        if variance > 0.0:
            self._noise.append((stamp_ns, variance))
            if len(self._noise) > self._max:
                self._noise.popleft()
        return sample

    def last_sample(self) -> VelocityTuple | None:
        """The newest buffered sample (None when the buffer is empty)."""
        return self._buffer[-1] if self._buffer else None

    def noise_variance(self, t0: int, t1: int, cap: int) -> float:
        """``Σ_k q_k h_k`` (m²): the extra displacement variance over ``[t0, t1]`` (ns) of the
        samples stamped ≤ ``cap`` (module docstring; 0 without any)."""
        if not self._noise:
            return 0.0
        stamps = [s for s, _, _ in self._buffer if s <= cap]
        total = 0.0
        var_of = dict(self._noise)
        for k, stamp in enumerate(stamps):
            var = var_of.get(stamp)
            if var is None:
                continue
            start = t0 if k == 0 else max(stamp, t0)   # the first sample also holds before it
            end = stamps[k + 1] if k + 1 < len(stamps) else t1
            end = min(end, t1)
            if end > start:
                total += var * (end - start) / NS_PER_S
        return total

    def clear(self) -> None:
        """Forget every sample and the last pair (a reset)."""
        self._buffer.clear()
        self._noise.clear()
        self.last_pair_ns = None

    def step(self, t1: int, cap: int) -> tuple[np.ndarray, float, float]:
        """The step from the last pair to a pair at ``t1`` (ns), then trim the buffer.

        Args:
            t1: the pair's depth stamp (ns).
            cap: the pair's velocity stamp (ns); later samples are not used.

        Returns:
            ``(displacement (2,) m, dt s, longest velocity gap s)``; zeros for the first pair.
        """
        t0 = self.last_pair_ns
        if t0 is None:
            disp, dt, gap = np.zeros(2), 0.0, 0.0
        else:
            disp, gap = self.integrate(t0, t1, cap)
            dt = (t1 - t0) / NS_PER_S
        self.last_pair_ns = t1
        self.trim(t1)
        return disp, dt, gap

    def integrate(self, t0: int, t1: int, cap: int) -> tuple[np.ndarray, float]:
        """Integral of the velocity over ``[t0, t1]`` (ns) from the samples stamped ≤ ``cap``.

        Returns the displacement (m) and the longest interval without samples (s).
        """
        span = (t1 - t0) / NS_PER_S
        if self._trapezoid:
            return self._integrate_trapezoid(t0, span, cap)
        # Zero-order hold: each sample holds until the next (the first one also before it).
        # One pass over the buffer, which is strictly increasing in stamp (backward and
        # duplicate stamps are rejected) and usually holds a handful of samples: plain Python
        # beats numpy here. Times are seconds relative to t0 from integer ns, which keeps µs
        # precision at epoch-sized stamps.
        vx = vy = math.nan
        held = False            # a sample holds the velocity (vx, vy) from knot on
        edge = 0.0              # last sample at or before t0 (else t0), then the last inner one
        sampled = False         # edge is a sample's time (not t0)
        knot = 0.0
        dx = dy = 0.0
        gap = -math.inf         # longest interval between edges: lo, inner samples, hi
        hi = span               # first sample at or after t1 (else t1)
        hvx = hvy = math.nan    # its velocity
        bridge = self._bridge
        for stamp, svx, svy in self._buffer:
            if stamp > cap:
                break
            t = (stamp - t0) / NS_PER_S
            if t <= 0.0:
                edge, vx, vy, held, sampled = t, svx, svy, True, True
                continue
            if not held:        # no sample before t0: the first one holds from t0 on
                vx, vy, held = svx, svy, True
            if t >= span:
                hi, hvx, hvy = t, svx, svy
                break
            if t - edge > gap:
                gap = t - edge
            h = t - knot
            if sampled and t - edge > bridge:     # a real gap: the neighbours' mean
                dx += h * 0.5 * (vx + svx)
                dy += h * 0.5 * (vy + svy)
            else:
                dx += h * vx
                dy += h * vy
            edge, sampled = t, True
            knot = t
            vx, vy = svx, svy
        if not held:
            return np.zeros(2), span
        if hi - edge > gap:
            gap = hi - edge
        h = span - knot
        if sampled and math.isfinite(hvx) and hi - edge > bridge:
            return np.array([dx + h * 0.5 * (vx + hvx), dy + h * 0.5 * (vy + hvy)]), gap
        return np.array([dx + h * vx, dy + h * vy]), gap

    def _integrate_trapezoid(self, t0: int, span: float, cap: int) -> tuple[np.ndarray, float]:
        """:meth:`integrate` with the ``'trapezoid'`` rule (``span`` = ``t1 - t0`` in s)."""
        buf = [s for s in self._buffer if s[0] <= cap]
        if not buf:
            return np.zeros(2), span
        ts = [(s[0] - t0) / NS_PER_S for s in buf]
        first = 0                       # first sample after t0
        while first < len(ts) and ts[first] <= 0.0:
            first += 1
        stop = first                    # first sample at or after t1
        while stop < len(ts) and ts[stop] < span:
            stop += 1
        inner = ts[first:stop]
        lo = ts[first - 1] if first else 0.0
        hi = ts[stop] if stop < len(ts) else span
        edges = [lo, *inner, hi]
        gap = max(b - a for a, b in zip(edges[:-1], edges[1:]))
        arr = np.array(buf, dtype=float)
        tsa = np.array(ts)
        knots = np.array([0.0, *inner, span])
        h = np.diff(knots)
        vx = np.interp(knots, tsa, arr[:, 1])
        vy = np.interp(knots, tsa, arr[:, 2])
        disp = np.array([0.5 * np.dot(vx[:-1] + vx[1:], h),
                         0.5 * np.dot(vy[:-1] + vy[1:], h)])
        return disp, gap

    def trim(self, t1: int) -> None:
        """Drop samples older than the last one at or before ``t1`` (ns)."""
        # Keep the last sample at or before t1: it brackets the start of the next interval.
        buf = self._buffer
        while len(buf) >= 2 and buf[1][0] <= t1:
            buf.popleft()
        noise = self._noise
        while noise and buf and noise[0][0] < buf[0][0]:
            noise.popleft()


__all__ = ['INTEGRATION_RULES', 'NS_PER_S', 'VELOCITY_BUFFER_MAX', 'VelocityIntegrator']

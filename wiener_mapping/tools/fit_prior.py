"""``wiener-mapping fit-prior BAG``: the seabed prior of a survey from its bag (docs/real_seabed.md §9).

The depths at their dead-reckoned positions (the initial position of the parameters plus the
velocity integrated as the mapper integrates it: ``velocity_integration`` and the bridging of
gaps longer than ``max_velocity_gap``, :mod:`wiener_mapping.stream.integration`) go to
:func:`~wiener_mapping.models.prior_fit.fit_prior`; the result is printed as the YAML lines
of ``config/real_seabed.yaml`` it estimates (``seabed_length_scale``, ``seabed_relief_std``,
``seabed_mean_depth``). Depths outside the sonar's valid interval are dropped, and so are
spikes: depths farther than ``SPIKE_SIGMAS`` robust standard deviations (1.4826 × the median
absolute deviation), and ``SPIKE_MIN`` m, from the running median of ``SPIKE_WINDOW`` depths
along the track.
"""

from __future__ import annotations

import math
from os import PathLike

import numpy as np
from scipy.ndimage import median_filter

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.prior_fit import PriorFit, fit_prior
from wiener_mapping.stream.integration import NS_PER_S, VelocityIntegrator

#: Running-median window (depths) and threshold (robust standard deviations) of the spikes;
#: a depth within ``SPIKE_MIN`` m of the running median is never one (a smooth, noiseless
#: profile has a robust deviation near zero).
SPIKE_WINDOW = 9
SPIKE_SIGMAS = 5.0
SPIKE_MIN = 0.5


def dead_reckoned_depths(velocity: np.ndarray, depth: np.ndarray,
                         start: object = (0.0, 0.0), *, rule: str = 'zero_order_hold',
                         bridge_gap: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """Dead-reckoned positions ``(n, 2)`` (m) of the depths and the depths kept (m).

    The velocity is integrated by the mapper's own
    :class:`~wiener_mapping.stream.integration.VelocityIntegrator` (its ``rule`` and its
    bridging of intervals longer than ``bridge_gap`` s), one step per depth, the samples
    offered in stamp order as the mapper sees them.

    Args:
        velocity: ``(m, 3)`` rows ``(stamp s, vx, vy m/s)``, map frame.
        depth: ``(n, 2)`` rows ``(stamp s, depth m)`` of the valid ranges.
        start: the position (m) at the first velocity stamp.
        rule: ``velocity_integration``, one of
            :data:`~wiener_mapping.stream.integration.INTEGRATION_RULES`.
        bridge_gap: ``max_velocity_gap`` (s).

    Velocity rows that are not finite or repeat a stamp (the mapper rejects both), depths
    outside the velocity's time span and spikes (module docstring) are dropped.
    """
    v = np.asarray(velocity, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or d.ndim != 2 or d.shape[1] != 2:
        msg = (f'velocity: expected rows (stamp, vx, vy), depth rows (stamp, depth); got '
               f'shapes {v.shape} and {d.shape}')
        raise ValidationError(msg)
    v = v[np.all(np.isfinite(v), axis=1)]
    v_ns = np.round(v[:, 0] * NS_PER_S).astype(np.int64)
    order = np.argsort(v_ns, kind='stable')
    v, v_ns = v[order], v_ns[order]
    first = np.concatenate(([True], np.diff(v_ns) > 0))     # the first of a repeated stamp
    v, v_ns = v[first], v_ns[first]
    if v.shape[0] < 2:
        msg = f'velocity: expected at least 2 finite samples with distinct stamps, got {v.shape[0]}'
        raise ValidationError(msg)
    d = d[np.argsort(d[:, 0], kind='stable')]
    d_ns = np.round(d[:, 0] * NS_PER_S).astype(np.int64)
    inside = (d_ns >= v_ns[0]) & (d_ns <= v_ns[-1]) & np.isfinite(d[:, 1])
    d, d_ns = d[inside], d_ns[inside]
    integ = VelocityIntegrator(rule, bridge_gap=bridge_gap)
    integ.append(int(v_ns[0]), float(v[0, 1]), float(v[0, 2]))
    integ.step(int(v_ns[0]), int(v_ns[0]))       # the start: the first velocity stamp
    # each depth is paired with the first sample at or after it (the one that closes the
    # interval it falls in); every sample up to that one is appended before the step, so
    # the buffer, trimmed at each step, holds only the samples of the interval
    nxt = np.searchsorted(v_ns, d_ns, side='left')
    pos = np.empty((d.shape[0], 2))
    here = np.asarray(start, dtype=np.float64).reshape(2).copy()
    appended = 1
    for i, (t, k) in enumerate(zip(d_ns.tolist(), nxt.tolist())):
        while appended <= k:
            integ.append(int(v_ns[appended]), float(v[appended, 1]), float(v[appended, 2]))
            appended += 1
        disp, _, _ = integ.step(t, int(v_ns[k]))
        here += disp
        pos[i] = here
    y = d[:, 1]
    if y.size >= SPIKE_WINDOW:
        res = y - median_filter(y, size=SPIKE_WINDOW, mode='nearest')
        scale = 1.4826 * float(np.median(np.abs(res - np.median(res))))
        keep = np.abs(res) <= max(SPIKE_SIGMAS * scale, SPIKE_MIN)
        pos, y = pos[keep], y[keep]
    return pos, y


def fit_bag(bag: str | PathLike[str], params_file: str | PathLike[str] | None = None,
            *, length_range: tuple[float, float] = (2.0, 40.0),
            max_samples: int = 3000) -> tuple[PriorFit, int]:
    """The prior of the bag's seabed (module docstring) and the depths it was fitted to.

    The topics, the initial position, the kernel and the map bounds (the basis box when set)
    come from the parameters file (the node's defaults without one)."""
    from wiener_mapping.io.params_file import load_node_settings
    from wiener_mapping.tools.offline import survey_samples

    settings, _ = load_node_settings(params_file)
    vel, dep = survey_samples(bag, settings.velocity_topic, settings.depth_topic)
    v = np.array([(s.stamp_ns * 1e-9, s.vx, s.vy) for s in vel], dtype=np.float64).reshape(-1, 3)
    d = np.array([(s.stamp_ns * 1e-9, s.range) for s in dep
                  if s.min_range <= s.range <= s.max_range], dtype=np.float64).reshape(-1, 2)
    cfg = settings.mapper
    pos, y = dead_reckoned_depths(v, d, np.asarray(cfg.initial_position, dtype=float),
                                  rule=cfg.velocity_integration,
                                  bridge_gap=cfg.max_velocity_gap)
    bounds = getattr(cfg, 'map_bounds', None)
    if bounds is not None and len(bounds) != 4:
        bounds = None
    fit = fit_prior(pos, y, bounds=bounds, kernel=cfg.seabed_kernel,
                    length_range=length_range, max_samples=max_samples)
    return fit, int(y.size)


def yaml_lines(fit: PriorFit, depths: int) -> str:
    """The parameters' lines to paste into ``config/real_seabed.yaml``, with what they rest on."""
    return (f'# fit-prior: maximum marginal likelihood over {fit.samples} of {depths} depths '
            f'at dead-reckoned positions,\n# {fit.kernel} basis of {fit.terms} terms; noise std '
            f'{fit.noise_std:.3g} m, log likelihood {fit.log_likelihood:.1f}\n'
            f'seabed_length_scale: {fit.length_scale:.3g}\n'
            f'seabed_relief_std: {fit.relief_std:.3g}\n'
            f'seabed_mean_depth: {fit.mean_depth:.4g}\n')

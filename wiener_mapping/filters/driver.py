"""Run an online filter over a record, or over a batch of records, step by step.

One driver for every filter (:mod:`wiener_mapping.filters`): for each step ``t`` it calls
``predict(displacement_t, dt_t)`` then ``update(depth_t, variance_t)``, and keeps the Gaussian
summary at the requested steps. A run can be continued from the returned state (e.g. with depths
synthesized block by block).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.base import FilterPrior, Gaussian, OnlineFilter
from wiener_mapping.record import Record


@dataclass(frozen=True, eq=False)
class RunResult:
    """Output of :func:`run` (``...`` = the state's batch axes).

    Attributes:
        state: the state after the last step.
        summary: its Gaussian summary.
        steps: ``(S,)`` step indices (0-based, of this call's inputs) of the recorded summaries.
        theta: ``(S, ..., K)`` θ̂ after those steps (m).
        position: ``(S, ..., 2)`` position means after those steps (m).
        seconds: wall time of the filter's predict/update calls (s).
    """

    state: Any
    summary: Gaussian
    steps: np.ndarray = field(repr=False)
    theta: np.ndarray = field(repr=False)
    position: np.ndarray = field(repr=False)
    seconds: float = 0.0


def run(filt: OnlineFilter, state: Any, displacements: object, dts: object, depths: object,
        variances: object | None = None, *, record_steps: Iterable[int] | None = None) -> RunResult:
    """Filter ``T`` steps from ``state``.

    Args:
        filt: the filter.
        state: its state before the first step (e.g. ``filt.initial(prior, batch_shape)``).
        displacements: ``(T, 2)`` (shared by the runs) or ``(T, ..., 2)`` metres.
        dts: ``(T,)`` or ``(T, ...)`` step lengths in seconds.
        depths: ``(T, ...)`` depths in metres (one per run).
        variances: None (the filter's σv²), ``(T,)`` or ``(T, ...)`` in m².
        record_steps: increasing step indices whose summaries to keep (default: the last step).
    """
    y = np.asarray(depths, dtype=float)
    if y.ndim == 0 or y.shape[0] == 0:
        msg = f'depths: expected shape (T, ...) with T ≥ 1, got {y.shape}'
        raise ValidationError(msg)
    t1 = y.shape[0]
    disp = np.asarray(displacements, dtype=float)
    dt = np.asarray(dts, dtype=float)
    var = None if variances is None else np.asarray(variances, dtype=float)
    for name, arr in (('displacements', disp), ('dts', dt), ('variances', var)):
        if arr is not None and (arr.ndim == 0 or arr.shape[0] != t1):
            msg = f'{name}: expected {t1} steps (the length of depths), got shape {arr.shape}'
            raise ValidationError(msg)
    steps = np.array([t1 - 1] if record_steps is None else list(record_steps), dtype=int)
    if steps.size and (steps[0] < 0 or steps[-1] >= t1 or np.any(np.diff(steps) <= 0)):
        msg = f'record_steps: expected increasing indices in [0, {t1 - 1}], got {steps.tolist()}'
        raise ValidationError(msg)
    thetas: list[np.ndarray] = []
    positions: list[np.ndarray] = []
    slot = 0
    busy = 0.0
    for t in range(t1):
        t0 = time.perf_counter()
        state = filt.predict(state, disp[t], dt[t])
        state, _ = filt.update(state, y[t], None if var is None else var[t])
        busy += time.perf_counter() - t0
        if slot < steps.size and steps[slot] == t:
            g = filt.summary(state)
            thetas.append(g.theta)
            positions.append(g.position)
            slot += 1
    g = filt.summary(state)
    k = g.theta.shape[-1]
    bs = g.position.shape[:-1]
    theta = np.stack(thetas) if thetas else np.empty((0, *bs, k))
    position = np.stack(positions) if positions else np.empty((0, *bs, 2))
    return RunResult(state, g, steps, theta, position, busy)


def stack_records(record: Record | Sequence[Record]) -> tuple[dict[str, np.ndarray], bool]:
    """The arrays of one record, or of equally long records stacked on axis 1 (runs); and
    whether a sequence was given."""
    if isinstance(record, Record):
        recs, batched = [record], False
    else:
        try:
            recs = list(record)
        except TypeError:
            msg = f'record: expected a Record or a sequence of Records, got {type(record).__name__}'
            raise ValidationError(msg) from None
        if not recs:
            msg = 'record: the sequence of records is empty'
            raise ValidationError(msg)
        batched = True
    for i, r in enumerate(recs):
        if not isinstance(r, Record):
            msg = f'record[{i}]: expected a Record, got {type(r).__name__}'
            raise ValidationError(msg)
        if len(r) != len(recs[0]):
            msg = f'record[{i}]: has {len(r)} steps, record[0] has {len(recs[0])}'
            raise ValidationError(msg)
    if not batched:
        r = recs[0]
        return {'displacements': r.displacements, 'dts': r.dts, 'depths': r.depths,
                'variances': r.variances}, False
    return {'displacements': np.stack([r.displacements for r in recs], axis=1),
            'dts': np.stack([r.dts for r in recs], axis=1),
            'depths': np.stack([r.depths for r in recs], axis=1),
            'variances': np.stack([r.variances for r in recs], axis=1)}, True


def run_records(filt: OnlineFilter, prior: FilterPrior, record: Record | Sequence[Record], *,
                record_every: int | None = None, **initial: Any) -> RunResult:
    """Filter a record, or equally long records as one batch (leading axis R on the outputs),
    from ``filt.initial(prior, batch_shape, **initial)`` (``rng=`` for a particle filter).

    ``record_every = k`` keeps the summary after steps ``k−1, 2k−1, …`` and the last one;
    default: the last step only.
    """
    arrays, batched = stack_records(record)
    t1 = arrays['depths'].shape[0]
    bs = (arrays['depths'].shape[1],) if batched else ()
    state = filt.initial(prior, bs, **initial)
    if record_every is None:
        steps = [t1 - 1]
    else:
        if int(record_every) != record_every or record_every < 1:
            msg = f'record_every: expected an integer ≥ 1, got {record_every!r}'
            raise ValidationError(msg)
        steps = list(range(int(record_every) - 1, t1, int(record_every)))
        if not steps or steps[-1] != t1 - 1:
            steps.append(t1 - 1)
    return run(filt, state, arrays['displacements'], arrays['dts'], arrays['depths'],
               arrays['variances'], record_steps=steps)

"""Random streams of the particle filters, kept as values inside their states (one per run).

A particle filter's state holds, for every run of its batch, the state of that run's bit
generator (``numpy.random.Generator.bit_generator.state``, a plain dict). An update restores
scratch generators from these dicts, draws, and stores the advanced dicts in the new state, so

* a state replays deterministically (updating the same state twice gives the same result);
* a run draws the same numbers whether it runs alone or in a batch;
* undoing an update is keeping the previous state.

The scratch generators are per thread, so concurrent updates in different threads never share
one.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from wiener_mapping.errors import ValidationError

_local = threading.local()


def _seeded(value: object, name: str) -> dict[str, Any]:
    """The bit-generator state of a seed (``default_rng(seed)``) or of a Generator (not advanced)."""
    if isinstance(value, np.random.Generator):
        return value.bit_generator.state
    if value is not None and not isinstance(value, (bool, np.bool_)):   # a bool is no seed
        try:
            return np.random.default_rng(value).bit_generator.state  # type: ignore[arg-type]
        except (TypeError, ValueError):
            pass
    msg = f'{name}: expected a non-negative integer seed or a numpy.random.Generator, got {value!r}'
    raise ValidationError(msg)


def initial_streams(rng: object, batch_shape: tuple[int, ...], seed: int) -> np.ndarray:
    """Per-run generator states ``(*batch_shape)`` (an object array of dicts).

    Args:
        rng: None — the filter's ``seed``: ``default_rng(seed)`` for one run, and
            ``default_rng([seed, i])`` for the run of flat index ``i`` of a batch; an integer
            seed (the same rule); a ``numpy.random.Generator`` (one run; its state is copied,
            the generator is not advanced); or an array-like of ``batch_shape`` holding one
            seed or Generator per run.
        batch_shape: the batch shape of the state.
        seed: the filter's default seed.
    """
    out = np.empty(batch_shape, dtype=object)
    flat = out.reshape(-1)
    base: object = seed if rng is None else rng
    if isinstance(base, (int, np.integer)) and not isinstance(base, (bool, np.bool_)):
        if int(base) < 0:
            msg = f'rng: expected a non-negative seed, got {base}'
            raise ValidationError(msg)
        for i in range(flat.shape[0]):
            flat[i] = _seeded(int(base) if not batch_shape else [int(base), i], 'rng')
        return out
    if isinstance(base, np.random.Generator):
        if batch_shape:
            msg = (f'rng: one Generator cannot seed a batch of shape {batch_shape}; give one '
                   'per run (or an integer seed)')
            raise ValidationError(msg)
        flat[0] = base.bit_generator.state
        return out
    try:
        items = np.asarray(base, dtype=object)
    except (TypeError, ValueError):
        items = np.empty(0, dtype=object)
    if items.shape != batch_shape and items.shape != (flat.shape[0],):
        msg = (f'rng: expected None, a seed, a Generator, or one seed or Generator per run '
               f'(batch shape {batch_shape}), got {type(base).__name__} of shape {items.shape}')
        raise ValidationError(msg)
    for i, value in enumerate(items.reshape(-1)):
        flat[i] = _seeded(value, f'rng[{i}]')
    return out


def generators(states: np.ndarray) -> list[np.random.Generator]:
    """Scratch generators of this thread set to ``states`` (flat order of the batch)."""
    flat = states.reshape(-1)
    pool: dict[str, list[np.random.Generator]] = getattr(_local, 'pool', None) or {}
    _local.pool = pool
    used: dict[str, int] = {}
    out = []
    for st in flat:
        kind = st['bit_generator']
        gens = pool.setdefault(kind, [])
        k = used.get(kind, 0)
        if k == len(gens):
            gens.append(np.random.Generator(getattr(np.random, kind)()))
        g = gens[k]
        used[kind] = k + 1
        g.bit_generator.state = st
        out.append(g)
    return out


def snapshot(gens: list[np.random.Generator], batch_shape: tuple[int, ...]) -> np.ndarray:
    """The states of ``gens`` as a read-only object array of ``batch_shape``."""
    out = np.empty(batch_shape, dtype=object)
    flat = out.reshape(-1)
    for i, g in enumerate(gens):
        flat[i] = g.bit_generator.state          # a new dict at every call
    out.flags.writeable = False
    return out

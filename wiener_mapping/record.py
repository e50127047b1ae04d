"""A survey record: displacements, step lengths and depths, the input of every estimator.

Convention (docs/model.md §1, §3): ``displacements[t]`` is the vehicle displacement (metres, map frame)
accumulated *before* depth ``depths[t]`` was measured, over ``dts[t]`` seconds; the first entry is
normally zero, so that the x₀ prior applies to the first measurement. With ``A = I`` the state
evolves as ``x_t = x_{t-1} + displacements[t] + w_t``, ``w_t ~ N(0, Q·dts[t])``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_float_array


@dataclass(frozen=True)
class Record:
    """A validated survey record of ``T + 1`` (displacement, depth) pairs.

    Attributes:
        displacements: ``(T+1, 2)`` metres.
        dts: ``(T+1,)`` seconds, non-negative.
        depths: ``(T+1,)`` metres.
        variances: ``(T+1,)`` measurement-noise variances σv² in m², positive.
    """

    displacements: np.ndarray
    dts: np.ndarray
    depths: np.ndarray
    variances: np.ndarray

    @classmethod
    def create(cls, displacements: object, dts: object, depths: object,
               variances: object) -> Record:
        """Validate and build a record; ``dts`` and ``variances`` may be scalars."""
        y = as_float_array(depths, 'depths', shape=(None,))
        n = y.shape[0]
        d = as_float_array(displacements, 'displacements', shape=(n, 2))
        dt = np.broadcast_to(as_float_array(dts, 'dts', ndim=None), (n,)).astype(float)
        if dt.ndim != 1 or np.any(dt < 0):
            msg = 'dts: step lengths must be non-negative seconds'
            raise ValidationError(msg)
        var = np.broadcast_to(as_float_array(variances, 'variances', ndim=None), (n,)).astype(float)
        if np.any(var <= 0):
            idx = int(np.flatnonzero(var <= 0)[0])
            msg = f'variances: measurement variance {idx} is {var[idx]}; it must be positive'
            raise ValidationError(msg)
        return cls(d, dt, y, var)

    def __len__(self) -> int:
        return int(self.depths.shape[0])

    @property
    def times(self) -> np.ndarray:
        """``(T+1,)`` elapsed time τ_t = Σ_{s≤t} dts[s] in seconds."""
        return np.cumsum(self.dts)

    def dead_reckoning(self, x0: np.ndarray) -> np.ndarray:
        """``(T+1, 2)`` dead-reckoned positions ``x0 + Σ_{s≤t} displacements[s]``."""
        return x0 + np.cumsum(self.displacements, axis=0)


@dataclass(frozen=True)
class Soundings:
    """The depths of a record by beam: a multibeam ping gives one sample several depths.

    Beam ``i`` belongs to record sample ``samples[i]`` and was measured at the position
    ``x_t + offsets[i]`` (``t = samples[i]``), i.e. ``y_i = h(x_t + o_i) + v_i``,
    ``v_i ~ N(0, variances[i])`` (docs/refinement.md §11). A single-beam record is the case
    of one beam per sample with offset 0 (:meth:`of_record`).

    Attributes:
        samples: ``(n,)`` record sample of each beam, non-decreasing, every sample present.
        depths: ``(n,)`` metres.
        variances: ``(n,)`` m², positive.
        offsets: ``(n, 2)`` metres, map frame, from the vehicle's position to the beam's
            footprint.
    """

    samples: np.ndarray
    depths: np.ndarray
    variances: np.ndarray
    offsets: np.ndarray

    @classmethod
    def create(cls, samples: object, depths: object, variances: object, offsets: object,
               n_samples: int) -> Soundings:
        """Validate and build the soundings of a record of ``n_samples`` samples."""
        s = np.asarray(samples)
        if s.ndim != 1 or not np.issubdtype(s.dtype, np.integer):
            msg = 'samples: expected a 1-D integer array of record sample indices'
            raise ValidationError(msg)
        n = s.shape[0]
        y = as_float_array(depths, 'depths', shape=(n,))
        r = as_float_array(variances, 'variances', shape=(n,))
        o = as_float_array(offsets, 'offsets', shape=(n, 2))
        if np.any(r <= 0):
            idx = int(np.flatnonzero(r <= 0)[0])
            msg = f'variances: beam variance {idx} is {r[idx]}; it must be positive'
            raise ValidationError(msg)
        s = s.astype(np.int64)
        present = np.bincount(s[(s >= 0) & (s < n_samples)], minlength=n_samples) > 0 \
            if n_samples > 0 else np.zeros(0, bool)
        if n and (np.any(np.diff(s) < 0) or s[0] < 0 or s[-1] >= n_samples) \
                or not np.all(present):
            msg = (f'samples: expected non-decreasing indices 0 … {n_samples - 1} with every '
                   'sample holding at least one beam')
            raise ValidationError(msg)
        return cls(s, y, r, o)

    @classmethod
    def of_record(cls, record: Record) -> Soundings:
        """One beam per sample at offset 0: the record's own depths."""
        n = len(record)
        return cls(np.arange(n), record.depths, record.variances, np.zeros((n, 2)))

    def __len__(self) -> int:
        return int(self.depths.shape[0])

    @property
    def single(self) -> bool:
        """Whether every sample holds exactly one beam (beam ``i`` is sample ``i``)."""
        return bool(self.samples.shape[0] == 0 or (self.samples[-1] == len(self) - 1
                                                   and np.all(np.diff(self.samples) == 1)))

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

"""Error measures used by the demo, the benchmarks and the tests (docs/model.md §6, §7)."""

from __future__ import annotations

import numpy as np

from wiener_mapping.models.fourier import FourierBasis


def theta_error(theta_true: np.ndarray, theta_est: np.ndarray) -> np.ndarray:
    """Squared parameter error ``‖θ - θ̂‖²`` over the last axis (the thesis's accuracy measure)."""
    return np.sum((np.asarray(theta_est) - np.asarray(theta_true)) ** 2, axis=-1)


def wrap_to_lattice(error: np.ndarray, basis: FourierBasis) -> np.ndarray:
    """Position errors ``(..., 2)`` reduced modulo the seabed's period lattice (docs/model.md §7).

    A Fourier seabed is periodic; a position that slipped by a whole period fits the depths
    equally well, so errors are folded into ``[-L/2, L/2)`` per axis where the period ``L`` is
    finite (the thesis preset repeats every 10 m in x and 6 m in y).
    """
    err = np.array(error, dtype=float)
    for axis, period in enumerate(basis.periods):
        if np.isfinite(period):
            err[..., axis] = (err[..., axis] + 0.5 * period) % period - 0.5 * period
    return err


def position_rmse(true: np.ndarray, est: np.ndarray, basis: FourierBasis | None = None) -> float:
    """Root-mean-square planar position error in metres, modulo the lattice when ``basis`` is given."""
    err = np.asarray(est, dtype=float) - np.asarray(true, dtype=float)
    if basis is not None:
        err = wrap_to_lattice(err, basis)
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=-1))))

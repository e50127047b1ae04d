"""Error measures against ground truth, used by the demo, the offline report, the benchmarks and the
tests (docs/model.md §6, §7)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wiener_mapping.models.base import MapModel

#: χ²₂ quantile at 0.9973, the probability of 3σ: a consistent filter has this share of poses
#: with NEES below it.
CHI2_2_3SIGMA = 11.829


def theta_error(theta_true: np.ndarray, theta_est: np.ndarray) -> np.ndarray:
    """Squared parameter error ``‖θ - θ̂‖²`` over the last axis (the thesis's accuracy measure)."""
    return np.sum((np.asarray(theta_est) - np.asarray(theta_true)) ** 2, axis=-1)


def wrap_to_lattice(error: np.ndarray, basis: MapModel) -> np.ndarray:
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


def position_rmse(true: np.ndarray, est: np.ndarray, basis: MapModel | None = None) -> float:
    """Root-mean-square planar position error in metres, modulo the lattice when ``basis`` is given."""
    err = np.asarray(est, dtype=float) - np.asarray(true, dtype=float)
    if basis is not None:
        err = wrap_to_lattice(err, basis)
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=-1))))


@dataclass(frozen=True, eq=False)
class TrackErrors:
    """Errors of an estimated track against ground truth (see :func:`track_errors`).

    Attributes:
        inside: ``(n,)`` estimates whose stamp lies within the ground truth's time span (the
            only ones compared).
        error: ``(m, 2)`` estimate minus truth, metres, for the compared estimates.
        wrapped: ``(m, 2)`` the same modulo the map's period lattice (equal to ``error`` for an
            aperiodic map or without a model).
        nees: ``(m,)`` normalized estimation error squared ``eᵀP⁻¹e`` of the wrapped error, when
            covariances were given (χ²₂ for a consistent filter), else None.
    """

    inside: np.ndarray
    error: np.ndarray
    wrapped: np.ndarray
    nees: np.ndarray | None

    def rmse(self, wrapped: bool = False) -> float:
        """Root-mean-square planar error (m), plain or modulo the lattice (NaN if empty)."""
        e = self.wrapped if wrapped else self.error
        return float(np.sqrt(np.mean(np.sum(e ** 2, axis=-1)))) if e.size else math.nan

    def final(self, wrapped: bool = False) -> float:
        """Planar error of the last compared estimate (m; NaN if none)."""
        e = self.wrapped if wrapped else self.error
        return float(np.hypot(*e[-1])) if e.size else math.nan


def track_errors(stamps_ns: np.ndarray, positions: np.ndarray, truth_stamps_ns: np.ndarray,
                 truth_positions: np.ndarray, *, model: MapModel | None = None,
                 covariances: np.ndarray | None = None) -> TrackErrors:
    """Position errors of a track against a ground-truth track: the one definition used by the
    demo, the offline report and the benches.

    The true position at an estimate's stamp is the linear interpolation of the ground-truth
    track (what a sonar pinging between the simulator's ticks sees); estimates outside the
    truth's time span are not compared.

    Args:
        stamps_ns: ``(n,)`` estimate stamps (ns).
        positions: ``(n, 2)`` estimated positions (m).
        truth_stamps_ns: ``(k,)`` ground-truth stamps (ns).
        truth_positions: ``(k, 2)`` true positions (m).
        model: the map model, for errors modulo its period lattice (docs/model.md §7).
        covariances: ``(n, 2, 2)`` the estimates' covariances (m²), for the NEES.
    """
    ts = np.asarray(truth_stamps_ns, dtype=np.int64)
    order = np.argsort(ts, kind='stable')
    ts = ts[order]
    truth = np.asarray(truth_positions, dtype=float).reshape(-1, 2)[order]
    st = np.asarray(stamps_ns, dtype=np.int64)
    xy = np.asarray(positions, dtype=float).reshape(-1, 2)
    inside = (st >= ts[0]) & (st <= ts[-1]) if ts.size else np.zeros(st.shape, dtype=bool)
    rel = (st[inside] - ts[0]).astype(float) if ts.size else np.zeros(0)
    trel = (ts - ts[0]).astype(float) if ts.size else np.zeros(0)
    truth_at = np.stack([np.interp(rel, trel, truth[:, k]) for k in range(2)], axis=-1)
    err = xy[inside] - truth_at
    wrapped = wrap_to_lattice(err, model) if model is not None else err
    nees = None
    if covariances is not None:
        cov = np.asarray(covariances, dtype=float)[inside]
        nees = np.einsum('ni,ni->n', wrapped, np.linalg.solve(cov, wrapped[:, :, None])[:, :, 0])
    return TrackErrors(inside, err, wrapped, nees)

"""Multi-point measurement updates: the B depths of one multibeam ping (docs/multibeam.md).

A ping measures ``y_i = h_θ(x + o_i) + v_i`` for ``i = 1..B`` at offsets ``o_i`` (metres, map
frame: the beam footprints relative to the vehicle, already rotated by its heading). Every
filter of the registry has :meth:`update_points`; :class:`SequentialPoints` gives the generic
one, and the joint filter overrides it with one vector update
(:meth:`wiener_mapping.filters.joint.JointFilter.update_points`).

**Sequential updates.** For each beam in turn the state is moved by ``o_i`` (a time update with
``dt = 0``, which adds no noise in any filter), updated with ``y_i`` and moved back. The state
after each beam carries what that beam taught about x and θ, so the correlation of the beams
through the shared x enters through the state, exactly for a linear-Gaussian model and to the
filter's own approximation otherwise. It costs B scalar updates.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.base import UpdateInfo


class PingErrors(NamedTuple):
    """Error sources of a ping that act through the seabed's slope (docs/multibeam.md §4).

    With independent standard normal sources ξ, beam i's true footprint is ``o_i + U_i ξ`` and
    its reported depth is off by ``a_i ξ``, so its residual is ``(a_i + g_iᵀU_i) ξ`` with
    ``g_i`` the seabed gradient at the footprint. Sources of one beam only (range, pointing)
    add to that beam's variance; sources shared by the beams (heading, vehicle depth) couple
    them.

    Attributes:
        beam_depth: ``(..., B, k)`` ``a`` of the per-beam sources (m).
        beam_offset: ``(..., B, 2, k)`` ``U`` of the per-beam sources (m).
        shared_depth: ``(..., B, s)`` ``a`` of the shared sources (m).
        shared_offset: ``(..., B, 2, s)`` ``U`` of the shared sources (m).
    """

    beam_depth: np.ndarray
    beam_offset: np.ndarray
    shared_depth: np.ndarray
    shared_offset: np.ndarray


def error_covariance(errors: PingErrors | None, g: np.ndarray
                     ) -> tuple[np.ndarray | float, np.ndarray | None]:
    """``(diagonal (..., B), dense (..., B, B) or None)``: the covariance the error sources add
    to the residuals, for seabed gradients ``g`` ``(..., B, 2)`` at the footprints."""
    if errors is None:
        return 0.0, None
    e_beam = errors.beam_depth + np.einsum('...bd,...bdk->...bk', g, errors.beam_offset)
    diag = np.einsum('...bk,...bk->...b', e_beam, e_beam)
    if errors.shared_depth.shape[-1] == 0:
        return diag, None
    e_shared = errors.shared_depth + np.einsum('...bd,...bdk->...bk', g, errors.shared_offset)
    return diag, e_shared @ np.swapaxes(e_shared, -1, -2)


def check_errors(errors: object, b: int) -> PingErrors | None:
    """``errors`` as a :class:`PingErrors` of B beams with finite float arrays (None: none)."""
    if errors is None:
        return None
    if not isinstance(errors, PingErrors):
        msg = f'errors: expected a PingErrors or None, got {type(errors).__name__}'
        raise ValidationError(msg)
    out = []
    for name, arr, nd in (('beam_depth', errors.beam_depth, 2),
                          ('beam_offset', errors.beam_offset, 3),
                          ('shared_depth', errors.shared_depth, 2),
                          ('shared_offset', errors.shared_offset, 3)):
        a = np.asarray(arr, dtype=np.float64)
        if a.ndim < nd or a.shape[-nd] != b or (nd == 3 and a.shape[-2] != 2):
            msg = f'errors.{name}: expected {b} beams, got shape {a.shape}'
            raise ValidationError(msg)
        if not np.isfinite(a).all():
            msg = f'errors.{name}: expected finite values'
            raise ValidationError(msg)
        out.append(a)
    if out[0].shape[-1] != out[1].shape[-1] or out[2].shape[-1] != out[3].shape[-1]:
        msg = 'errors: the depth and offset factors differ in their number of sources'
        raise ValidationError(msg)
    return PingErrors(*out)


def check_points(depths: object, offsets: object, variances: object | None, default: float,
                 batch_shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The checked arrays of a ping: depths ``(*batch, B)`` m, offsets ``(*batch, B, 2)`` m and
    variances ``(*batch, B)`` m² (``default`` where None), all finite, variances positive.

    Raises:
        ValidationError: a wrong shape or a non-finite or non-positive value, named.
    """
    try:
        y = np.asarray(depths, dtype=np.float64)
        o = np.asarray(offsets, dtype=np.float64)
    except (TypeError, ValueError):
        msg = 'depths, offsets: expected numeric arrays of shapes (..., B) and (..., B, 2)'
        raise ValidationError(msg) from None
    if y.ndim < 1 or y.shape[:-1] not in ((), batch_shape) or y.shape[-1] < 1:
        msg = f'depths: expected shape {(*batch_shape, "B")} (B >= 1), got {y.shape}'
        raise ValidationError(msg)
    b = y.shape[-1]
    y = np.broadcast_to(y, (*batch_shape, b))
    if o.shape[-2:] != (b, 2) or o.shape[:-2] not in ((), batch_shape):
        msg = f'offsets: expected shape {(*batch_shape, b, 2)}, got {o.shape}'
        raise ValidationError(msg)
    o = np.broadcast_to(o, (*batch_shape, b, 2))
    if variances is None:
        r = np.full((*batch_shape, b), float(default))
    else:
        r = np.asarray(variances, dtype=np.float64)
        if r.ndim == 0:
            r = np.full((*batch_shape, b), float(r))
        if r.shape[-1:] != (b,) or r.shape[:-1] not in ((), batch_shape):
            msg = f'variances: expected shape {(*batch_shape, b)}, got {r.shape}'
            raise ValidationError(msg)
        r = np.broadcast_to(r, (*batch_shape, b))
    if not np.isfinite(y).all():
        msg = 'depths: expected finite values'
        raise ValidationError(msg)
    if not np.isfinite(o).all():
        msg = 'offsets: expected finite values'
        raise ValidationError(msg)
    if not (np.isfinite(r).all() and (r > 0.0).all()):
        msg = 'variances: measurement variances must be finite and positive'
        raise ValidationError(msg)
    return y, o, r


class SequentialPoints:
    """:meth:`update_points` as B scalar updates (see the module docstring), for any filter
    with ``predict`` and ``update``."""

    def update_points(self, state: Any, depths: object, offsets: object,
                      variances: object | None = None,
                      errors: PingErrors | None = None) -> tuple[Any, UpdateInfo]:
        """Update with the B depths of one ping, one beam after the other.

        Args:
            state: the filter state.
            depths: ``(..., B)`` measured depths (m).
            offsets: ``(..., B, 2)`` beam footprints relative to the vehicle, map frame (m).
            variances: ``(..., B)`` their variances (m²; None: the filter's default).
            errors: error sources acting through the slope (:class:`PingErrors`); here each
                beam gets their variance at the current estimate's gradient, the coupling of
                shared sources between beams is left out.

        Returns:
            The new state and per-beam diagnostics (arrays ``(..., B)``).
        """
        bs = state.batch_shape
        y, o, r = check_points(depths, offsets, variances,
                               self.measurement_variance, bs)  # type: ignore[attr-defined]
        b = y.shape[-1]
        errs = check_errors(errors, b)
        if errs is not None:
            g0 = self.summary(state)  # type: ignore[attr-defined]
            grad = self.model.gradient(  # type: ignore[attr-defined]
                g0.theta[..., None, :], g0.position[..., None, :] + o, check=False)
            diag, dense = error_covariance(errs, grad)
            if dense is not None:
                diag = diag + np.diagonal(dense, axis1=-2, axis2=-1)
            r = r + diag
        e = np.empty(y.shape)
        s = np.empty(y.shape)
        ok = np.empty(y.shape, dtype=bool)
        for i in range(b):
            yi, ri = y[..., i], r[..., i]
            if not bs:
                yi, ri = float(yi), float(ri)
            shifted = self.predict(state, o[..., i, :], 0.0)  # type: ignore[attr-defined]
            updated, info = self.update(shifted, yi, ri)  # type: ignore[attr-defined]
            state = self.predict(updated, -o[..., i, :], 0.0)  # type: ignore[attr-defined]
            e[..., i], s[..., i], ok[..., i] = info.innovation, info.innovation_var, info.accepted
        return state, UpdateInfo(e, s, ok)


__all__ = ['PingErrors', 'SequentialPoints', 'check_errors', 'check_points', 'error_covariance']

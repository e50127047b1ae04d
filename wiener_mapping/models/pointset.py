"""Moments of the real-seabed features at the shifted points of a ping (docs/multibeam.md §7).

A multibeam ping sees the seabed at ``x + o_i`` for one random ``x ~ N(m, P)``. The Fourier
features have them in :class:`~wiener_mapping.models.moments.PointSetDBS`; this module gives
them for the two real-seabed models, in closed form:

* :class:`CombinedPointSet` — the Hilbert-space GP's sines are differences of phase-shifted
  cosines, ``φ = T c`` (docs/real_seabed.md §3), so the moments are those of the cosines
  (:class:`PointSetDBS` with phases) mapped through the fixed matrix ``T``;
* :class:`BumpPointSet` — a Gaussian bump at a shifted point is a bump with a shifted centre,
  ``g_c(x + o) = g_{c − o}(x)``, so the single and pair expectations of docs/real_seabed.md §4
  hold with the centres ``c − o_i``.

Both implement :class:`~wiener_mapping.models.base.PointSetMoments`.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.base import check_points
from wiener_mapping.models.moments import PointSetDBS
from wiener_mapping.validation import as_float_array, check_finite

__all__ = ['BumpPointSet', 'CombinedPointSet', 'check_point_set']


def check_point_set(m: object, P: object, offsets: object
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``m`` ``(..., 2)`` m, ``P`` ``(..., 2, 2)`` m² and offsets ``(..., B, 2)`` m as finite
    float arrays; a named ValidationError otherwise."""
    m_ = check_points(m, 'm')
    o = check_points(offsets, 'offsets')
    P_ = as_float_array(P, 'P', ndim=None)
    if P_.shape != (*m_.shape[:-1], 2, 2) or o.ndim < 2:
        msg = (f'm, P, offsets: expected shapes (..., 2), (..., 2, 2), (..., B, 2), got '
               f'{m_.shape}, {P_.shape}, {o.shape}')
        raise ValidationError(msg)
    check_finite(P_, 'P')
    return m_, P_, o


class CombinedPointSet:
    """Point-set moments of ``φ = T c`` from those of the phase-shifted cosines ``c``
    (docs/multibeam.md §7.1).

    ``T`` is the Hilbert-space GP's: ``φ_0 = c_0`` and ``φ_n = α (c_{2n−1} − c_{2n})``
    (``c = [1, φ⁻_1, φ⁺_1, …]``). Every moment is linear in the features, so ``μφ_i = T μc_i``,
    ``C^φ_i = T C^c_i``, ``tr(Σφ^{ij} Q) = tr(Σc^{ij} TᵀQT)`` and the residual covariance is the
    cosines' with ``Tᵀθ`` and ``TᵀΣθT`` — positive semi-definite as theirs is.
    """

    def __init__(self, inner: PointSetDBS, alpha: float) -> None:
        self._inner = inner
        self._alpha = float(alpha)
        self.mean = self._down(inner.mean)
        jac = inner.jacobian                                            # (..., B, 1+2n, 2)
        self.jacobian = np.swapaxes(self._down(np.swapaxes(jac, -1, -2)), -1, -2)

    def _down(self, c: np.ndarray) -> np.ndarray:
        """``T c`` along the last axis (length ``1 + 2n`` → ``1 + n``)."""
        out = np.empty((*c.shape[:-1], 1 + (c.shape[-1] - 1) // 2))
        out[..., 0] = c[..., 0]
        np.subtract(c[..., 1::2], c[..., 2::2], out=out[..., 1:])
        out[..., 1:] *= self._alpha
        return out

    def _up(self, theta: np.ndarray) -> np.ndarray:
        """``Tᵀθ`` along the last axis (length ``1 + n`` → ``1 + 2n``)."""
        out = np.empty((*theta.shape[:-1], 2 * theta.shape[-1] - 1))
        out[..., 0] = theta[..., 0]
        out[..., 1::2] = self._alpha * theta[..., 1:]
        out[..., 2::2] = -self._alpha * theta[..., 1:]
        return out

    def _lift(self, Q: np.ndarray) -> np.ndarray:
        """``TᵀQT`` for ``(..., 1+n, 1+n)`` ``Q``."""
        rows = self._up(Q)                                              # Q T, (..., 1+n, 1+2n)
        return np.swapaxes(self._up(np.swapaxes(rows, -1, -2)), -1, -2)

    def contract(self, Q: np.ndarray) -> np.ndarray:
        """``(..., B, B)`` ``tr(Σφ^{ij} Q)``."""
        return self._inner.contract(self._lift(np.asarray(Q, dtype=np.float64)))

    def depth_gradients(self, theta: np.ndarray) -> np.ndarray:
        """``(..., B, 2)`` ``g_i = C_iᵀθ``."""
        return self._inner.depth_gradients(self._up(np.asarray(theta, dtype=np.float64)))

    def residual_covariance(self, theta: np.ndarray, theta_cov: np.ndarray) -> np.ndarray:
        """``(..., B, B)`` ``tr(Σφ^{ij}(Σθ + θθᵀ)) − g_iᵀPg_j`` (positive semi-definite)."""
        return self._inner.residual_covariance(self._up(np.asarray(theta, dtype=np.float64)),
                                               self._lift(np.asarray(theta_cov,
                                                                     dtype=np.float64)))


def _expected_bumps(ux: np.ndarray, uy: np.ndarray, sq: tuple[np.ndarray, np.ndarray],
                    w2: np.ndarray, P: np.ndarray, out: np.ndarray, *, keep: bool
                    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``E g_c(x + o_i) = w_c² / √|A| · exp(−½ μ_icᵀA⁻¹μ_ic)`` into ``out`` ``(B, n)`` for
    ``x ~ N(m, P)``, ``A = P + w_c²I``, from ``μ_ic = (ux, uy)`` and their squares ``sq``
    ``(ux², uy²)``, which are overwritten unless ``keep``; returns ``A⁻¹`` as
    ``(i00, i01, i11)`` per bump ``(n,)`` (``i01`` None for a diagonal P)."""
    p00, p01, p11 = float(P[0, 0]), float(P[0, 1]), float(P[1, 1])
    a, d = p00 + w2, p11 + w2
    det = a * d - p01 * p01
    i00, i11 = d / det, a / det
    i01 = -p01 / det if p01 != 0.0 else None
    # in place, one temporary at most
    q, t = sq
    if p00 == p11 and i01 is None:          # isotropic A (P = 0, the point linearization)
        np.add(q, t, out=out)
        out *= -0.5 * i00
    else:
        if keep:
            q, t = q.copy(), t.copy()
        q *= -0.5 * i00
        t *= -0.5 * i11
        np.add(q, t, out=out)
        if i01 is not None:
            np.multiply(ux, -i01, out=t)
            t *= uy
            out += t
    np.exp(out, out=out)
    if p00 != 0.0 or p11 != 0.0 or p01 != 0.0:     # w²/√|A| is 1 for P = 0
        out *= w2 / np.sqrt(det)
    return i00, i01, i11


class BumpPointSet:
    """Point-set moments of Gaussian bumps (docs/multibeam.md §7.2), one position ``m`` ``(2,)``.

    Features ``[1, g_1, …, g_n]`` with centres ``(n, 2)`` and squared widths ``w2`` ``(n,)``
    (m²); beam i sees ``g_c(x + o_i)``, a bump of centre ``c − o_i``. With ``A = P + w_c²I``,
    ``μ_ic = m + o_i − c``::

        E g_c(x + o_i)   = w_c² / √|A| · exp(−½ μ_icᵀA⁻¹μ_ic),   E ∇g = −A⁻¹μ_ic · E g

    and the pair expectation ``E[g_c(x + o_i) g_d(x + o_j)]`` is the single-point one of
    docs/real_seabed.md §4 with the centres ``c − o_i`` and ``d − o_j``. ``pairs=False`` (the
    point linearization, ``P = 0`` in the features) leaves the feature covariances out: then
    :meth:`contract` and :meth:`residual_covariance` are zero, as the single-point filter's
    floored ``D`` is. With ``gradient_cov`` ``P_g`` the gradients (:attr:`gradient_planes`)
    are averaged over ``N(m, P_g)`` instead of ``N(m, P)`` (the point linearization's blurred
    position regressors, docs/multibeam.md §14), from the same offsets ``μ_ic``.

    The pair moments cost ``B² n²`` evaluations (formed row by row of beams).
    """

    def __init__(self, centres: np.ndarray, w2: np.ndarray, m: np.ndarray, P: np.ndarray,
                 offsets: np.ndarray, *, pairs: bool = True,
                 gradient_cov: np.ndarray | None = None) -> None:
        self._c, self._w2 = centres, w2
        self._m, self._P = np.asarray(m, dtype=np.float64), np.asarray(P, dtype=np.float64)
        self._o = np.asarray(offsets, dtype=np.float64)
        self._pairs = pairs
        pts = self._m + self._o                                        # (B, 2)
        ux = pts[:, 0:1] - centres[:, 0]                               # (B, n)
        uy = pts[:, 1:2] - centres[:, 1]
        b, n = ux.shape
        mean = np.empty((b, n + 1))
        mean[:, 0] = 1.0
        # the squared offsets are shared by the mean and, over another covariance, the
        # gradients: a (B, n) array is large enough that each pass over one costs
        sq = (ux * ux, uy * uy)
        inv = _expected_bumps(ux, uy, sq, w2, self._P, mean[:, 1:], keep=gradient_cov is not None)
        if gradient_cov is None:
            grad = (mean[:, 1:], inv)
        else:
            Pg = np.asarray(gradient_cov, dtype=np.float64)
            eg = np.empty((b, n))
            grad = (eg, _expected_bumps(ux, uy, sq, w2, Pg, eg, keep=False))
        self.mean = mean
        self._u = (ux, uy, grad)

    @cached_property
    def gradient_planes(self) -> np.ndarray:
        """``(2, B, n)`` ``E ∂g_c(x + o_i)/∂x_d`` (1/m) of the bumps, axis 0 the coordinate d:
        ``−(A⁻¹μ_ic)_d E g_c(x + o_i)``, with ``A = P_g + w_c²I`` for the ``gradient_cov``
        ``P_g`` (``P`` when not given). Each plane is contiguous, the layout of the products
        the ping update forms from them; formed on first use."""
        ux, uy, (eg, (i00, i01, i11)) = self._u
        out = np.empty((2, *eg.shape))
        np.multiply(ux, i00, out=out[0])
        np.multiply(uy, i11, out=out[1])
        if i01 is not None:
            out[0] += uy * i01
            out[1] += ux * i01
        out *= eg
        np.negative(out, out=out)
        return out

    @cached_property
    def jacobian(self) -> np.ndarray:
        """``(B, 1 + n, 2)`` ``E ∇φ(x + o_i)`` (1/m; zero for the constant), formed on first
        use from :attr:`gradient_planes`."""
        gp = self.gradient_planes
        jac = np.zeros((gp.shape[1], gp.shape[2] + 1, 2))
        jac[:, 1:, :] = np.moveaxis(gp, 0, -1)
        return jac

    def _second(self, Q1: np.ndarray) -> np.ndarray:
        """``Σ_cd Q_cd E[g_c(x + o_i) g_d(x + o_j)]`` ``(B, B)`` for the bumps' block ``Q1``."""
        c, w2, m = self._c, self._w2, self._m
        p00, p01, p11 = float(self._P[0, 0]), float(self._P[0, 1]), float(self._P[1, 1])
        sw = w2[:, None] + w2[None, :]
        s = w2[:, None] * w2[None, :] / sw
        fc, fd = w2[None, :] / sw, w2[:, None] / sw                    # weights of c and d
        A, D = p00 + s, p11 + s
        det2 = A * D - p01 * p01
        amp = s / np.sqrt(det2)
        b = self._o.shape[0]
        out = np.empty((b, b))
        for i in range(b):
            ci = c - self._o[i]                                        # centres seen by beam i
            cj = c[None, :, :] - self._o[:, None, :]                   # (B, n, 2) for beam j
            # ν = m − (w_d² c' + w_c² d') / (w_c² + w_d²), c' = c − o_i, d' = d − o_j
            vx = m[0] - (fc * ci[:, None, 0] + fd * cj[:, None, :, 0])  # (B, n, n)
            vy = m[1] - (fc * ci[:, None, 1] + fd * cj[:, None, :, 1])
            q = (D * vx * vx - 2.0 * p01 * vx * vy + A * vy * vy) / det2
            ddx = ci[:, None, 0] - cj[:, None, :, 0]
            ddy = ci[:, None, 1] - cj[:, None, :, 1]
            egg = amp * np.exp(-0.5 * (q + (ddx * ddx + ddy * ddy) / sw))
            out[i] = np.einsum('jcd,cd->j', egg, Q1)
        return out

    def contract(self, Q: np.ndarray) -> np.ndarray:
        """``(B, B)`` ``tr(Σφ^{ij} Q)`` with ``Σφ^{ij} = Cov(φ(x + o_i), φ(x + o_j))``."""
        b = self._o.shape[0]
        if not self._pairs:
            return np.zeros((b, b))
        Q = np.asarray(Q, dtype=np.float64)
        q1 = 0.5 * (Q[1:, 1:] + Q[1:, 1:].T)
        eg = self.mean[:, 1:]
        out = self._second(q1) - eg @ q1 @ eg.T
        return 0.5 * (out + out.T)

    def depth_gradients(self, theta: np.ndarray) -> np.ndarray:
        """``(B, 2)`` ``g_i = C_iᵀθ`` (the constant has no gradient)."""
        th = np.asarray(theta, dtype=np.float64)
        return (self.gradient_planes @ th[1:]).T

    def residual_covariance(self, theta: np.ndarray, theta_cov: np.ndarray) -> np.ndarray:
        """``(B, B)`` ``tr(Σφ^{ij}(Σθ + θθᵀ)) − g_iᵀPg_j`` (zero without pairs).

        Positive semi-definite in exact arithmetic: it is the covariance of the depths left
        after their best linear prediction from x, averaged over θ, plus the spread of the
        gradients over θ (docs/multibeam.md §7.2); rounding can leave eigenvalues of order
        1e-16 of its scale below zero, far below the beams' noise floor.
        """
        b = self._o.shape[0]
        if not self._pairs:
            return np.zeros((b, b))
        th = np.asarray(theta, dtype=np.float64)
        g = self.depth_gradients(th)
        out = self.contract(np.asarray(theta_cov, dtype=np.float64) + np.outer(th, th))
        out -= g @ self._P @ g.T
        return 0.5 * (out + out.T)

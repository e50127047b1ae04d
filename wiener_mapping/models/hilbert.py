"""Hilbert-space reduced-rank Gaussian-process seabed on a box (docs/real_seabed.md §3).

On the box ``[L0x, L0x + Dx] × [L0y, L0y + Dy]`` the eigenfunctions of the Laplacian with
Dirichlet boundary conditions give the basis (Solin & Särkkä's reduced-rank GP)::

    h(x) = d0 + Σ_ij θ_ij ψ_ij(x),   ψ_ij(x) = (2/√(Dx Dy)) sin(ω_i (x − L0x)) sin(ω_j (y − L0y)),
    ω_i = iπ/Dx,  ω_j = jπ/Dy,       θ_ij ~ N(0, S(√(ω_i² + ω_j²)))

with ``S`` the 2-D spectral density of the seabed's kernel (:mod:`wiener_mapping.models.spectral`):
``θ`` has a Gaussian prior whose variances follow from the length scale ``ℓ`` and the relief
``σh`` alone. The terms kept are those with ``√(ω_i² + ω_j²)`` below the frequency beyond which
only the fraction ``tail`` of the relief's variance lies (:func:`~wiener_mapping.models.spectral.cutoff`):
the number of terms follows from ℓ and the box. The sines are complete on the box and pinned to
``d0`` at its edge, so the box should exceed the surveyed area by a few ℓ.

Moments under a Gaussian position. ``sin α sin β = ½[cos(α − β) − cos(α + β)]``, so every
feature is a difference of two phase-shifted cosines, ``ψ_ij = (φ⁻ − φ⁺) / (2√(Dx Dy))`` with
``φ^∓(x) = 2 cos(f^∓·x + b^∓)``, ``f^∓ = (ω_i, ∓ω_j)``, ``b^∓ = −ω_i L0x ± ω_j L0y``. The closed
forms of docs/model.md §2 hold for phase-shifted cosines with the phases added to the angles
(:func:`~wiener_mapping.models.moments.relief_moments`), and the moments of ψ are the linear
combinations of those of the cosines; the trajectory moments the batch estimator needs come the
same way from :class:`~wiener_mapping.models.moments.TrajectoryDBS` with phases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.base import LinearInTheta, check_points, out_buffer
from wiener_mapping.models.moments import PointDBS, PointSetDBS, TrajectoryDBS, relief_moments
from wiener_mapping.models.pointset import CombinedPointSet, check_point_set
from wiener_mapping.models.spectral import check_kernel, correlation, cutoff, spectral_density
from wiener_mapping.validation import as_float_array, as_positive, check_finite

__all__ = ['HilbertGP']

#: The unresolved relief's correlation is tabulated on [0, _U_REACH ℓ] at _U_POINTS distances
#: (ℓ/500 apart: the linear interpolation's error is ~1e-6 of the variance), with _U_NODES
#: Gauss-Legendre nodes on [0, ω_max] (ω_max · 6ℓ ≈ 40 rad: about 7 periods of J0).
_U_REACH = 6.0
_U_POINTS = 3001
_U_NODES = 256


def check_box(box: object, name: str = 'box') -> tuple[float, float, float, float]:
    """``(x_min, x_max, y_min, y_max)`` in metres with positive extents."""
    b = as_float_array(box, name, shape=(4,))
    if not (b[1] > b[0] and b[3] > b[2]):
        msg = f'{name}: expected [x_min, x_max, y_min, y_max] with x_max > x_min, y_max > y_min, got {b.tolist()}'
        raise ValidationError(msg)
    return float(b[0]), float(b[1]), float(b[2]), float(b[3])


@dataclass(frozen=True, eq=False)
class HilbertGP(LinearInTheta):
    """The reduced-rank GP seabed on a box (module docstring); a :class:`~wiener_mapping.models.base.MapModel`.

    Feature 0 is the constant (the mean depth ``d0``); features ``1..n`` are the sines, ordered
    by increasing frequency.

    Attributes:
        box: ``(x_min, x_max, y_min, y_max)`` of the basis box in metres (the survey area grown
            by a few ℓ: :meth:`around`).
        kernel: the seabed's kernel (:data:`~wiener_mapping.models.spectral.KERNELS`).
        length_scale: ℓ in metres.
        relief_std: σh in metres (the standard deviation of the depth about ``d0``).
        tail: fraction of the relief's variance left out above the cut-off frequency.
    """

    box: tuple[float, float, float, float]
    kernel: str = 'matern32'
    length_scale: float = 8.0
    relief_std: float = 1.5
    tail: float = 0.02
    indices: np.ndarray = field(init=False, repr=False)
    omegas: np.ndarray = field(init=False, repr=False)
    prior_variance: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        box = check_box(self.box)
        object.__setattr__(self, 'box', box)
        check_kernel(self.kernel)
        ell = as_positive(self.length_scale, 'length_scale')
        sig = as_positive(self.relief_std, 'relief_std')
        w_max = cutoff(self.kernel, ell, self.tail)
        dx, dy = box[1] - box[0], box[3] - box[2]
        ni, nj = int(w_max * dx / math.pi), int(w_max * dy / math.pi)
        i, j = np.meshgrid(np.arange(1, ni + 1), np.arange(1, nj + 1), indexing='ij')
        om = np.stack([i.ravel() * math.pi / dx, j.ravel() * math.pi / dy], axis=1)
        norm = np.hypot(om[:, 0], om[:, 1])
        keep = np.argsort(norm[norm <= w_max], kind='stable')
        idx = np.stack([i.ravel(), j.ravel()], axis=1)[norm <= w_max][keep]
        om = om[norm <= w_max][keep]
        if om.shape[0] == 0:
            msg = (f'length_scale: {ell:g} m leaves no sine term on a {dx:g} m x {dy:g} m box; '
                   'use a larger box or a shorter length scale')
            raise ValidationError(msg)
        var = np.concatenate(([0.0], spectral_density(np.hypot(om[:, 0], om[:, 1]),
                                                       self.kernel, ell, sig * sig)))
        for name, arr in (('indices', idx), ('omegas', om), ('prior_variance', var)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        n = om.shape[0]
        # the 2n phase-shifted cosines, ordered [φ⁻_1, φ⁺_1, φ⁻_2, ...], preceded by f_0 = 0
        f = np.zeros((1 + 2 * n, 2))
        f[1::2] = om * [1.0, -1.0]
        f[2::2] = om
        b = np.zeros(1 + 2 * n)
        b[1::2] = -om[:, 0] * box[0] + om[:, 1] * box[2]
        b[2::2] = -om[:, 0] * box[0] - om[:, 1] * box[2]
        object.__setattr__(self, '_cos_f', f)
        object.__setattr__(self, '_cos_b', b)
        object.__setattr__(self, '_alpha', 0.5 / math.sqrt(dx * dy))
        object.__setattr__(self, '_amp', 2.0 / math.sqrt(dx * dy))

    @classmethod
    def around(cls, bounds: object, *, kernel: str = 'matern32', length_scale: float = 8.0,
               relief_std: float = 1.5, margin: float | None = None,
               tail: float = 0.02) -> HilbertGP:
        """The model on the survey ``bounds`` grown by ``margin`` (default ``2ℓ``) on every side."""
        b = check_box(bounds, 'bounds')
        pad = 2.0 * as_positive(length_scale, 'length_scale') if margin is None else \
            as_positive(margin, 'margin', allow_zero=True)
        return cls((b[0] - pad, b[1] + pad, b[2] - pad, b[3] + pad), kernel, length_scale,
                   relief_std, tail)

    # ------------------------------------------------------------------------ MapModel
    @property
    def size(self) -> int:
        """Number of features K = 1 + number of sines."""
        return 1 + int(self.omegas.shape[0])

    @property
    def frequencies(self) -> np.ndarray:
        """``(K, 2)`` rad/m: ``[0, 0]`` for d0, then ``(ω_i, ω_j)`` of each sine."""
        return np.vstack([np.zeros(2), self.omegas])

    @property
    def periods(self) -> np.ndarray:
        """``[2Dx, 2Dy]``: the sines repeat (with alternating sign) beyond the box."""
        return np.array([2.0 * (self.box[1] - self.box[0]), 2.0 * (self.box[3] - self.box[2])])

    def _sines(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        ax = (x[..., 0:1] - self.box[0]) * self.omegas[:, 0]
        ay = (x[..., 1:2] - self.box[2]) * self.omegas[:, 1]
        return np.sin(ax), np.cos(ax), np.sin(ay), np.cos(ay)

    def features(self, x: object, out: np.ndarray | None = None, *,
                 check: bool = True) -> np.ndarray:
        """``φ(x) = [1, ψ_1(x), …]`` for points ``(..., 2)`` (m); returns ``(..., K)``."""
        pts = check_points(x, 'x', check)
        phi = out_buffer(out, (*pts.shape[:-1], self.size))
        sx, _, sy, _ = self._sines(pts)
        np.multiply(sx, sy, out=phi[..., 1:])
        phi[..., 1:] *= self._amp
        phi[..., 0] = 1.0
        return phi

    def feature_jacobian(self, x: object, out: np.ndarray | None = None, *,
                         check: bool = True) -> np.ndarray:
        """``∂φ/∂x`` (1/m) for points ``(..., 2)``; returns ``(..., K, 2)`` (row 0 zero)."""
        pts = check_points(x, 'x', check)
        jac = out_buffer(out, (*pts.shape[:-1], self.size, 2))
        sx, cx, sy, cy = self._sines(pts)
        jac[..., 1:, 0] = self._amp * self.omegas[:, 0] * cx * sy
        jac[..., 1:, 1] = self._amp * self.omegas[:, 1] * sx * cy
        jac[..., 0, :] = 0.0
        return jac


    def point_moments(self, m: object, P: object, *, check: bool = True) -> PointDBS:
        """``E φ``, ``Cov φ`` and ``E[∂φ/∂x]`` at ``x ~ N(m, P)`` (module docstring)."""
        if check:
            m = check_points(m, 'm')
            P = as_float_array(P, 'P', ndim=None)
            if P.shape != (*m.shape[:-1], 2, 2):
                msg = f'P: expected shape {(*m.shape[:-1], 2, 2)} (the batch axes of m), got {P.shape}'
                raise ValidationError(msg)
            check_finite(P, 'P')
        m_ = np.asarray(m, dtype=np.float64)
        P_ = np.asarray(P, dtype=np.float64)
        f, b = self._cos_f[1:], self._cos_b[1:]
        a = m_ @ f.T + b
        G = np.einsum('ni,...ij,mj->...nm', f, P_, f)
        u, w, H = relief_moments(a, G)
        n, al = self.size - 1, self._alpha
        batch = a.shape[:-1]
        mean = np.empty((*batch, n + 1))
        mean[..., 0] = 1.0
        u2 = u.reshape(*batch, n, 2)
        mean[..., 1:] = 2.0 * al * (u2[..., 0] - u2[..., 1])
        H4 = H.reshape(*batch, n, 2, n, 2)
        cov = np.zeros((*batch, n + 1, n + 1))
        cov[..., 1:, 1:] = 4.0 * al * al * (H4[..., 0, :, 0] - H4[..., 0, :, 1]
                                            - H4[..., 1, :, 0] + H4[..., 1, :, 1])
        wf = (-2.0 * w)[..., None] * f                       # E ∂φ^∓/∂x
        wf2 = wf.reshape(*batch, n, 2, 2)
        jac = np.zeros((*batch, n + 1, 2))
        jac[..., 1:, :] = al * (wf2[..., 0, :] - wf2[..., 1, :])
        return PointDBS(mean, cov, jac)

    def point_set_moments(self, m: object, P: object, offsets: object, *,
                          check: bool = True) -> CombinedPointSet:
        """Moments of ``φ`` at the points ``x + o_i`` of ``x ~ N(m, P)`` (a multibeam ping,
        docs/multibeam.md §7.1): ``m`` ``(..., 2)`` m, ``P`` ``(..., 2, 2)`` m², offsets
        ``(..., B, 2)`` m; those of the phase-shifted cosines mapped through ``T``."""
        if check:
            m, P, offsets = check_point_set(m, P, offsets)
        inner = PointSetDBS(self._cos_f, np.asarray(m, dtype=np.float64),
                            np.asarray(P, dtype=np.float64),
                            np.asarray(offsets, dtype=np.float64), self._cos_b)
        return CombinedPointSet(inner, self._alpha)

    def _combine(self) -> np.ndarray:
        """``T`` with ``φ = T c`` for ``c = [1, φ⁻_1, φ⁺_1, …]``: ``(K, 1 + 2n)``."""
        n = self.size - 1
        T = np.zeros((n + 1, 2 * n + 1))
        T[0, 0] = 1.0
        T[np.arange(1, n + 1), np.arange(1, 2 * n + 1, 2)] = self._alpha
        T[np.arange(1, n + 1), np.arange(2, 2 * n + 2, 2)] = -self._alpha
        return T

    def trajectory_moments(self, means: object, cov: object) -> _Combined:
        """Moments along a Gaussian trajectory (docs/model.md §2, §4) from those of the cosines."""
        inner = TrajectoryDBS.from_joint(self._cos_f, means, cov, self._cos_b)
        return _Combined(inner, self._combine())

    def random_walk_moments(self, means: object, same_time_cov: object) -> _Combined:
        """Moments along a random walk (a dead-reckoning prior) from those of the cosines."""
        inner = TrajectoryDBS.random_walk(self._cos_f, means, same_time_cov, self._cos_b)
        return _Combined(inner, self._combine())

    # ------------------------------------------------------------ the relief beyond the basis
    @property
    def max_frequency(self) -> float:
        """The basis's highest frequency ``ω_max`` (rad/m): the fraction ``tail`` of the
        relief's variance lies above it."""
        return cutoff(self.kernel, self.length_scale, self.tail)

    def _unresolved_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Distances (m) and ``ρ_u(r)`` (docs/multibeam.md §11), tabulated once per model."""
        table = self.__dict__.get('_u_table')
        if table is None:
            from scipy.special import j0   # only a model whose tail is asked for needs it
            ell = float(self.length_scale)
            r = np.linspace(0.0, _U_REACH * ell, _U_POINTS)
            # ρ_b(r) = (1/2π) ∫_0^ω_max S₁(w) J0(w r) w dw by Gauss-Legendre; ρ_u = ρ − ρ_b
            x, wq = np.polynomial.legendre.leggauss(_U_NODES)
            w_max = self.max_frequency
            w = 0.5 * w_max * (x + 1.0)
            weights = 0.5 * w_max * wq * spectral_density(w, self.kernel, ell) * w / (2.0 * np.pi)
            basis = j0(np.outer(r, w)) @ weights
            rho = correlation(r, self.kernel, ell) - basis
            rho[-1] = 0.0      # beyond the table the unresolved correlation is taken as zero
            table = (r, rho)
            object.__setattr__(self, '_u_table', table)
        return table

    def unresolved_variance(self) -> float:
        """The variance (m²) of the relief above :attr:`max_frequency`: ``σh² ρ_u(0)`` (≈ ``tail · σh²``)."""
        return float(self.relief_std ** 2 * self._unresolved_table()[1][0])

    def unresolved_covariance(self, offsets: object) -> np.ndarray:
        """The covariance (m²) of the relief above :attr:`max_frequency` between the footprints
        ``x + o_i`` of one ping, ``σh² ρ_u(|o_i − o_j|)`` (docs/multibeam.md §11): offsets
        ``(..., B, 2)`` m; returns ``(..., B, B)``, symmetric positive semi-definite to the
        table's interpolation (well below the beams' variance floor)."""
        o = as_float_array(offsets, 'offsets', ndim=None)
        if o.ndim < 2 or o.shape[-1] != 2:
            msg = f'offsets: expected shape (..., B, 2), got {o.shape}'
            raise ValidationError(msg)
        r, rho = self._unresolved_table()
        d = o[..., :, None, :] - o[..., None, :, :]
        dist = np.hypot(d[..., 0], d[..., 1])
        return self.relief_std ** 2 * np.interp(dist, r, rho, right=0.0)

    def describe(self) -> str:
        """One line: box, kernel, ℓ, σh, number of terms."""
        b = self.box
        return (f'hsgp: {self.size - 1} sine terms on x in [{b[0]:g}, {b[1]:g}] m, y in '
                f'[{b[2]:g}, {b[3]:g}] m, {self.kernel} l = {self.length_scale:g} m, '
                f'relief std {self.relief_std:g} m')


class _Combined:
    """Trajectory moments of ``φ = T c`` from those of the cosines ``c``."""

    def __init__(self, inner: TrajectoryDBS, T: np.ndarray) -> None:
        self._inner = inner
        self._T = T

    @property
    def length(self) -> int:
        """Number of time points T + 1."""
        return self._inner.length

    @property
    def mean(self) -> np.ndarray:
        """``(T+1, K)``: row t is ``μφ^t``."""
        return self._inner.mean @ self._T.T

    @property
    def jacobian(self) -> np.ndarray:
        """``(T+1, K, 2)``: ``C_t = E[∂φ/∂x (x_t)]``."""
        return np.einsum('kc,tci->tki', self._T, self._inner.jacobian)

    def contract(self, Q: object) -> np.ndarray:
        """``M^{tt'} = tr(Σφ^{tt'} Q) = tr(Σc^{tt'} TᵀQT)``."""
        q = as_float_array(Q, 'Q', shape=(self._T.shape[0], self._T.shape[0]))
        return self._inner.contract(self._T.T @ q @ self._T)

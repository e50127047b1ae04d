"""Joint x–θ filter over the active tiles of a local map model (docs/real_seabed.md §5).

The joint affine filter (:mod:`wiener_mapping.filters.joint`, docs/model.md §8) on a
:class:`~wiener_mapping.models.local.LocalBasis`, whose bumps are negligible beyond a few widths.
The state holds the position jointly with only the tiles near the vehicle::

    z = [x (2); b; d0; θ_active],   Z = Cov(z)

``d0`` is the mean depth (always active), ``b`` an optional *residual*: the part of the seabed
finer than the model's finest bumps, seen along the track as an Ornstein-Uhlenbeck process in
the distance travelled (``b' = ρ b + √(1 − ρ²) σ_b ε``, ``ρ = exp(−|d| / λ)``), independent between
passes more than ``λ`` apart. Without it, the unresolved fine relief of a real seabed is
explained by moving the vehicle along its track (docs/real_seabed.md §5 measures it).

Per depth:

1. **Activation.** The tiles holding a bump within ``3w + 3σ_x`` of the position mean are
   needed. A tile that is needed and not active enters with its stored marginal ``(θ̂_t, Σ_t)``
   (its prior the first time) and zero cross-covariance; an active tile that is no longer
   needed within ``hysteresis`` tile widths leaves and keeps its marginal. A return to a stored
   tile is a loop closure against what was mapped there. The cost of a depth depends on the
   active tiles only, not on the mapped area.
2. **Update.** The joint affine update of :func:`~wiener_mapping.filters.joint.joint_update`
   over ``z``, with the moments of the bumps within reach of the position
   (:func:`~wiener_mapping.models.local.bump_moments`): ``linearization = 'gaussian'`` takes them
   at ``N(m, P)`` (the DBS, docs/model.md §2), ``'point'`` at ``m`` (the extended Kalman filter:
   no position blur of the features; the position uncertainty enters through ``gᵀPg`` and the
   cross-covariance only). With ``jacobian_lag = L > 0`` the position's regressor is the
   gradient of the map *as it was L seconds ago* (``g = Cᵀθ_lag``, the prior mean before the
   first snapshot), the innovation and the map's regressors stay at the current estimate, and
   the depth's variance gains ``tr(P Cᵀ(Σθ + δδᵀ)C)`` (``δ = θ̂ − θ_lag``) for the gradient
   left out (:func:`lag_variance`): a first pass over new ground then gives the position no
   information, a return to ground mapped earlier does (docs/real_seabed.md §6.2).

Approximations beyond those of the joint filter: bumps beyond ``3w`` are dropped from an update
(1.1 % of their peak); a tile that leaves the active set loses its cross-covariance with the
position and the other tiles (its marginal is kept exactly).

States are immutable values (arrays read-only; the stored tiles are shared between states), so
keeping the previous state undoes an update. Batch axes are not supported: each run activates
its own tiles (``batch_shape`` must be ``()``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from types import MappingProxyType
from typing import ClassVar, Mapping

import numpy as np
from scipy.linalg.blas import dsyrk, dtrmm
from scipy.linalg.lapack import dpotrf

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.base import FilterPrior, Gaussian, UpdateInfo, readonly
from wiener_mapping.filters.inputs import (check_depth, check_displacement, check_extra_variance,
                                           check_step, check_variance)
from wiener_mapping.filters.joint import (apply_gain, joint_innovation, ping_update,
                                          symmetric_from_upper)
from wiener_mapping.filters.points import PingErrors, check_errors, error_covariance
from wiener_mapping.filters.points import check_points as check_ping
from wiener_mapping.filters.thesis import position_noise
from wiener_mapping.models.local import SUPPORT_WIDTHS, LocalBasis, bump_moments
from wiener_mapping.models.pointset import BumpPointSet
from wiener_mapping.validation import as_covariance, as_float_array, as_positive

#: Linearizations of the bumps (module docstring, step 2).
LINEARIZATIONS = ('point', 'gaussian')

#: Correlations of the residual between a ping's beams (docs/multibeam.md §8, §15.2).
RESIDUAL_KERNELS = ('exponential', 'matern32')

#: Number of fixed entries of the state before the active bumps: x (2), b, d0; the map part
#: ``[d0; θ_active]`` is the contiguous tail ``z[3:]``, so a summary holds views.
FIXED = 4
_B, _D0 = 2, 3

#: How many position standard deviations the activation and the update reach beyond the bumps.
REACH_SIGMAS = 3.0


#: Snapshots of the map kept per lag of the position Jacobian: the lag used is between L and
#: ``L (1 + 1/SNAPSHOTS_PER_LAG)``.
SNAPSHOTS_PER_LAG = 4

#: Largest margin (m) by which a position's active set is memoized: the set is computed again
#: once the position and its reach have moved by this much (or less: the distance of the
#: nearest tile from a reach, :meth:`~wiener_mapping.models.local.LocalBasis.tiles_within_margin`).
REACH_PAD = 1.0

#: Largest distance (m) of a footprint from the cover a ping's reach is computed from.
COVER_SPACING = 0.25


def footprint_cover(offsets: np.ndarray, tol: float) -> tuple[np.ndarray, float]:
    """A subset of ``offsets`` ``(B, 2)`` (m) with every offset within ``tol`` of one of them,
    and that slack (0 when the subset is the whole set). Greedy in beam order, which follows
    the swath; the reach of a ping grows by the slack, so no bump within reach is missed."""
    b = offsets.shape[0]
    if b <= 8:
        return offsets, 0.0
    keep = [0]
    # on Python floats: indexing numpy scalars beam by beam would cost more than the search
    xs, ys = offsets[:, 0].tolist(), offsets[:, 1].tolist()
    rx, ry = xs[0], ys[0]
    tol2 = tol * tol
    for i in range(1, b):
        dx, dy = xs[i] - rx, ys[i] - ry
        if dx * dx + dy * dy > tol2:
            keep.append(i)
            rx, ry = xs[i], ys[i]
    if len(keep) == b:
        return offsets, 0.0
    return offsets[keep], tol


def lag_variance(grads: np.ndarray, delta: np.ndarray, theta_cov: np.ndarray,
                 P: np.ndarray) -> np.ndarray:
    """``(B, B)`` covariance (m²) of the depths' position error through the part of the map's
    gradient the lagged Jacobian leaves out (docs/real_seabed.md §6.2).

    Beam i's gradient is ``C_iᵀθ`` with ``C_i[:, d] = grads[d, i]`` (``grads`` ``(2, B, k)``:
    one plane per coordinate); the update uses ``C_iᵀθ_lag``. With ``θ − θ_lag ~ (δ, Σθ)``,
    ``delta = θ̂ − θ_lag`` ``(k,)`` and ``theta_cov = Σθ`` ``(k, k)``, and the position error
    ``~ N(0, P)`` independent of it: ``K_ij = tr(P C_jᵀ(Σθ + δδᵀ)C_i)``, positive
    semi-definite and exactly symmetric.

    With ``P = L Lᵀ`` (2 × 2) and ``H_a = Σ_d L_da C[:, d]ᵀ`` ``(B, k)``,
    ``K = Σ_a H_a Σθ H_aᵀ + Σ_a (H_a δ)(H_a δ)ᵀ`` (docs/multibeam.md §15.1). When the k × k
    Cholesky factor ``Σθ = R Rᵀ`` costs less than it saves (``k < 6B``: its k³/3 flops
    against the 2Bk² + 2B²k saved) and exists, ``H_a Σθ H_aᵀ = W_a W_aᵀ`` with
    ``W_a = H_a R``: a triangular product and a symmetric rank-k product into one triangle,
    0.6 of the flops of the direct form ``(H_a Σθ) H_aᵀ``, taken otherwise (a single depth,
    a singular Σθ).
    """
    b, k = grads.shape[1], grads.shape[2]
    if k == 0:                                  # no bump within reach: no gradient left out
        return np.zeros((b, b))
    p00, p01, p11 = float(P[0, 0]), float(P[0, 1]), float(P[1, 1])
    # a Cholesky factor of the 2 × 2 P that stays real for a singular P
    l00 = math.sqrt(max(p00, 0.0))
    l10 = p01 / l00 if l00 > 0.0 else 0.0
    l11 = math.sqrt(max(p11 - l10 * l10, 0.0))
    H = np.empty((2, b, k))
    np.multiply(grads[0], l00, out=H[0])
    H[0] += l10 * grads[1]
    np.multiply(grads[1], l11, out=H[1])
    u = H @ delta                                                       # (2, B): H_a δ
    R = None
    if k < 6 * b:
        # Σθ is symmetric: its transpose is the same matrix in the LAPACK's column order
        sig = theta_cov.T if theta_cov.flags.c_contiguous else theta_cov
        R, info = dpotrf(sig, lower=1, clean=1, overwrite_a=0)
        if info != 0:
            R = None
    if R is None:
        A = H.reshape(2 * b, k) @ theta_cov                             # (2B, k): H_a Σθ
        K = A[:b] @ H[0].T
        K += A[b:] @ H[1].T
        K = 0.5 * (K + K.T)
    else:
        # H_a in C order is H_aᵀ (k × B) in the BLAS's column order: W_aᵀ = Rᵀ H_aᵀ in place,
        # then K = Σ_a W_a W_aᵀ as two symmetric rank-k products into one triangle
        K = None
        for a in (0, 1):
            wt = dtrmm(1.0, R, H[a].T, side=0, lower=1, trans_a=1, overwrite_b=1)
            K = dsyrk(1.0, wt, trans=1) if K is None else \
                dsyrk(1.0, wt, beta=1.0, c=K, trans=1, overwrite_c=1)
        K = symmetric_from_upper(K)
    # the δδᵀ part: outer products are exactly symmetric
    K += np.outer(u[0], u[0])
    K += np.outer(u[1], u[1])
    return K


@dataclass(frozen=True, eq=False, slots=True)
class LocalState:
    """State of a :class:`LocalJointFilter` (read-only arrays).

    Attributes:
        mean: ``(4 + n,)`` ``[x; b; d0; θ_active]`` (m).
        cov: its covariance (m²).
        features: ``(n,)`` indices (into θ) of the active bumps, in state order.
        tiles: the active tiles, in state order.
        stored: tile → ``(θ̂_t, Σ_t)`` of every inactive tile that has left the active set.
        clock: seconds since the first depth (the sum of the prediction steps).
        snapshots: ``(time, θ̂)`` of the whole map ``(K,)``, oldest first, for the lagged
            position Jacobian (module docstring, step 2; empty without a lag).
    """

    mean: np.ndarray
    cov: np.ndarray
    features: np.ndarray
    tiles: tuple[int, ...]
    stored: Mapping[int, tuple[np.ndarray, np.ndarray]]
    clock: float = 0.0
    snapshots: tuple[tuple[float, np.ndarray], ...] = ()

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Always ``()`` (module docstring)."""
        return ()

    @property
    def position(self) -> np.ndarray:
        """``(2,)`` position mean (a view)."""
        return self.mean[:2]


class LocalJointFilter:
    """The joint x–θ filter over the active tiles of a local model (module docstring).

    Args:
        model: the local map model.
        process_noise: density ``Q`` in m²/s (scalar, diagonal or 2×2, PSD).
        measurement_variance: default σv² in m².
        gate: optional innovation gate in standard deviations (as :class:`~wiener_mapping.filters.joint.JointFilter`).
        saturation: optional innovation saturation in standard deviations (as the joint filter).
        residual_std: σ_b in metres (0 disables the residual).
        residual_length: λ in metres of travel.
        linearization: ``'point'`` or ``'gaussian'`` (module docstring).
        hysteresis: an active tile leaves when it is this many tile widths beyond reach.
        jacobian_lag: L in seconds: the position's Jacobian from the map as it was L s ago
            (module docstring, step 2; 0 takes the current estimate).
        blur_jacobian: with the point linearization, the ping update (:meth:`update_points`)
            takes the position's regressors averaged over ``N(m, P)`` (a statistical
            linearization, docs/multibeam.md §14) instead of at ``m``.
        residual_kernel: the residual's correlation ``k(r)`` between the footprints of a ping
            (:meth:`update_points`): ``'exponential'`` ``exp(−r/λ)``, as along the track, or
            ``'matern32'`` ``(1 + √3 r/λ) exp(−√3 r/λ)`` (docs/multibeam.md §15.2).
        residual_beam_std: σ_n in metres: each beam of a ping gets a residual of its own of
            variance σ_n², independent between the beams (docs/multibeam.md §15.3; 0: none).
    """

    name: ClassVar[str] = 'joint'
    stochastic: ClassVar[bool] = False
    #: Every covariance is exactly symmetric (the same bits at (i, j) and (j, i)): the
    #: prediction adds a symmetric 2×2 and scales the residual's row and column by the same
    #: factor, activation copies symmetric blocks, a depth's downdate is ``Z + cs(−cs)ᵀ``
    #: (IEEE products commute) and a ping's is symmetrized; the pipeline's guard relies on it
    #: (:func:`~wiener_mapping.stream.guard.healthy`).
    exact_symmetry: ClassVar[bool] = True

    def __init__(self, model: LocalBasis, process_noise: object, measurement_variance: float, *,
                 gate: float | None = None, saturation: float | None = None,
                 residual_std: float = 0.0, residual_length: float = 2.0,
                 linearization: str = 'point', hysteresis: float = 0.5,
                 jacobian_lag: float = 0.0, blur_jacobian: bool = False,
                 residual_kernel: str = 'exponential', residual_beam_std: float = 0.0) -> None:
        if not isinstance(model, LocalBasis):
            msg = f'model: the local filter needs a LocalBasis, got {type(model).__name__}'
            raise ValidationError(msg)
        self.model = model
        self.process_noise = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
        readonly(self.process_noise)
        self.measurement_variance = as_positive(measurement_variance, 'measurement_variance')
        self.gate = None if gate is None else as_positive(gate, 'gate')
        self.saturation = None if saturation is None else as_positive(saturation, 'saturation')
        self.residual_std = as_positive(residual_std, 'residual_std', allow_zero=True)
        self.residual_length = as_positive(residual_length, 'residual_length')
        if linearization not in LINEARIZATIONS:
            msg = f'linearization: expected one of {", ".join(LINEARIZATIONS)}, got {linearization!r}'
            raise ValidationError(msg)
        self.linearization = linearization
        self.hysteresis = as_positive(hysteresis, 'hysteresis', allow_zero=True)
        self.jacobian_lag = as_positive(jacobian_lag, 'jacobian_lag', allow_zero=True)
        self.blur_jacobian = bool(blur_jacobian)
        if residual_kernel not in RESIDUAL_KERNELS:
            msg = (f'residual_kernel: expected one of {", ".join(RESIDUAL_KERNELS)}, got '
                   f'{residual_kernel!r}')
            raise ValidationError(msg)
        self.residual_kernel = residual_kernel
        self.residual_beam_std = as_positive(residual_beam_std, 'residual_beam_std',
                                             allow_zero=True)
        self._tile_width = np.array([float(model.tile_rects[t, 1] - model.tile_rects[t, 0])
                                     for t in range(model.tiles)])
        self._hysteresis_m = self.hysteresis * float(self._tile_width.max())
        # (active tiles, x, y, spread, margin) of the last activation at a position: a state
        # with these tiles within the margin keeps them (_remember_reach); a pure function
        # of its arguments, so any state may use it
        self._reach_memo: tuple[tuple[int, ...], float, float, float, float] | None = None
        self._geometry_memo: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------------ interface
    def initial(self, prior: FilterPrior, batch_shape: tuple[int, ...] = ()) -> LocalState:
        """The state at the first depth: ``d0`` and the position from ``prior``, every bump at
        its prior. ``prior.theta_mean`` is ``(K,)``; ``prior.theta_cov`` the ``(K,)`` variances
        of the independent prior (or a ``(K, K)`` matrix whose diagonal is used)."""
        if tuple(batch_shape) != ():
            msg = f'batch_shape: the local filter runs one survey at a time, got {batch_shape!r}'
            raise ValidationError(msg)
        if not isinstance(prior, FilterPrior):
            msg = f'prior: expected a FilterPrior, got {type(prior).__name__}'
            raise ValidationError(msg)
        k = self.model.size
        th = as_float_array(prior.theta_mean, 'prior.theta_mean', shape=(k,))
        var = as_float_array(prior.theta_cov, 'prior.theta_cov', ndim=None)
        if var.shape == (k, k):
            var = np.diagonal(var).copy()
        if var.shape != (k,) or np.any(var <= 0.0):
            msg = (f'prior.theta_cov: expected {k} positive variances (or a {k} x {k} matrix), '
                   f'got shape {var.shape}')
            raise ValidationError(msg)
        mx = as_float_array(prior.position_mean, 'prior.position_mean', shape=(2,))
        px = as_covariance(prior.position_cov, 'prior.position_cov', 2, allow_singular=True)
        self._prior_mean, self._prior_var = th.copy(), var.copy()
        readonly(self._prior_mean, self._prior_var)
        z = np.zeros(FIXED)
        z[:2] = mx
        z[_D0] = th[0]
        Z = np.zeros((FIXED, FIXED))
        Z[:2, :2] = px
        Z[_D0, _D0] = var[0]
        # without a residual b stays at zero with a unit variance and no regressor
        Z[_B, _B] = self.residual_std ** 2 if self.residual_std > 0 else 1.0
        readonly(z, Z)
        empty = np.zeros(0, dtype=np.int64)
        readonly(empty)
        return self._activate(LocalState(z, Z, empty, (), MappingProxyType({})))

    def predict(self, state: LocalState, displacement: object, dt: object,
                extra_variance: object = 0.0) -> LocalState:
        """Time update: ``m += d``, ``P += Q·dt + extra·I``; the residual decays over ``|d|``."""
        d = check_displacement(displacement, ())
        dt_ = check_step(dt, ())
        extra = check_extra_variance(extra_variance, ())
        z = state.mean.copy()
        z[:2] += d
        Z = state.cov.copy()
        Z[:2, :2] += position_noise(self.process_noise, dt_, extra)
        if self.residual_std > 0.0:
            rho = math.exp(-math.hypot(float(d[0]), float(d[1])) / self.residual_length)
            z[_B] *= rho
            Z[_B, :] *= rho
            Z[:, _B] *= rho
            Z[_B, _B] += (1.0 - rho * rho) * self.residual_std ** 2
        readonly(z, Z)
        clock = state.clock + float(dt_)
        out = replace(state, mean=z, cov=Z, clock=clock)
        if self.jacobian_lag > 0.0:
            out = replace(out, snapshots=self._snapshots(out))
        return out

    def update(self, state: LocalState, depth: object,
               variance: object | None = None) -> tuple[LocalState, UpdateInfo]:
        """Activation, then the joint update with depth y (m) of variance σv² (m²)."""
        y = check_depth(depth, ())
        r = check_variance(variance, self.measurement_variance, ())
        st = self._activate(state)
        z, Z = st.mean, st.cov
        m, P = z[:2], Z[:2, :2]
        spread = REACH_SIGMAS * math.sqrt(max(float(P[0, 0]), float(P[1, 1]), 0.0))
        cen, reach, w2 = self._geometry(st.features)
        # the bumps within reach (LocalBasis.support, on the active bumps' cached geometry)
        sup = np.flatnonzero((cen[:, 0] - float(m[0])) ** 2 + (cen[:, 1] - float(m[1])) ** 2
                             <= (reach + spread) ** 2)
        f = st.features[sup]
        point = self.linearization == 'point'
        eg, cov_g, grad = bump_moments(m, np.zeros((2, 2)) if point else P, cen[sup], w2[sup],
                                       pairs=not point)
        # regressors: d0, the residual b (when modelled) and the bumps within reach
        res = 1 if self.residual_std > 0.0 else 0
        lead = 1 + res
        k = lead + sup.size
        sel = np.empty(2 + k, dtype=np.int64)
        sel[:3] = (0, 1, _D0)
        if res:
            sel[3] = _B
        sel[2 + lead:] = FIXED + sup
        mu = np.ones(k)
        mu[lead:] = eg
        jac = np.zeros((k, 2))
        jac[lead:] = grad
        sig_phi = np.zeros((k, k))
        if cov_g is not None:
            sig_phi[lead:, lead:] = cov_g
        grad_x = None
        # the regressors' rows of Z (contiguous: cheaper than a column or an ix_ gather);
        # Z is symmetric, so Z[:, sel] = rows.T
        rows = Z[sel]
        Zs = rows[:, sel]
        if self.jacobian_lag > 0.0:
            lag_f = self._lagged(st)[f]
            grad_x = lag_f @ grad
            # Σθ of the bumps in reach: the trailing block of the regressors' covariance
            sig_f = np.ascontiguousarray(Zs[2 + lead:, 2 + lead:])
            r = r + float(lag_variance(grad.T[:, None, :], z[FIXED + sup] - lag_f, sig_f,
                                           P)[0, 0])
        v, _c, e, s, ok, ginv = joint_innovation(z[sel], Zs, mu, sig_phi, jac,
                                                 y, r, self.gate, self.saturation, (),
                                                 gradient=grad_x)
        info = UpdateInfo(e, s, ok)
        if ginv is None:
            return st, info
        z2, Z2 = apply_gain(z, Z, v @ rows, ginv, e)
        readonly(z2, Z2)
        return replace(st, mean=z2, cov=Z2), info

    def update_points(self, state: LocalState, depths: object, offsets: object,
                      variances: object | None = None,
                      errors: PingErrors | None = None) -> tuple[LocalState, UpdateInfo]:
        """Activation over the swath, then one vector update with the B depths of a ping
        (docs/multibeam.md §3, §8).

        ``y_i = h_θ(x + o_i) + v_i`` with offsets ``o_i`` (m, map frame) and noise variances
        ``variances[i]`` (m²). The tiles near every footprint are activated (not only those
        near the vehicle), and the regressors of beam i are ``d0``, the bumps within reach of
        any footprint at the shifted centres ``c − o_i`` (docs/multibeam.md §7.2) and, with a
        residual, ``b`` with weight ``ρ_i = k(|o_i|)`` (``k(r) = exp(−r/λ)``, or the Matérn-3/2
        correlation with ``residual_kernel='matern32'``): ``b`` is the unresolved relief
        under the vehicle, and a footprint ``|o_i|`` away sees it correlated by ``ρ_i``, plus
        its own part of covariance ``σ_b²(k(|o_i − o_j|) − ρ_iρ_j)`` between beams
        (docs/multibeam.md §8). With ``residual_beam_std`` σ_n each beam's variance grows by
        σ_n², independently between the beams (docs/multibeam.md §15.3). For one beam at zero
        offset and σ_n = 0 this is :meth:`update` (to rounding), which has no σ_n. ``errors`` and the robustness per beam as for
        :meth:`~wiener_mapping.filters.joint.JointFilter.update_points`. With ``blur_jacobian``
        the gradients that regress the depths on the position (and the lag's variance) are
        ``E[∇h(x + o_i)]`` over ``x ~ N(m, P)`` (docs/multibeam.md §14).
        """
        y, o, r = check_ping(depths, offsets, variances, self.measurement_variance, ())
        errs = check_errors(errors, y.shape[-1])
        # the reach of the swath from a cover of its footprints: a bump within reach of a
        # footprint is within reach + slack of the cover (the triangle inequality)
        cover, slack = footprint_cover(o, COVER_SPACING)
        st = self._activate(state, offsets=cover, slack=slack)
        z, Z = st.mean, st.cov
        m, P = z[:2], Z[:2, :2]
        spread = REACH_SIGMAS * math.sqrt(max(float(P[0, 0]), float(P[1, 1]), 0.0))
        # the bumps within reach of the cover (LocalBasis.support_points, on the active bumps'
        # cached geometry)
        cen, reach, w2a = self._geometry(st.features)
        pts = m + cover
        dx = cen[:, 0:1] - pts[:, 0]
        dy = cen[:, 1:2] - pts[:, 1]
        lim = reach + (spread + slack)
        sup = np.flatnonzero((dx * dx + dy * dy).min(axis=1, initial=np.inf) <= lim * lim)
        f = st.features[sup]
        point = self.linearization == 'point'
        cs, w2 = cen[sup], w2a[sup]
        # the position's regressors: the bumps' gradients at m, or averaged over N(m, P)
        mo = BumpPointSet(cs, w2, m, np.zeros((2, 2)) if point else P, o, pairs=not point,
                          gradient_cov=P if point and self.blur_jacobian else None)
        gp = mo.gradient_planes                                         # (2, B, n)
        # the regressors: x, the map [d0, bumps] and, with a residual, b; the regressors'
        # rows of Z (contiguous: cheaper than a column or an ix_ gather; Z is symmetric)
        idx = np.concatenate(([_D0], FIXED + sup))
        res = self.residual_std > 0.0
        sel = np.concatenate(((0, 1), idx, [_B])) if res else np.concatenate(((0, 1), idx))
        rows = Z[sel]                                                   # (2 + k (+1), N)
        theta = z[idx]
        Zmap = rows[2:2 + idx.size][:, idx]
        if self.jacobian_lag > 0.0:
            lag_b = self._lagged(st)[f]
            g = (gp @ lag_b).T                                          # (B, 2); d0 has none
            # d0 has no gradient: the lag's variance over the bumps' block only
            lag_cov = lag_variance(gp, theta[1:] - lag_b, Zmap[1:, 1:], P)
        else:
            g = (gp @ theta[1:]).T                                      # (B, 2)
            lag_cov = None
        ey = mo.mean @ theta + gp[0] @ rows[0, idx[1:]] + gp[1] @ rows[1, idx[1:]]
        D = mo.residual_covariance(theta, Zmap)
        if lag_cov is not None:
            D = D + lag_cov
        V = np.empty((o.shape[0], sel.size))                            # (B, 2 + k (+1))
        V[:, :2] = g
        V[:, 2:2 + idx.size] = mo.mean
        if res:
            sb2 = self.residual_std ** 2
            ox, oy = o[:, 0], o[:, 1]
            rho = self._residual_correlation(np.sqrt(ox * ox + oy * oy))
            V[:, -1] = rho
            ey = ey + rho * z[_B]
            # k(|o_i − o_j|) in place (B × B; np.hypot costs several times more)
            gap = ox[:, None] - ox
            gap *= gap
            dy = oy[:, None] - oy
            dy *= dy
            gap += dy
            np.sqrt(gap, out=gap)
            gap = self._residual_correlation(gap)
            gap -= np.outer(rho, rho)
            gap *= sb2
            D = D + gap
        if self.residual_beam_std > 0.0:     # a residual of each beam's own (§15.3)
            D = D + np.diag(np.full(o.shape[0], self.residual_beam_std ** 2))
        # Cov(z, y) (N, B) C-ordered: the regressors' rows of it are a contiguous gather, and
        # ping_update copies it into the triangular solve's column order without transposing
        c = rows.T @ V.T
        S = c[sel].T @ V.T + D
        if errs is not None:
            diag, dense = error_covariance(errs, g)
            r = r + diag
            if dense is not None:
                S = S + dense
        z2, Z2, info = ping_update(z, Z, c, S, y - ey, r, self.gate, self.saturation, ())
        if z2 is None or Z2 is None:
            return st, info
        readonly(z2, Z2)
        return replace(st, mean=z2, cov=Z2), info

    def _residual_correlation(self, r: np.ndarray) -> np.ndarray:
        """``k(r)`` of the residual between footprints ``r`` (m) apart (``residual_kernel``),
        overwriting ``r``: ``exp(−r/λ)`` or ``(1 + √3 r/λ) exp(−√3 r/λ)``."""
        if self.residual_kernel == 'exponential':
            r *= -1.0 / self.residual_length
            return np.exp(r, out=r)
        r *= math.sqrt(3.0) / self.residual_length
        e = np.exp(-r)
        r += 1.0
        r *= e
        return r

    def summary(self, state: LocalState) -> Gaussian:
        """Position and the *active* part of the map: θ = ``[d0, θ_active]`` with its covariance
        and cross-covariance (:meth:`map_blocks` gives the whole map)."""
        z, Z = state.mean, state.cov
        return Gaussian(z[:2], Z[:2, :2], z[_D0:], Z[_D0:, _D0:], Z[:2, _D0:])

    # ------------------------------------------------------------------------ the map
    def map_blocks(self, state: LocalState) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The map as independent blocks ``(features, mean, cov)``: ``d0`` with the active
        bumps (one joint block), then every stored tile (for :meth:`LocalBasis.map_moments`)."""
        z, Z = state.mean, state.cov
        blocks = [(np.r_[0, state.features], z[_D0:], Z[_D0:, _D0:])]
        for t, (mu, cov) in state.stored.items():
            blocks.append((self.model.tile_features(t), mu, cov))
        return blocks

    def map_mean(self, state: LocalState) -> np.ndarray:
        """θ̂ of every feature ``(K,)``: stored and active tiles, the prior elsewhere."""
        th = self._prior_mean.copy()
        th[0] = state.mean[_D0]
        for t, (mu, _cov) in state.stored.items():
            a, b = self.model.tile_slices[t]
            th[a:b] = mu
        th[state.features] = state.mean[FIXED:]
        return th

    # ------------------------------------------------------------------------ internals
    def _activate(self, state: LocalState, offsets: np.ndarray | None = None,
                  slack: float = 0.0) -> LocalState:
        """Bring the tiles near the position (and within ``slack`` more of ``position +
        offsets``, a ping's footprints, when given) into the state and retire those beyond
        reach."""
        z, Z = state.mean, state.cov
        P = Z[:2, :2]
        spread = REACH_SIGMAS * math.sqrt(max(float(P[0, 0]), float(P[1, 1]), 0.0)) + slack
        wide = spread + self._hysteresis_m
        have = state.tiles
        x, y = float(z[0]), float(z[1])
        memo = self._reach_memo
        if (offsets is None and memo is not None and memo[0] == have
                and math.hypot(x - memo[1], y - memo[2]) + abs(spread - memo[3])
                < memo[4] - 1e-9):      # 1 nm of slack for the rounding of the distances
            return state
        # the reach and the hysteresis' wider reach from one pass over the lattices
        pts = z[:2] if offsets is None else np.vstack((z[:2], z[:2] + offsets))
        pad = REACH_PAD if offsets is None else 0.0
        ids, base, d2 = self.model.tile_reach(pts, wide + pad)
        need_l = np.sort(ids[d2 <= (base + spread) ** 2]).tolist()
        keep_far = set(ids[d2 <= (base + wide) ** 2].tolist())
        have_set = set(have)
        add = [t for t in need_l if t not in have_set]
        # keep_far ⊇ need: a needed tile is never dropped
        drop = [t for t in have if t not in keep_far]
        if offsets is None:
            self._remember_reach(state if not add and not drop else None, have, add, drop,
                                 x, y, spread, wide, ids, base, d2)
        if not add and not drop:
            return state
        stored = dict(state.stored)
        keep_idx = list(range(FIXED))
        tiles: list[int] = []
        feats: list[np.ndarray] = []
        off = FIXED
        for t in have:
            a, b = self.model.tile_slices[t]
            n = int(b - a)
            if t in drop:
                mu = z[off:off + n].copy()
                cov = Z[off:off + n, off:off + n].copy()
                readonly(mu, cov)
                stored[t] = (mu, cov)
            else:
                keep_idx.extend(range(off, off + n))
                tiles.append(t)
                feats.append(np.arange(a, b))
            off += n
        if drop:
            ki = np.array(keep_idx)
            z_keep, Z_keep = z[ki], Z[np.ix_(ki, ki)]
        else:                    # only additions: the kept part is the leading block
            z_keep, Z_keep = z, Z
        new_means, new_covs = [], []
        for t in add:
            a, b = self.model.tile_slices[t]
            if t in stored:
                mu, cov = stored.pop(t)
            else:
                mu = self._prior_mean[a:b]
                cov = np.diag(self._prior_var[a:b])
            new_means.append(mu)
            new_covs.append(cov)
            tiles.append(t)
            feats.append(np.arange(a, b))
        n0 = z_keep.shape[0]
        n1 = n0 + sum(m.shape[0] for m in new_means)
        z2 = np.empty(n1)
        z2[:n0] = z_keep
        Z2 = np.zeros((n1, n1))
        Z2[:n0, :n0] = Z_keep
        off = n0
        for mu, cov in zip(new_means, new_covs):
            n = mu.shape[0]
            z2[off:off + n] = mu
            Z2[off:off + n, off:off + n] = cov
            off += n
        features = np.concatenate(feats) if feats else np.zeros(0, dtype=np.int64)
        readonly(z2, Z2, features)
        return replace(state, mean=z2, cov=Z2, features=features, tiles=tuple(tiles),
                       stored=MappingProxyType(stored))

    def _geometry(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres ``(n, 2)`` (m), ``SUPPORT_WIDTHS·w`` ``(n,)`` (m) and ``w²`` ``(n,)`` (m²) of
        the active bumps ``features``: gathered once per active set (the array changes only
        when tiles enter or leave) instead of at every depth."""
        memo = self._geometry_memo
        if memo is None or memo[0] is not features:
            w = self.model.widths[features - 1]
            memo = (features, self.model.centres[features - 1], SUPPORT_WIDTHS * w, w * w)
            self._geometry_memo = memo
        return memo[1], memo[2], memo[3]

    def _remember_reach(self, same: LocalState | None, have: tuple[int, ...], add: list[int],
                        drop: list[int], x: float, y: float, spread: float, wide: float,
                        ids: np.ndarray, base: np.ndarray, d2: np.ndarray) -> None:
        """Memoize that the active set after this activation at ``(x, y)`` (m) with the reach
        ``spread`` stays as it is while the position and the reach move by less than ``μ``:
        the smallest distance (m) of an inactive tile beyond the reach and of an active tile
        within the hysteresis' reach ``wide`` from that reach (a tile's distance moves by at
        most ``|Δm|``, the reaches by ``|Δspread|``; tiles not listed by ``tile_reach`` are
        ``REACH_PAD`` beyond the wider reach). ``same`` is None when tiles were added or
        dropped (the new set is ``have`` less ``drop`` plus ``add``, in state order)."""
        tiles = have if same is not None else \
            tuple(t for t in have if t not in set(drop)) + tuple(add)
        d = np.sqrt(d2)
        active = np.isin(ids, np.fromiter(tiles, dtype=np.int64, count=len(tiles)))
        mu = REACH_PAD
        if active.any():
            mu = min(mu, float((base[active] + wide - d[active]).min()))
        if not active.all():
            mu = min(mu, float((d[~active] - base[~active] - spread).min()))
        self._reach_memo = (tiles, x, y, spread, max(mu, 0.0))

    def _snapshots(self, state: LocalState) -> tuple[tuple[float, np.ndarray], ...]:
        """``state.snapshots`` with θ̂ of the whole map added every ``L/SNAPSHOTS_PER_LAG``
        seconds, without those older than the newest one at least ``L`` old."""
        snaps = state.snapshots
        t = state.clock
        if not snaps or t - snaps[-1][0] >= self.jacobian_lag / SNAPSHOTS_PER_LAG:
            th = self.map_mean(state)
            readonly(th)
            snaps = snaps + ((t, th),)
        old = [i for i, (ts, _th) in enumerate(snaps) if ts <= t - self.jacobian_lag]
        return snaps[old[-1]:] if old else snaps

    def _lagged(self, state: LocalState) -> np.ndarray:
        """θ̂ ``(K,)`` as it was at least ``L`` seconds ago: the newest snapshot that old, the
        prior mean before the first (what was known before the survey)."""
        t = state.clock - self.jacobian_lag
        for ts, th in reversed(state.snapshots):
            if ts <= t:
                return th
        return self._prior_mean

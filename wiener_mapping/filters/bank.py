"""A permanent bank of joint filters: a Gaussian sum over ``z = [x; θ]`` (docs/bank.md).

The joint filter (:mod:`wiener_mapping.filters.joint`) carries one Gaussian of the position and
the map. Where the seabed curves under the position uncertainty, the posterior of x is not one
Gaussian, and a single affine update can slide confidently into a wrong mode
(docs/health.md §5.7). :class:`JointBankFilter` keeps a weighted sum of joint Gaussians
``p(z) ≈ Σ_i w_i N(z; z_i, Z_i)``, all components in one batched state of the joint filter
(leading component axis), so every update is the joint filter's own update, once for all::

    log w_i += log[(1 − ε) N(e_i; 0, s_i) + ε / W]        (the predictive likelihood, robust)

Before each measurement update a component whose relief nonlinearity
``η_i = θ̂ᵀΣφθ̂ − gᵀPg`` (the variance of the depth over ``N(m, P)`` that the linearization
misses, m²) exceeds ``split_threshold · σv²`` is split along the eigen-axes of its ``P`` into
3 × 3 children that keep the component's mean and covariance exactly (docs/bank.md §2); after
it, components below ``e^−prune`` times the best weight are dropped, components within
``merge_distance`` (Mahalanobis, in the heavier one's P) of a heavier one are merged into it
by moment matching, and at most ``components`` are kept.

The published Gaussian (:meth:`JointBankFilter.summary`) is the mixture's mean and covariance
over ``[x; θ]``, and the innovation it reports the mixture's predictive one (docs/bank.md §4).
The pipeline's relocalization runs with the bank: its hypotheses are joint filters seeded from
the mixture's moments (:meth:`JointBankFilter.as_joint`), the winner comes back as a bank of one
component (:meth:`JointBankFilter.from_joint`, docs/bank.md §5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.base import FilterPrior, Gaussian, UpdateInfo, readonly
from wiener_mapping.filters.exceedance import mixture_exceedance
from wiener_mapping.filters.inputs import check_variance, dot, frobenius, matvec, vecmat
from wiener_mapping.filters.joint import JointFilter, JointState
from wiener_mapping.validation import as_positive

_LOG_2PI = math.log(2.0 * math.pi)

#: What the filter publishes: the whole mixture's moments, or those of its heaviest mode.
PUBLISH = ('mixture', 'mode')
#: Mahalanobis distance (in the heaviest component's position covariance) within which a
#: component belongs to the heaviest mode.
MODE_DISTANCE = 3.0

#: Children of a split along one axis: offsets in standard deviations of that axis and their
#: weights. With the child variance fraction ``c`` the offsets ``±√(3(1 − c))`` and weights
#: ``1/6, 2/3, 1/6`` (the three-point Gauss–Hermite rule) keep the mean and the variance
#: exactly: ``c + (1 − c) = 1`` (docs/bank.md §2).
SPLIT_CHILD_VARIANCE = 0.25
_SPLIT_OFFSETS = math.sqrt(3.0 * (1.0 - SPLIT_CHILD_VARIANCE)) * np.array([-1.0, 0.0, 1.0])
_SPLIT_WEIGHTS = np.array([1.0, 4.0, 1.0]) / 6.0


def robust_loglik(innovation: np.ndarray, variance: np.ndarray, outlier_probability: float,
                  outlier_width: float) -> np.ndarray:
    """``log[(1 − ε) N(e; 0, s) + ε / W]`` per component or hypothesis (e, s in m, m²)."""
    e = np.asarray(innovation, dtype=float)
    s = np.asarray(variance, dtype=float)
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        inlier = math.log1p(-outlier_probability) - 0.5 * (_LOG_2PI + np.log(s) + e * e / s)
    outlier = math.log(outlier_probability / outlier_width) if outlier_probability > 0 else -np.inf
    out = np.logaddexp(inlier, outlier)
    return np.where(np.isfinite(out), out, -np.inf)


@dataclass(frozen=True, eq=False, slots=True)
class BankState:
    """State of a :class:`JointBankFilter` (read-only arrays).

    Attributes:
        components: the joint filter's state batched over the ``M`` components
            (``mean`` ``(M, 2+K)``, ``cov`` ``(M, 2+K, 2+K)``).
        log_weights: ``(M,)`` normalized log-weights (``logsumexp = 0``).
    """

    components: JointState
    log_weights: np.ndarray

    @property
    def size(self) -> int:
        """Number of components."""
        return int(self.log_weights.shape[0])

    @property
    def dominant(self) -> int:
        """Index of the heaviest component."""
        return int(np.argmax(self.log_weights))


class JointBankFilter:
    """A Gaussian sum of joint filters (module docstring, docs/bank.md).

    Args:
        inner: the joint filter every component runs (its gate, saturation, noise).
        components: most components kept (≥ 1; 1 is the joint filter with weights).
        split_threshold: split a component when its relief nonlinearity exceeds this many
            σv² (> 0).
        prune: log-weight below the best at which a component is dropped (> 0).
        merge_distance: Mahalanobis distance (in the heavier component's position
            covariance) below which two components are merged (≥ 0).
        outlier_probability: ε of the robust likelihood of the weights (0 ≤ ε < 1).
        outlier_width: W (m) of its uniform outlier density.
        map_ratio: split only where the map's share of the depth variance is below this
            multiple of the nonlinearity (> 0; inf: wherever the nonlinearity calls for it).
        publish: ``'mixture'`` (the whole mixture's moments) or ``'mode'`` (the moments of the
            components within :data:`MODE_DISTANCE` of the heaviest one, docs/bank.md §4).
    """

    name: ClassVar[str] = 'joint_bank'
    stochastic: ClassVar[bool] = False
    #: carries competing positions itself (the pipeline relocalizes it through its joint
    #: filter, docs/bank.md §5)
    multimodal: ClassVar[bool] = True

    def __init__(self, inner: JointFilter, components: int, split_threshold: float, prune: float,
                 merge_distance: float, outlier_probability: float = 0.02,
                 outlier_width: float = 20.0, map_ratio: float = math.inf,
                 publish: str = 'mixture') -> None:
        if not isinstance(inner, JointFilter):
            msg = f'inner: expected a JointFilter, got {type(inner).__name__}'
            raise ValidationError(msg)
        if int(components) < 1:
            msg = f'components: expected at least 1, got {components}'
            raise ValidationError(msg)
        if not 0.0 <= float(outlier_probability) < 1.0:
            msg = f'outlier_probability: expected 0 <= p < 1, got {outlier_probability}'
            raise ValidationError(msg)
        if not float(merge_distance) >= 0.0:
            msg = f'merge_distance: expected a non-negative distance, got {merge_distance}'
            raise ValidationError(msg)
        if publish not in PUBLISH:
            msg = f'publish: expected one of {", ".join(PUBLISH)}, got {publish!r}'
            raise ValidationError(msg)
        self.publish = publish
        self.inner = inner
        # the joint filter adds the relief above the basis's cut-off to every depth's variance
        self._unresolved_var = (float(inner.model.unresolved_variance())  # type: ignore[attr-defined]
                                if inner.unresolved else 0.0)
        self.model = inner.model
        self.process_noise = inner.process_noise
        self.measurement_variance = inner.measurement_variance
        self.components = int(components)
        self.split_threshold = as_positive(split_threshold, 'split_threshold')
        self.prune = as_positive(prune, 'prune')
        self.merge_distance = float(merge_distance)
        self.outlier_probability = float(outlier_probability)
        self.outlier_width = as_positive(outlier_width, 'outlier_width')
        if not float(map_ratio) > 0.0:
            msg = f'map_ratio: expected a positive number (or inf), got {map_ratio}'
            raise ValidationError(msg)
        self.map_ratio = float(map_ratio)
        #: splits and merges so far (diagnostics)
        self.splits = 0
        self.merges = 0

    def initial(self, prior: FilterPrior, batch_shape: tuple[int, ...] = ()) -> BankState:
        """One component: the joint filter's prior, weight 1 (no batch axes: one run)."""
        if tuple(batch_shape):
            msg = 'joint_bank: runs one survey at a time (no batch axes)'
            raise ValidationError(msg)
        one = self.inner.initial(prior)
        z, Z = one.mean[None], one.cov[None]
        lw = np.zeros(1)
        readonly(z, Z, lw)
        return BankState(JointState(z, Z), lw)

    def predict(self, state: BankState, displacement: object, dt: object,
                extra_variance: object = 0.0) -> BankState:
        """Every component's time update (the joint filter's); the weights are unchanged."""
        return BankState(self.inner.predict(state.components, displacement, dt, extra_variance),
                         state.log_weights)

    def update(self, state: BankState, depth: object,
               variance: object | None = None) -> tuple[BankState, UpdateInfo]:
        """Split, update every component with depth y (m), reweight, prune and merge.

        Returns the new state and the dominant component's innovation, variance and gate flag
        (floats).
        """
        r = check_variance(variance, self.measurement_variance, ())
        state = self.split(state, float(r) + self._unresolved_var)
        comp, info = self.inner.update(state.components, np.full(state.size, depth),
                                       None if variance is None else np.full(state.size, r))
        lw = state.log_weights + robust_loglik(info.innovation, info.innovation_var,
                                               self.outlier_probability, self.outlier_width)
        return self.reduce(comp, lw), self._predictive(state.log_weights, info)

    def update_points(self, state: BankState, depths: object, offsets: object,
                      variances: object | None = None,
                      errors: object | None = None) -> tuple[BankState, UpdateInfo]:
        """Every component's ping update (the joint filter's); weights from the beams' robust
        likelihoods at their marginal variances ``S_ii`` (beam correlations ignored in the
        weights only, docs/bank.md §3). No split (the nonlinearity is the single beam's)."""
        n = state.size
        y = np.broadcast_to(np.asarray(depths, dtype=float), (n, np.shape(depths)[-1]))
        o = np.broadcast_to(np.asarray(offsets, dtype=float), (n, *np.shape(offsets)[-2:]))
        r = None if variances is None else np.broadcast_to(np.asarray(variances, dtype=float),
                                                           y.shape)
        comp, info = self.inner.update_points(state.components, y, o, r, errors)
        e = np.asarray(info.innovation, dtype=float)
        s = np.asarray(info.innovation_var, dtype=float)
        ll = robust_loglik(e, s, self.outlier_probability, self.outlier_width).sum(axis=-1)
        lw = state.log_weights + ll
        return self.reduce(comp, lw), self._predictive(state.log_weights, info)   # per beam

    def _predictive(self, log_weights: np.ndarray, info: UpdateInfo) -> UpdateInfo:
        """The mixture's predictive innovation of a depth from the components' ``e_i``, ``s_i``
        and prior weights: ``e = Σ w_i e_i``, ``s = Σ w_i (s_i + (e_i − e)²)``; the gate flag
        of the joint filter's gate on ``e/√s`` (docs/bank.md §4). Floats for one depth
        (``e_i`` of shape ``(M,)``), arrays per beam for a ping (``(M, B)``)."""
        w = np.exp(log_weights - log_weights.max())
        w = w / w.sum()
        e_i = np.asarray(info.innovation, dtype=float)
        s_i = np.asarray(info.innovation_var, dtype=float)
        e = w @ e_i
        s = w @ (s_i + (e_i - e) ** 2)
        gate = self.inner.gate
        ok = np.ones(np.shape(e), dtype=bool) if gate is None else np.abs(e) <= gate * np.sqrt(s)
        if e_i.ndim == 1:
            return UpdateInfo(float(e), float(s), bool(ok))
        return UpdateInfo(e, s, ok)

    def summary(self, state: BankState) -> Gaussian:
        """The mixture's moments over ``[x; θ]`` (:meth:`mixture_moments`, docs/bank.md §4): a
        split keeps them, so splitting alone never moves the published estimate or widens its
        covariance; where the modes part, the covariance grows with their spread."""
        if state.size == 1:
            z, Z = state.components.mean[0], state.components.cov[0]
        else:
            if self.publish == 'mode':
                state = self.mode(state)
            z, Z = self.mixture_moments(state)
            readonly(z, Z)
        return Gaussian(z[:2], Z[:2, :2], z[2:], Z[2:, 2:], Z[:2, 2:])

    def position_exceedance(self, state: BankState, radius: float) -> float:
        """The probability that the position lies farther than ``radius`` (m) from the
        published one (:meth:`summary`), by the whole mixture: ``Σ_i w_i P(‖x_i − x̂‖ > r)``
        with ``x_i ~ N(m_i, P_i)``, each term exact
        (:func:`~wiener_mapping.filters.exceedance.mixture_exceedance`, docs/bank.md §4). What
        the health monitor's accuracy test reads (docs/health.md §2): two close children that
        part keep it small while the moment-matched covariance grows with their spread; modes
        far apart put the published position between them and it near 1."""
        comp = state.components
        return mixture_exceedance(np.exp(state.log_weights), comp.mean[:, :2],
                                  comp.cov[:, :2, :2], self.summary(state).position, radius)

    @staticmethod
    def mode(state: BankState) -> BankState:
        """The heaviest component with every component whose position lies within
        :data:`MODE_DISTANCE` (Mahalanobis, in the heaviest one's P) of it, weights
        renormalized (docs/bank.md §4)."""
        z, Z = state.components.mean, state.components.cov
        b = state.dominant
        d = z[:, :2] - z[b, :2]
        L = np.linalg.cholesky(Z[b, :2, :2])
        u = np.linalg.solve(L, d.T)
        near = np.flatnonzero(np.einsum('ij,ij->j', u, u) <= MODE_DISTANCE ** 2)
        lw = state.log_weights[near]
        return BankState(JointState(z[near], Z[near]), lw - np.logaddexp.reduce(lw))

    def as_joint(self, state: BankState) -> JointState:
        """The mixture as one unbatched joint Gaussian (its moments, :meth:`mixture_moments`):
        what the pipeline's relocalization seeds from (docs/bank.md §5)."""
        if state.size == 1:
            z, Z = np.array(state.components.mean[0]), np.array(state.components.cov[0])
        else:
            z, Z = self.mixture_moments(state)
        readonly(z, Z)
        return JointState(z, Z)

    @staticmethod
    def from_joint(state: JointState) -> BankState:
        """One unbatched joint Gaussian as a bank of one component (weight 1)."""
        z, Z = np.array(state.mean)[None], np.array(state.cov)[None]
        lw = np.zeros(1)
        readonly(z, Z, lw)
        return BankState(JointState(z, Z), lw)

    @staticmethod
    def mixture_moments(state: BankState) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(2+K,)`` and covariance ``(2+K, 2+K)`` of the whole mixture over ``[x; θ]``:
        ``Σ w_i z_i`` and ``Σ w_i (Z_i + (z_i − z̄)(z_i − z̄)ᵀ)`` (m, m²)."""
        z, Z = state.components.mean, state.components.cov
        w = np.exp(state.log_weights)
        w = w / w.sum()
        mean = w @ z
        d = z - mean
        cov = np.einsum('n,nij->ij', w, Z) + np.einsum('n,ni,nj->ij', w, d, d)
        return mean, 0.5 * (cov + cov.T)

    def nonlinearity(self, state: BankState) -> tuple[np.ndarray, np.ndarray]:
        """Per component ``(M,)``: the relief nonlinearity ``η = θ̂ᵀΣφθ̂ − gᵀPg`` (m²,
        ``g = Cᵀθ̂``), the variance of the mean seabed's depth over ``N(m, P)`` beyond its
        linearization, and the map's share of the depth variance ``μφᵀΣθμφ + tr(ΣφΣθ)`` (m²)
        (docs/bank.md §2)."""
        z, Z = state.components.mean, state.components.cov
        theta, P, sig = z[:, 2:], Z[:, :2, :2], Z[:, 2:, 2:]
        mo = self.model.point_moments(z[:, :2], P, check=False)
        g = vecmat(theta, mo.jacobian)
        eta = dot(theta, matvec(mo.cov, theta)) - dot(g, matvec(P, g))
        return eta, dot(mo.mean, matvec(sig, mo.mean)) + frobenius(mo.cov, sig)

    def split(self, state: BankState, r: float) -> BankState:
        """Split the components whose nonlinearity exceeds ``split_threshold · r``, heaviest
        first, while the bank has room for their 8 extra children (docs/bank.md §2)."""
        room = (self.components - state.size) // 8
        if room <= 0:
            return state
        eta, map_var = self.nonlinearity(state)
        # a position mode is told apart only where the map is known: elsewhere every child
        # adapts the map to its own position and the weights follow noise (docs/bank.md §2)
        wide = np.flatnonzero((eta > self.split_threshold * r)
                              & (map_var < self.map_ratio * eta))
        if wide.size == 0:
            return state
        wide = wide[np.argsort(-state.log_weights[wide])][:room]
        z, Z = state.components.mean, state.components.cov
        zs, Zs = z[wide], Z[wide]                                   # (S, N), (S, N, N)
        P = Zs[:, :2, :2]
        lam, U = np.linalg.eigh(P)                                  # P = U Λ Uᵀ
        lam = np.maximum(lam, 0.0)
        # the offsets δ = U √Λ a on the 3 × 3 grid a ∈ {−a₁, 0, a₁}², weights the products
        a = np.stack(np.meshgrid(_SPLIT_OFFSETS, _SPLIT_OFFSETS, indexing='ij'), -1).reshape(9, 2)
        lwa = np.log(np.outer(_SPLIT_WEIGHTS, _SPLIT_WEIGHTS).ravel())       # (9,)
        delta = np.einsum('sij,sj,cj->sci', U, np.sqrt(lam), a)            # (S, 9, 2)
        # the split acts on x; θ follows by regression: z_c = z + A δ, A = Z[:, :2] P⁻¹, and
        # Z_c = Z − (1 − c) A P Aᵀ = Z − (1 − c) Z[:, :2] P⁻¹ Z[:2, :]
        L = np.linalg.cholesky(P)
        B = np.linalg.solve(L, Zs[:, :2, :])                        # L⁻¹ Z[:2, :], (S, 2, N)
        A = np.swapaxes(np.linalg.solve(np.swapaxes(L, -1, -2), B), -1, -2)   # (S, N, 2)
        zc = zs[:, None, :] + np.einsum('sni,sci->scn', A, delta)
        down = (1.0 - SPLIT_CHILD_VARIANCE) * (np.swapaxes(B, -1, -2) @ B)
        Zc = Zs - down
        Zc = 0.5 * (Zc + np.swapaxes(Zc, -1, -2))
        keep = np.ones(state.size, dtype=bool)
        keep[wide] = False
        n = zs.shape[-1]
        z2 = np.concatenate((z[keep], zc.reshape(-1, n)))
        Z2 = np.concatenate((Z[keep], np.repeat(Zc, 9, axis=0)))
        lw2 = np.concatenate((state.log_weights[keep],
                              (state.log_weights[wide][:, None] + lwa).ravel()))
        self.splits += int(wide.size)
        readonly(z2, Z2, lw2)
        return BankState(JointState(z2, Z2), lw2)

    def reduce(self, comp: JointState, lw: np.ndarray) -> BankState:
        """Normalize, drop non-finite and light components, merge coinciding ones, cap."""
        z, Z = comp.mean, comp.cov
        ok = np.isfinite(lw) & np.isfinite(z).all(axis=-1)
        if not ok.any():            # nothing usable: the pipeline's guard undoes the update
            ok[:] = True
            lw = np.zeros_like(lw)
        best = float(lw[ok].max())
        keep = np.flatnonzero(ok & (lw >= best - self.prune))
        keep = keep[np.argsort(-lw[keep])]                          # heaviest first
        z, Z, lw = z[keep], Z[keep], lw[keep]
        if keep.size > 1 and self.merge_distance > 0.0:
            z, Z, lw = self._merge(z, Z, lw)
        z, Z, lw = z[:self.components], Z[:self.components], lw[:self.components]
        lw = lw - np.logaddexp.reduce(lw)
        z, Z, lw = np.ascontiguousarray(z), np.ascontiguousarray(Z), np.ascontiguousarray(lw)
        readonly(z, Z, lw)
        return BankState(JointState(z, Z), lw)

    def _merge(self, z: np.ndarray, Z: np.ndarray, lw: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Greedy moment-matching merge (components sorted heaviest first): every component
        within ``merge_distance`` of a heavier kept one joins it (docs/bank.md §3)."""
        n = lw.shape[0]
        pos = z[:, :2]
        L = np.linalg.cholesky(Z[:, :2, :2])
        # d2[i, j]: squared Mahalanobis distance of component j's position in component i's P
        diff = pos[None, :, :] - pos[:, None, :]                   # (n, n, 2)
        sol = np.linalg.solve(L[:, None], diff[..., None])[..., 0]
        d2 = np.einsum('ijk,ijk->ij', sol, sol)
        close = d2 < self.merge_distance ** 2
        if not close[np.triu_indices(n, 1)].any():
            return z, Z, lw
        owner = np.full(n, -1)
        for i in range(n):
            if owner[i] >= 0:
                continue
            owner[i] = i
            owner[(owner < 0) & close[i]] = i
        heads = np.flatnonzero(owner == np.arange(n))
        if heads.size == n:
            return z, Z, lw
        zs, Zs, lws = [], [], []
        for h in heads:
            members = np.flatnonzero(owner == h)
            if members.size == 1:
                zs.append(z[h])
                Zs.append(Z[h])
                lws.append(lw[h])
                continue
            lm = lw[members]
            top = float(lm.max())
            w = np.exp(lm - top)
            tot = float(w.sum())
            w /= tot
            zm = w @ z[members]
            d = z[members] - zm
            Zm = np.einsum('m,mij->ij', w, Z[members]) + np.einsum('m,mi,mj->ij', w, d, d)
            zs.append(zm)
            Zs.append(0.5 * (Zm + Zm.T))
            lws.append(top + math.log(tot))
            self.merges += int(members.size - 1)
        lw2 = np.array(lws)
        order = np.argsort(-lw2)
        return np.array(zs)[order], np.array(Zs)[order], lw2[order]


__all__ = ['BankState', 'JointBankFilter', 'MODE_DISTANCE', 'PUBLISH', 'SPLIT_CHILD_VARIANCE',
           'robust_loglik']

"""Survey refinement of the local (bump) map model: Gauss–Newton MAP over path, residual and map.

The online local filter (:mod:`wiener_mapping.filters.local`) linearizes each depth once, at
the position it has when the depth arrives, and then forgets the bumps that leave its active
set. Here the whole survey is one least-squares problem (docs/refinement.md §10):

* unknowns ``u_t = [x_t (2); b_t]`` per record sample (position in m, the along-track residual
  in m; without a residual ``u_t = x_t``) and the map ``θ = [d0; θ_bumps]`` over every bump
  that some depth reaches;
* the random-walk prior of the path and the Ornstein–Uhlenbeck prior of the residual (block
  tridiagonal in ``u``), the independent bump prior ``N(μθ0, diag τ²)``;
* the depths ``y_t = d0 + Σ_c θ_c g_c(x_t) + b_t + v_t``, each touching only the bumps within
  ``SUPPORT_WIDTHS`` widths of its position (as online); a multibeam ping is several depths of
  one sample, ``y_ti = d0 + Σ_c θ_c g_c(x_t + o_ti) + ρ_ti b_t + v_ti``, sharing its ``x_t``
  and ``b_t``, the beams' residuals beyond ``ρ_ti b_t`` correlated within the ping (each
  ping's rows whitened by the Cholesky factor of their covariance, docs/refinement.md
  §11–§11.2; a single beam is the case of one depth at offset 0).

Each Gauss–Newton iteration relinearizes every depth at the current estimate — what the
online filter cannot do — and solves the normal equations by a Schur complement onto the map:
the path block is banded (LAPACK ``pbtrf``), the border sparse, the map's Schur complement a
dense Cholesky of the touched bumps. A backtracking line search on the MAP cost keeps each
iteration a descent; robust weights are the joint filter's innovation saturation. The per-pose
covariances and θ's covariance come from the same factors at the solution (block Takahashi
recursion plus the Schur correction).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from scipy import sparse
from scipy.linalg import (LinAlgError, cho_factor, cho_solve, cho_solve_banded, lapack,
                          solve_triangular)
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from wiener_mapping.batch.smoother import (RefineCancelled, SurveyEstimate,
                                           block_tridiagonal_factor, check_start)
from wiener_mapping.errors import EstimatorError, ValidationError
from wiener_mapping.models.local import SUPPORT_WIDTHS, LocalBasis
from wiener_mapping.record import Record, Soundings
from wiener_mapping.validation import (as_covariance, as_float_array, as_int, as_positive)

__all__ = ['refine_local']

#: Variance floor (m²) of a step of the path or the residual (a pair with ``dt = 0`` or no
#: travel still has a finite precision).
_STEP_VARIANCE_FLOOR = 1e-10

#: Step lengths tried by the line search (fractions of the Gauss–Newton step).
_LINE_SEARCH = (1.0, 0.5, 0.25, 0.125, 0.0625)

#: Relative decrease of the MAP cost below which the iteration has converged (with the step).
_COST_TOLERANCE = 1e-9

#: Entries of a ping's whitening ``L_t⁻¹`` smaller than this fraction of their row's diagonal
#: are left out (below the Cholesky factor's accuracy; :func:`_whitening`).
_WHITEN_DROP = 1e-12


class _Prior:
    """The Gaussian prior of ``u = [u_0 … u_T]`` in information form (block tridiagonal,
    ``nb × nb`` blocks): the random walk of the path and the OU residual along the track."""

    def __init__(self, record: Record, x0_mean: np.ndarray, x0_cov: np.ndarray, q: np.ndarray,
                 residual_std: float, residual_length: float) -> None:
        disp, dts = record.displacements, record.dts
        t1 = len(record)
        nb = 3 if residual_std > 0.0 else 2
        floor = _STEP_VARIANCE_FLOOR * np.eye(2)
        winv = np.linalg.inv(q[None] * dts[1:, None, None] + floor)            # (T, 2, 2)
        p0inv = np.linalg.inv(x0_cov + q * dts[0] + floor)
        diag = np.zeros((t1, nb, nb))
        sub = np.zeros((max(t1 - 1, 0), nb, nb))
        diag[0, :2, :2] += p0inv
        diag[:-1, :2, :2] += winv
        diag[1:, :2, :2] += winv
        sub[:, :2, :2] = -winv
        eta = np.zeros((t1, nb))
        eta[0, :2] += p0inv @ (x0_mean + disp[0])
        wd = np.einsum('tij,tj->ti', winv, disp[1:])
        eta[1:, :2] += wd
        eta[:-1, :2] -= wd
        self.rho = np.ones(max(t1 - 1, 0))
        if nb == 3:
            # b_t = ρ_t b_{t−1} + √(1 − ρ_t²) σ_b ε,  ρ_t = exp(−|d_t| / λ)
            s2 = residual_std * residual_std
            rho = np.exp(-np.hypot(disp[1:, 0], disp[1:, 1]) / residual_length)
            qb = 1.0 / ((1.0 - rho * rho) * s2 + _STEP_VARIANCE_FLOOR)
            diag[0, 2, 2] += 1.0 / s2
            diag[1:, 2, 2] += qb
            diag[:-1, 2, 2] += rho * rho * qb
            sub[:, 2, 2] = -rho * qb
            self.rho = rho
        self.nb, self.diag, self.sub, self.eta = nb, diag, sub, eta
        self.dead_reckoning = x0_mean + np.cumsum(disp, axis=0)

    def cost(self, u: np.ndarray) -> float:
        """``½ uᵀΛ0u − η0ᵀu`` (the prior's part of the MAP cost, up to a constant)."""
        quad = np.einsum('ti,tij,tj->', u, self.diag, u) \
            + 2.0 * np.einsum('ti,tij,tj->', u[1:], self.sub, u[:-1])
        return 0.5 * float(quad) - float(np.sum(self.eta * u))


def _block_marginals(cb: np.ndarray, nb: int) -> np.ndarray:
    """Diagonal ``nb × nb`` blocks of ``A⁻¹`` from the banded Cholesky factor of ``A``:
    Takahashi's recursion ``Σ_T = (D_T D_Tᵀ)⁻¹``, ``Σ_t = (D_t D_tᵀ)⁻¹ + M_tᵀΣ_{t+1}M_t``,
    ``M_t = B_t D_t⁻¹`` (docs/refinement.md §2), with ``D_t``, ``B_t`` the diagonal and
    sub-diagonal blocks of the factor."""
    n = cb.shape[1]
    t1 = n // nb
    D = np.zeros((t1, nb, nb))
    B = np.zeros((t1, nb, nb))
    for i in range(nb):
        for j in range(i + 1):
            D[:, i, j] = cb[i - j, j::nb]
        for j in range(nb):
            off = nb + i - j
            if off < cb.shape[0] and t1 > 1:
                B[:-1, i, j] = cb[off, j:n - nb:nb]
    dinv = np.linalg.inv(D)
    A = np.swapaxes(dinv, -1, -2) @ dinv
    M = B @ dinv
    out = np.empty_like(A)
    s = A[-1]
    out[-1] = s
    for t in range(t1 - 2, -1, -1):
        s = A[t] + M[t].T @ s @ M[t]
        out[t] = s
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def _to_samples(a: np.ndarray, samples: np.ndarray | None, t1: int) -> np.ndarray:
    """Per-beam terms ``a`` (leading axis the beams) summed over each sample's beams;
    ``samples`` None: one beam per sample, ``a`` itself."""
    if samples is None:
        return a
    out = np.zeros((t1,) + a.shape[1:])
    np.add.at(out, samples, a)
    return out


def _whitening(snd: Soundings, r: np.ndarray, rho: np.ndarray, sb2: float, lam: float
               ) -> sparse.csr_matrix:
    """``L⁻¹`` (block diagonal over the samples, lower triangular blocks) with ``L_t L_tᵀ = C_t``,
    ``C_t = diag(r_ti) + σ_b²(E_t − ρ_tρ_tᵀ)`` off its diagonal, ``E_ij = exp(−|o_ti − o_tj|/λ)``:
    the covariance of a ping's beam residuals beyond ``ρ_ti b_t`` (docs/refinement.md §11.2).
    ``r`` is each beam's whole variance (the diagonal of ``C_t``, its own residual part
    ``σ_b²(1 − ρ²)`` included). The factors are formed batched over the samples with the same
    number of beams."""
    n = len(snd)
    counts = np.bincount(snd.samples)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    rows, cols, vals = [], [], []
    for b in np.unique(counts).tolist():
        idx = starts[counts == b][:, None] + np.arange(b)                  # (g, b) beams
        o = snd.offsets[idx]
        dist = np.hypot(o[:, :, None, 0] - o[:, None, :, 0], o[:, :, None, 1] - o[:, None, :, 1])
        p = rho[idx]
        c = sb2 * (np.exp(-dist / lam) - p[:, :, None] * p[:, None, :])
        ii = np.arange(b)
        c[:, ii, ii] = r[idx]
        try:
            low = np.linalg.cholesky(c)
        except np.linalg.LinAlgError:
            msg = 'a ping\'s beam covariance in the local refinement is not positive definite'
            raise EstimatorError(msg) from None
        inv = np.linalg.solve(low, np.broadcast_to(np.eye(b), c.shape))
        li, lj = np.tril_indices(b)
        val = inv[:, li, lj]
        # entries below the factor's own accuracy (about cond(C_t)·ε of the diagonal) are
        # dropped: the exponential kernel makes L_t⁻¹ nearly bidiagonal, and the whitened
        # rows then span fewer bumps (docs/refinement.md §11.3)
        keep = np.abs(val) >= _WHITEN_DROP * np.abs(inv[:, li, li])
        rows.append(idx[:, li][keep])
        cols.append(idx[:, lj][keep])
        vals.append(val[keep])
    return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(n, n))


class _Design:
    """The depths' model at a linearization point: ``h_i = θ_0 + Σ_c θ_c g_c(x_t + o_i)`` for
    each beam ``i`` of sample ``t``, its gradient in ``x_t`` and the sparse feature rows over the
    touched bumps (one row per beam; one beam per sample without ``soundings``).

    ``held``: a design whose (beam, bump) pairs are kept instead of those within
    ``SUPPORT_WIDTHS`` widths of the new positions: the cost of that linearization's support,
    smooth along a step, where the cost the line search evaluates jumps wherever a footprint
    crosses a bump's cut (``bench/refine_line_search.py`` compares the two;
    docs/refinement.md §11.3)."""

    def __init__(self, model: LocalBasis, trees: list[tuple[cKDTree, np.ndarray, float]],
                 x: np.ndarray, theta: np.ndarray, soundings: Soundings | None = None,
                 rho: np.ndarray | None = None, whiten: sparse.csr_matrix | None = None,
                 held: _Design | None = None) -> None:
        # the residual's weight in each beam (None: 1, every beam at the vehicle; whitened
        # with the rows when ``whiten`` is given)
        self.rho = rho
        # ``samples`` None marks one beam per sample at offset 0: every per-beam array is
        # then a per-sample one (the single-beam arithmetic, unchanged)
        self.samples = None if soundings is None or soundings.single else soundings.samples
        self.t1 = x.shape[0]
        if soundings is None:
            p = x
        elif self.samples is None:
            p = x + soundings.offsets
        else:
            p = x[self.samples] + soundings.offsets
        t1 = p.shape[0]                       # rows: the beams
        if held is not None:
            r, c, wp = held._pairs[0], held._pairs[1], held._pairs[5]
        else:
            rows, cols, wds = [], [], []
            pts = cKDTree(p)
            for tree, ids, w in trees:
                pairs = pts.sparse_distance_matrix(tree, SUPPORT_WIDTHS * w,
                                                   output_type='ndarray')
                rows.append(pairs['i'].astype(np.int64))
                cols.append(ids[pairs['j']])
                wds.append(np.full(pairs.size, w))
            r, c, wp = np.concatenate(rows), np.concatenate(cols), np.concatenate(wds)
        d = p[r] - model.centres[c - 1]
        w2 = wp * wp
        v = np.exp(-0.5 * np.einsum('ij,ij->i', d, d) / w2)
        tg = theta[c] * v / w2
        # the touched features (d0 always), compressed to columns 0 … n−1
        self.features = held.features if held is not None else \
            np.unique(np.concatenate(([0], c)))
        self._whiten = whiten
        self._t1 = t1
        self._col = held._col if held is not None else np.searchsorted(self.features, c)
        self._g = (r, -tg * d[:, 0], -tg * d[:, 1])
        # h_i = θ_0 + Σ_c θ_c g_c(p_i), whitened as the rows are (L_t⁻¹h): a line-search trial
        # needs the depths only, so the rows and the gradient are formed on first use
        depth = theta[0] + np.bincount(r, theta[c] * v, t1)
        self.depth = depth if whiten is None else whiten @ depth
        self._phi: sparse.csr_matrix | None = None
        self._grad: np.ndarray | None = None
        self._pairs = (r, c, v, d[:, 0], d[:, 1], wp)
        self._rows: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def phi(self) -> sparse.csr_matrix:
        """``(beams, F)`` the feature rows over :attr:`features` (whitened with ``whiten``)."""
        if self._phi is None:
            r, c, v = self._pairs[:3]
            t1 = self._t1
            phi = sparse.csr_matrix(
                (np.concatenate((np.ones(t1), v)),
                 (np.concatenate((np.arange(t1), r)),
                  np.concatenate((np.zeros(t1, np.int64), self._col)))),
                shape=(t1, self.features.size))
            # rows L_t⁻¹φ̄ of each ping (docs/refinement.md §11.2)
            self._phi = phi if self._whiten is None else (self._whiten @ phi).tocsr()
        return self._phi

    @property
    def grad(self) -> np.ndarray:
        """``(beams, 2)`` each depth's gradient ``Σ_c θ_c ∇g_c`` in the sample's position
        (whitened with ``whiten``)."""
        if self._grad is None:
            r, gx, gy = self._g
            grad = np.stack([np.bincount(r, gx, self._t1), np.bincount(r, gy, self._t1)],
                            axis=1)
            self._grad = grad if self._whiten is None else self._whiten @ grad
        return self._grad

    @property
    def rows_idx(self) -> np.ndarray:
        """``(n, m)`` each depth's features (global index; d0 first, padding 0)."""
        return self._padded()[0]

    @property
    def rows_val(self) -> np.ndarray:
        """``(3, n, m)`` each depth's φ, ∂φ/∂x and ∂φ/∂y over :attr:`rows_idx` (d0's
        derivative 0; padding has value and derivative 0)."""
        return self._padded()[1]

    def _padded(self) -> tuple[np.ndarray, np.ndarray]:
        """Each depth's features padded to one row (only the marginalized map's terms
        gather them: formed on first use)."""
        if self._rows is not None:
            return self._rows
        r, c, v, dxs, dys, wds = self._pairs
        t1 = self._t1
        w2 = wds ** 2
        dx = -v * dxs / w2
        dy = -v * dys / w2
        rr = np.concatenate((np.arange(t1), r))
        order = np.argsort(rr, kind='stable')
        counts = np.bincount(rr, minlength=t1)
        starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
        slot = np.arange(rr.size) - np.repeat(starts, counts)
        m = int(counts.max())
        idx = np.zeros((t1, m), np.int64)
        val = np.zeros((3, t1, m))
        rs, ss = rr[order], slot
        idx[rs, ss] = np.concatenate((np.zeros(t1, np.int64), c))[order]
        for i, a in enumerate((np.concatenate((np.ones(t1), v)),
                               np.concatenate((np.zeros(t1), dx)),
                               np.concatenate((np.zeros(t1), dy)))):
            val[i, rs, ss] = a[order]
        self._rows = (idx, val)
        return self._rows


def _map_information(design: _Design, w: np.ndarray, var0_f: np.ndarray) -> sparse.csc_matrix:
    """``Λθθ = diag(1/τ²) + Σ_t w_t φ_tφ_tᵀ`` over the design's features: the map's precision
    given the path (sparse: it couples only bumps that share a ping, and the sparse LU takes
    it as it is; the dense form is made only where a dense factor is needed)."""
    wphi = sparse.diags(w) @ design.phi
    return (design.phi.T @ wphi + sparse.diags(1.0 / var0_f)).tocsc()


def _cholesky(a: np.ndarray) -> tuple[np.ndarray, bool]:
    """Lower Cholesky factor of the map's precision, or the error with the reason."""
    try:
        return cho_factor(a, lower=True, check_finite=False)
    except LinAlgError:
        msg = 'the map precision of the local refinement is not positive definite'
        raise EstimatorError(msg) from None


def _conditional_map_cov(design: _Design, info: sparse.csc_matrix, var0: np.ndarray
                         ) -> np.ndarray:
    """``Σθ|u = Λθθ⁻¹`` over all K features (m²) from the precision ``info`` over the design's
    features (:func:`_map_information`): the map's covariance given the current path and
    residual (features no depth reaches keep their prior variance, uncorrelated)."""
    f = design.features
    fac = _cholesky(info.toarray())
    sig = np.diag(var0)
    inner = cho_solve(fac, np.eye(f.size), check_finite=False)
    sig[np.ix_(f, f)] = 0.5 * (inner + inner.T)
    return sig


#: Depths per block when the map's covariance is gathered around each depth.
_ROW_CHUNK = 512


def _map_variance_terms(design: _Design, sig: np.ndarray, w: np.ndarray, step: bool
                        ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``v_t = φ_tᵀ Σθ φ_t`` (m²), the depth variance the map's uncertainty adds at ``x_t``;
    with ``step`` also the gradient ``(T+1, 2)`` and Gauss–Newton Hessian ``(T+1, 2, 2)`` in
    ``x_t`` of ``½ w_t v_t`` (docs/refinement.md §10, the marginalized map):
    ``w_t J_tᵀΣθφ_t`` and ``w_t J_tᵀΣθJ_t`` with ``J_t = ∂φ_t/∂x_t``. Only the ``m × m`` block
    of Σθ over each depth's own features is gathered (a few dozen), not a row of Σθ Φᵀ."""
    t1 = design.rows_idx.shape[0]
    v = np.empty(t1)
    grad = np.empty((t1, 2)) if step else None
    hess = np.empty((t1, 2, 2)) if step else None
    for a in range(0, t1, _ROW_CHUNK):
        b = min(a + _ROW_CHUNK, t1)
        idx = design.rows_idx[a:b]
        blk = sig[idx[:, :, None], idx[:, None, :]]                     # (n, m, m)
        phi, jx, jy = design.rows_val[:, a:b]
        sphi = np.einsum('tij,tj->ti', blk, phi)
        v[a:b] = np.einsum('ti,ti->t', phi, sphi)
        if step:
            grad[a:b, 0] = np.einsum('ti,ti->t', jx, sphi)
            grad[a:b, 1] = np.einsum('ti,ti->t', jy, sphi)
            sjx = np.einsum('tij,tj->ti', blk, jx)
            sjy = np.einsum('tij,tj->ti', blk, jy)
            hess[a:b, 0, 0] = np.einsum('ti,ti->t', jx, sjx)
            hess[a:b, 1, 1] = np.einsum('ti,ti->t', jy, sjy)
            hess[a:b, 0, 1] = hess[a:b, 1, 0] = np.einsum('ti,ti->t', jx, sjy)
    if step:
        grad *= w[:, None]
        hess *= w[:, None, None]
    return v, grad, hess


def _trees(model: LocalBasis) -> list[tuple[cKDTree, np.ndarray, float]]:
    """One KD-tree of bump centres per scale, with the bumps' feature indices and width (m)."""
    out = []
    for w in np.unique(model.widths):
        ids = np.flatnonzero(model.widths == w) + 1
        out.append((cKDTree(model.centres[ids - 1]), ids, float(w)))
    return out


def refine_local(model: LocalBasis, record: Record, x0_mean: object, x0_cov: object,
                 theta_mean: object, theta_var: object, process_noise: object, *,
                 residual_std: float = 0.0, residual_length: float = 2.0,
                 initial_states: object | None = None, initial_theta: object | None = None,
                 saturation: float | None = 2.0, epsilon: float = 1e-4,
                 max_iterations: int = 100, coarse_to_fine: bool = False,
                 marginal_map: bool = False, soundings: Soundings | None = None,
                 should_stop: Callable[[], bool] | None = None) -> SurveyEstimate:
    """MAP refinement of path, residual and local map over a whole record (module docstring).

    Args:
        model: the local map model (K = 1 + bumps).
        record: the accepted (displacement, depth) pairs.
        x0_mean, x0_cov: prior of the first position (m, m²).
        theta_mean: ``(K,)`` prior mean of ``[d0, θ_bumps]`` (m).
        theta_var: ``(K,)`` prior variances (m²; a ``(K, K)`` matrix: its diagonal).
        process_noise: density ``Q`` (m²/s).
        residual_std, residual_length: σ_b (m; 0: no residual) and λ (m of travel).
        initial_states: ``(T+1, 2)`` first linearization of the path (default dead reckoning).
        initial_theta: ``(K,)`` first map (default the prior mean).
        saturation: robust threshold κ (σ; None: plain least squares).
        epsilon: convergence threshold (m) on the largest change of θ or of a position in
            an iteration.
        max_iterations: Gauss–Newton cap (all stages).
        coarse_to_fine: solve for the coarsest scale first, then add the finer ones
            (:func:`_stages`); False (the default, docs/refinement.md §8): all scales from the
            start.
        marginal_map: solve for the path under the map's Gaussian marginal instead of the
            joint mode (docs/refinement.md §10, "The map marginalized"): each iteration adds
            the depth variance ``φ_tᵀΣθφ_t`` of the map given the path to the cost.
        soundings: the depths by beam (multibeam pings, docs/refinement.md §11): when given
            they replace ``record.depths``/``record.variances`` (the record then supplies the
            path's steps only); None: one beam per sample, the record's depths.
        should_stop: polled once per iteration; True raises :class:`RefineCancelled`.

    Returns:
        a :class:`~wiener_mapping.batch.smoother.SurveyEstimate` over all K features (bumps
        no depth reaches keep their prior); its ``weights`` are per beam.

    Raises:
        ValidationError: invalid arguments.
        EstimatorError: the record is numerically degenerate; the result is never non-finite.
        RefineCancelled: ``should_stop`` returned True.
    """
    t_start = time.perf_counter()
    if not isinstance(model, LocalBasis):
        msg = f'model: the local refinement needs a LocalBasis, got {type(model).__name__}'
        raise ValidationError(msg)
    mx0, px0 = check_start(record, x0_mean, x0_cov)
    k, t1 = model.size, len(record)
    mu0 = as_float_array(theta_mean, 'theta_mean', shape=(k,))
    var0 = as_float_array(theta_var, 'theta_var', ndim=None)
    if var0.shape == (k, k):
        var0 = np.diagonal(var0).copy()
    if var0.shape != (k,) or not np.all(var0 > 0.0) or not np.all(np.isfinite(var0)):
        msg = f'theta_var: expected {k} positive variances, got shape {var0.shape}'
        raise ValidationError(msg)
    q = as_covariance(process_noise, 'process_noise', 2, allow_singular=True)
    sb = as_positive(residual_std, 'residual_std', allow_zero=True)
    lam = as_positive(residual_length, 'residual_length')
    eps = as_positive(epsilon, 'epsilon')
    cap = as_int(max_iterations, 'max_iterations', 1)
    kappa = None if saturation is None else as_positive(saturation, 'saturation')
    if soundings is not None and not isinstance(soundings, Soundings):
        msg = f'soundings: expected Soundings, got {type(soundings).__name__}'
        raise ValidationError(msg)
    snd = (None if soundings is None else
           Soundings.create(soundings.samples, soundings.depths, soundings.variances,
                            soundings.offsets, t1))
    prior = _Prior(record, mx0, px0, q, sb, lam)
    x = (prior.dead_reckoning.copy() if initial_states is None
         else as_float_array(initial_states, 'initial_states', shape=(t1, 2)).copy())
    theta = (mu0.copy() if initial_theta is None
             else as_float_array(initial_theta, 'initial_theta', shape=(k,)).copy())
    try:
        with np.errstate(over='raise', invalid='raise', divide='raise', under='ignore'):
            return _iterate(model, record, snd, prior, x, theta, mu0, var0, kappa, eps, cap,
                            coarse_to_fine, bool(marginal_map), should_stop, t_start,
                            sb * sb, lam)
    except FloatingPointError as exc:
        msg = f'local refinement: floating-point {exc} (the record is numerically degenerate)'
        raise EstimatorError(msg) from None


def _weights(e: np.ndarray, r: np.ndarray, kappa: float | None) -> np.ndarray:
    """Robust weights ``ρ_t = min(1, κ² r_t / e_t²)`` (a residual beyond κ σ counts as κ σ)."""
    if kappa is None:
        return np.ones_like(e)
    return np.minimum(1.0, kappa * kappa * r / np.maximum(e * e, 1e-300))


def _cost(prior: _Prior, u: np.ndarray, theta_f: np.ndarray, mu0_f: np.ndarray,
          var0_f: np.ndarray, e: np.ndarray, r: np.ndarray, kappa: float | None) -> float:
    """MAP cost (up to a constant): the priors plus the robust loss of the depths whose
    weight is :func:`_weights` (docs/refinement.md §10: ``½a²`` up to κ, ``κ²(ln(a/κ) + ½)``
    beyond), so that the weighted Gauss–Newton step is a descent direction of this cost."""
    a = np.abs(e) / np.sqrt(r)
    if kappa is None:
        loss = 0.5 * a * a
    else:
        # ℓ'(a)/a = min(1, κ²/a²) is the weight of the normal equations; the log tail is its
        # integral (continuous with its derivative at κ). np.maximum keeps the log's argument ≥ 1.
        loss = np.where(a <= kappa, 0.5 * a * a,
                        kappa * kappa * (np.log(np.maximum(a, kappa) / kappa) + 0.5))
    dth = theta_f - mu0_f
    return prior.cost(u) + 0.5 * float(np.sum(dth * dth / var0_f)) + float(np.sum(loss))


def _stages(model: LocalBasis, coarse_to_fine: bool) -> list[tuple[np.ndarray, float]]:
    """The scales solved for in each stage and the depth variance (m²) the others add.

    Coarse to fine (docs/refinement.md §10): a stage leaves out the finer scales, whose
    relief (variance ``σh² a_s`` each) then counts as depth noise; the fine bumps' many local
    minima at a wrong position are met only once the coarse ones have placed the path."""
    widths = model.scale_widths
    order = np.argsort(widths)[::-1]                        # coarsest first
    var_s = model.relief_std ** 2 * model.weights
    if not coarse_to_fine:
        return [(widths, 0.0)]
    return [(widths[order[:n]], float(var_s[order[n:]].sum()))
            for n in range(1, widths.size + 1)]


def _iterate(model: LocalBasis, record: Record, snd: Soundings | None, prior: _Prior,
             x: np.ndarray,
             theta: np.ndarray, mu0: np.ndarray, var0: np.ndarray, kappa: float | None,
             eps: float, cap: int, coarse_to_fine: bool, marginal: bool,
             should_stop: Callable[[], bool] | None, t_start: float, sb2: float = 0.0,
             lam: float = 2.0) -> SurveyEstimate:
    """The stages of Gauss–Newton, then the covariances, on checked arguments (``snd``:
    the depths by beam; None: the record's, one per sample; ``sb2``, ``lam``: σ_b² in m² and
    λ in m of the residual)."""
    t1, nb = x.shape[0], prior.nb
    y, r = (record.depths, record.variances) if snd is None else (snd.depths, snd.variances)
    rho = None
    if snd is not None and nb == 3 and np.any(snd.offsets != 0.0):
        # b is the unresolved relief under the vehicle: a footprint |o| away sees it with
        # weight ρ = exp(−|o|/λ) and adds its own part σ_b²(1 − ρ²) (docs/refinement.md §11)
        rho = np.exp(-np.hypot(snd.offsets[:, 0], snd.offsets[:, 1]) / lam)
        r = r + sb2 * (1.0 - rho * rho)
    # the beams of one ping see one residual field: correlated beyond ρ b (§11.2)
    correlated = rho is not None and not snd.single
    if correlated and marginal:
        msg = ('marginal_map: not available with the correlated beams of multibeam pings '
               '(docs/refinement.md §11.2)')
        raise ValidationError(msg)
    u = np.zeros((t1, nb))
    u[:, :2] = x
    norms: list[float] = []
    it_total = 0
    stop = 'max_iterations'
    stages = _stages(model, coarse_to_fine)
    for n, (widths, extra) in enumerate(stages):
        trees = [tr for tr in _trees(model) if np.any(np.isclose(tr[2], widths))]
        last = n == len(stages) - 1
        if not last:
            # the finer scales start (and stay, in this stage) at their prior mean
            fine = ~np.isin(np.arange(model.size), np.concatenate([tr[1] for tr in trees]))
            fine[0] = False
            theta = theta.copy()
            theta[fine] = mu0[fine]
        ys, rs, rhos, whiten = y, r + extra, rho, None
        if correlated:
            # whitened rows: unit variances, the robust loss on the whitened residuals
            whiten = _whitening(snd, rs, rho, sb2, lam)
            ys, rs, rhos = whiten @ y, np.ones_like(y), whiten @ rho
        u, theta, design, e, its, stop, cost = _gauss_newton(
            model, trees, snd, rhos, ys, rs, prior, u, theta, mu0, var0,
            kappa, eps, cap - it_total if last else max(1, cap // (2 * len(stages))),
            norms, marginal, should_stop, whiten)
        it_total += its
    # covariances at the solution
    f = design.features
    w = _weights(e, rs, kappa) / rs
    solve = _Normal(prior, design, w, var0[f])
    theta_cov_f, states_cov = solve.covariances()
    theta_cov = np.diag(var0)
    theta_cov[np.ix_(f, f)] = theta_cov_f
    out = (theta, theta_cov, u[:, :2], states_cov)
    if not all(np.all(np.isfinite(a)) for a in out):
        msg = f'local refinement produced a non-finite estimate at iteration {it_total}'
        raise EstimatorError(msg)
    # ½ log det Λθθ over all K: the touched block's Cholesky plus the untouched priors
    untouched = np.ones(model.size, bool)
    untouched[f] = False
    log_det = float(np.sum(np.log(np.diagonal(solve.map_factor()[0])))
                    - 0.5 * np.sum(np.log(var0[untouched])))
    return SurveyEstimate(theta=theta, theta_cov=theta_cov, states=u[:, :2].copy(),
                          states_cov=states_cov, weights=w * rs, iterations=it_total,
                          converged=stop == 'converged', step_norms=np.array(norms),
                          seconds=time.perf_counter() - t_start, cost=cost, log_det=log_det,
                          stop=stop)


def _residuals(design: _Design, y: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``e_i = y_i − h_i − ρ_i b_t`` (m) of every beam at the design's linearization point."""
    if u.shape[1] < 3:
        return y - design.depth
    b = u[:, 2] if design.samples is None else u[design.samples, 2]
    return y - design.depth - (b if design.rho is None else design.rho * b)


def _gauss_newton(model: LocalBasis, trees: list[tuple[cKDTree, np.ndarray, float]],
                  snd: Soundings | None, rho: np.ndarray | None, y: np.ndarray,
                  r: np.ndarray, prior: _Prior,
                  u: np.ndarray,
                  theta: np.ndarray, mu0: np.ndarray, var0: np.ndarray, kappa: float | None,
                  eps: float, cap: int, norms: list[float], marginal: bool,
                  should_stop: Callable[[], bool] | None,
                  whiten: sparse.csr_matrix | None = None
                  ) -> tuple[np.ndarray, np.ndarray, _Design, np.ndarray, int, str, float]:
    """Gauss–Newton with a backtracking line search over the scales of ``trees``:
    ``(u, θ, design, residuals, iterations, stop, J)``; appends each iteration's step
    (the largest change of θ or of a position, m) to ``norms``. ``stop`` says why it ended:
    ``'converged'`` (the step below ``eps`` or the relative decrease below
    :data:`_COST_TOLERANCE`), ``'line_search'`` (no fraction of the step in
    :data:`_LINE_SEARCH` decreased the cost: not a minimum, the iteration could not go on) or
    ``'max_iterations'``.

    ``marginal``: each iteration adds ``½ Σ_t w_t φ_t(x_t)ᵀΣθφ_t(x_t)`` with the map's
    covariance given the current path ``Σθ`` and weights held fixed (the EM step of
    docs/refinement.md §10): its Gauss–Newton quadratic enters the path blocks, and the line
    search is on the cost with it.

    ``whiten``: the pings' ``L⁻¹`` (:func:`_whitening`); ``y``, ``r`` and ``rho`` are then the
    whitened depths, ones and the whitened ρ, and every design's rows are whitened alike."""
    design = _Design(model, trees, u[:, :2], theta, snd, rho, whiten)
    e = _residuals(design, y, u)
    cost = _cost(prior, u, theta, mu0, var0, e, r, kappa)
    stop = 'max_iterations'
    it = 0
    for it in range(1, cap + 1):
        if should_stop is not None and should_stop():
            msg = f'local refinement cancelled at iteration {len(norms) + 1}'
            raise RefineCancelled(msg)
        f = design.features
        w = _weights(e, r, kappa) / r
        extra = None
        sig = None
        info = None
        here = cost
        if marginal:
            info = _map_information(design, w, var0[f])      # once: here and in the solve
            sig = _conditional_map_cov(design, info, var0)
            v, grad, hess = _map_variance_terms(design, sig, w, step=True)
            # per sample: the sums over its beams
            grad = _to_samples(grad, design.samples, design.t1)
            hess = _to_samples(hess, design.samples, design.t1)
            # ½ δxᵀHδx + gᵀδx at x = x̄ + δx: H x − (H x̄ − g) in the normal equations
            extra = (hess, np.einsum('tij,tj->ti', hess, u[:, :2]) - grad)
            here = cost + 0.5 * float(np.sum(w * v))
        solve = _Normal(prior, design, w, var0[f], extra, info)
        # linearized depths: y_i + g_iᵀx̄_t = g_iᵀx_t + φ_iᵀθ + b_t (beam i of sample t)
        xb = u[:, :2] if design.samples is None else u[design.samples, :2]
        z = y + np.einsum('ti,ti->t', design.grad, xb)
        u_new, th_new = solve.solve(z, mu0[f])
        du, dth = u_new - u, th_new - theta[f]
        accepted = False
        for alpha in _LINE_SEARCH:
            u_try = u + alpha * du
            th_try = theta.copy()
            th_try[f] += alpha * dth
            d_try = _Design(model, trees, u_try[:, :2], th_try, snd, rho, whiten)
            e_try = _residuals(d_try, y, u_try)
            c_try = _cost(prior, u_try, th_try, mu0, var0, e_try, r, kappa)
            total = c_try
            if sig is not None:
                total += 0.5 * float(np.sum(w * _map_variance_terms(d_try, sig, w, False)[0]))
            if total <= here:
                accepted = True
                break
        # the path's step counts too: with the map held (a known map, or bumps no depth
        # reaches) θ barely moves while the positions still do
        step = max(float(np.max(np.abs(dth), initial=0.0)),
                   float(np.max(np.abs(du[:, :2]), initial=0.0))) * (alpha if accepted else 0.0)
        norms.append(step)
        if not accepted:
            # no descent along the Gauss–Newton step, though it was not small: the iterate is
            # kept, and the caller is told it is not a converged one
            stop = 'line_search'
            break
        gain = here - total
        u, theta, design, e, cost = u_try, th_try, d_try, e_try, c_try
        if step < eps or gain <= _COST_TOLERANCE * max(abs(c_try), 1.0):
            stop = 'converged'
            break
    return u, theta, design, e, it, stop, cost


def _border(phi: sparse.csr_matrix, wju: np.ndarray, samples: np.ndarray | None, t1: int
            ) -> sparse.csr_matrix:
    """``Λuθ`` (``nb·(T+1) × F``): row ``nb·t + k`` is ``Σ_i wju_ik φ_i`` over the beams ``i`` of
    sample ``t`` (``wju`` the beams' weighted regressors on ``u_t``; ``samples`` None: beam
    ``i`` is sample ``i``)."""
    nb = wju.shape[1]
    if samples is None:
        # one beam per sample: no sums, the entries placed directly
        coo = phi.tocoo()
        rows = (nb * coo.row[:, None] + np.arange(nb)[None, :]).ravel()
        vals = (coo.data[:, None] * wju[coo.row]).ravel()
        return sparse.csr_matrix((vals, (rows, np.repeat(coo.col, nb))),
                                 shape=(nb * t1, phi.shape[1]))
    # the sums over a sample's beams as a product with its indicator rows: 8 times faster
    # than summing the duplicates of the entry list for 32-beam pings (docs/refinement.md §11.1)
    n = samples.shape[0]
    agg = sparse.csr_matrix((np.ones(n), (samples, np.arange(n))), shape=(t1, n))
    stacked = sparse.vstack([agg @ (sparse.diags(wju[:, k]) @ phi) for k in range(nb)],
                            format='csr')
    return stacked[(np.arange(nb)[None, :] * t1 + np.arange(t1)[:, None]).ravel()]


class _Normal:
    """The Gauss–Newton normal equations of one linearization, solved by a Schur complement
    onto the map: ``[Λuu Λuθ; Λθu Λθθ]``, ``Λuu`` block tridiagonal (banded Cholesky),
    ``Λuθ`` sparse, ``S = Λθθ − ΛθuΛuu⁻¹Λuθ`` dense over the touched features."""

    def __init__(self, prior: _Prior, design: _Design, w: np.ndarray, var0: np.ndarray,
                 extra: tuple[np.ndarray, np.ndarray] | None = None,
                 info_theta: sparse.csc_matrix | None = None) -> None:
        nb = prior.nb
        t1 = prior.diag.shape[0]
        # regressors of u_t in beam i of sample t: [g_i; 1] (the residual enters with weight
        # 1); the path block sums j_i ω_i j_iᵀ over the sample's beams
        ju = np.zeros((w.shape[0], nb))
        ju[:, :2] = design.grad
        if nb == 3:
            ju[:, 2] = 1.0 if design.rho is None else design.rho
        self.samples = design.samples
        self.diag = prior.diag + _to_samples((ju[:, :, None] * ju[:, None, :])
                                             * w[:, None, None], self.samples, t1)
        # a quadratic in the positions added to the cost: ½ xᵀH x − hᵀx per sample
        self.extra_eta = None
        if extra is not None:
            self.diag[:, :2, :2] += extra[0]
            self.extra_eta = extra[1]
        self.cb = block_tridiagonal_factor(self.diag, prior.sub,
                                           'the path precision of the local refinement')
        self.prior, self.ju, self.w, self.nb = prior, ju, w, nb
        # Λuθ: row nb·t + k, column c, value Σ_i w_i ju_ik φ_ic over the beams i of sample t
        self.border = _border(design.phi, w[:, None] * ju, self.samples, t1)
        # Λθθ: given when the caller has formed it already (the marginalized map's step)
        self.info_theta = _map_information(design, w, var0) if info_theta is None else info_theta
        self.phi = design.phi
        self.prior_info = 1.0 / var0
        self._y: np.ndarray | None = None
        self._schur: tuple[np.ndarray, bool] | None = None

    def _cross(self) -> tuple[np.ndarray, tuple[np.ndarray, bool]]:
        """``Y = Λuu⁻¹Λuθ`` (dense) and the Cholesky factor of the Schur complement."""
        if self._y is None or self._schur is None:
            y = cho_solve_banded((self.cb, True), self.border.toarray(), check_finite=False)
            s = self.info_theta.toarray() - (self.border.T @ y)
            try:
                self._schur = cho_factor(0.5 * (s + s.T), lower=True, check_finite=False)
            except LinAlgError:
                msg = 'the map precision of the local refinement is not positive definite'
                raise EstimatorError(msg) from None
            self._y = y
        return self._y, self._schur

    def map_factor(self) -> tuple[np.ndarray, bool]:
        """Cholesky factor (lower) of ``Λθθ``, the map's precision given the path."""
        return _cholesky(self.info_theta.toarray())

    def _lu(self) -> object:
        """Sparse LU of the whole precision ``[Λuu Λuθ; Λθu Λθθ]`` with a minimum-degree
        ordering of ``A + Aᵀ`` (symmetric mode): the path and the bumps it passes stay sparse in
        the factor, so an iteration costs far less than forming the dense Schur complement."""
        nb, t1 = self.nb, self.diag.shape[0]
        n = nb * t1
        i, j = np.meshgrid(np.arange(nb), np.arange(nb), indexing='ij')
        t = np.arange(t1)[:, None, None]
        rows = [(nb * t + i).ravel()]
        cols = [(nb * t + j).ravel()]
        vals = [self.diag.ravel()]
        if t1 > 1:
            s = np.arange(t1 - 1)[:, None, None]
            sub = self.prior.sub.ravel()
            rows += [(nb * (s + 1) + i).ravel(), (nb * s + j).ravel()]
            cols += [(nb * s + j).ravel(), (nb * (s + 1) + i).ravel()]
            vals += [sub, sub]
        uu = sparse.csc_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                      np.concatenate(cols))), shape=(n, n))
        full = sparse.bmat([[uu, self.border], [self.border.T,
                                                 self.info_theta]],
                           format='csc')
        try:
            return splu(full, permc_spec='MMD_AT_PLUS_A', diag_pivot_thresh=0.0,
                        options={'SymmetricMode': True})
        except RuntimeError:
            msg = 'the precision of the local refinement is singular'
            raise EstimatorError(msg) from None

    def solve(self, z: np.ndarray, mu0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The minimizer ``(u, θ_f)`` of the linearized problem with pseudo-depths ``z``."""
        nb, t1 = self.nb, self.diag.shape[0]
        wz = self.w * z
        eta_u = self.prior.eta + _to_samples(self.ju * wz[:, None], self.samples, t1)
        if self.extra_eta is not None:
            eta_u[:, :2] += self.extra_eta
        eta_u = eta_u.reshape(nb * t1)
        eta_t = self.prior_info * mu0 + self.phi.T @ wz
        sol = self._lu().solve(np.concatenate((eta_u, eta_t)))  # type: ignore[attr-defined]
        if not np.all(np.isfinite(sol)):
            msg = 'the precision of the local refinement is singular'
            raise EstimatorError(msg)
        return sol[:nb * t1].reshape(t1, nb), sol[nb * t1:]

    def covariances(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Σθ over the touched features, P_t (T+1, 2, 2))`` of the linearized posterior:
        ``Σθ = S⁻¹``, ``P_t = [Λuu⁻¹]_tt + Y_t Σθ Y_tᵀ`` (position part).

        With ``S = L_S L_Sᵀ``: ``Σθ`` from the factor (LAPACK ``potri``, a third of the work
        of solving for the identity) and ``Y_t Σθ Y_tᵀ = Z_tᵀZ_t``, ``Z = L_S⁻¹ Yᵀ`` (one
        triangular solve, half the work of the product ``Y Σθ``; docs/refinement.md §11.3)."""
        nb = self.nb
        y, schur = self._cross()
        low = np.tril(schur[0])
        n = low.shape[0]
        inv, info = lapack.dpotri(low, lower=1)
        if info != 0:
            msg = 'the map precision of the local refinement is not positive definite'
            raise EstimatorError(msg)
        sig = np.tril(inv) + np.tril(inv, -1).T
        t1 = y.shape[0] // nb
        yx = y.reshape(t1, nb, n)[:, :2, :].reshape(2 * t1, n)             # position rows
        z = solve_triangular(low, yx.T, lower=True, check_finite=False).reshape(n, t1, 2)
        coupling = np.einsum('kti,ktj->tij', z, z)
        pos = _block_marginals(self.cb, nb)[:, :2, :2] + coupling
        return sig, 0.5 * (pos + np.swapaxes(pos, -1, -2))

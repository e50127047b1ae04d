"""Dynamic Basis Statistics (DBS): moments of the Fourier basis under Gaussian positions (docs/model.md §2).

For ``x ~ N(m, P)`` the closed forms follow from ``E[cos(g·x)] = cos(g·m) exp(-½ gᵀPg)``. Writing
``a_n = f_n·m``, ``e_n = exp(-½ f_nᵀPf_n)``, ``u_n = e_n cos a_n``, ``w_n = e_n sin a_n`` and
``G_mn = f_mᵀ P f_n`` (for the cross-time block ``t, t'``: ``G_mn = f_mᵀ P_tt' f_n`` with ``u, w``
of the respective times), Lemma 3-2.1 becomes, for ``m, n ≥ 1``::

    μφ_n        = 2 u_n
    Σφ_mn       = 4 [u_m u_n (cosh G_mn - 1) + w_m w_n sinh G_mn]
    C_n = E[∂φ_n/∂x] = -2 w_n f_nᵀ

(row and column 0 of Σφ and row 0 of C are zero). This is the formula of docs/model.md §2 with
``cos(α ∓ β) e^{±G}`` expanded. The point moments (:func:`point_moments`, :func:`relief_moments`)
combine the factors in the exponent where ``cosh G`` would overflow, so any position covariance
gives finite moments; the random-walk contraction evaluates ``cosh - 1`` and ``sinh`` from
``expm1`` so that small ``G`` keeps full relative precision.

Trajectory contractions ``M^{tt'} = tr(Σφ^{tt'} Q)`` are computed block by block without forming
the ``K(T+1)`` square matrix; for a dead-reckoning prior (random walk, ``Cov(x_t, x_t') =
Cov(x_min(t,t'))``) they collapse to two ``(T+1) × (T+1)`` matrix products.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.frequencies import check_frequencies
from wiener_mapping.validation import as_float_array

#: Elements per block of the all-pairs contraction: about 3 MB per buffer, so blocks stay in cache.
_BLOCK_ELEMENTS = 400_000


def _cosh_sinh_m1(G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(cosh G - 1, sinh G)`` from ``expm1``, accurate for small ``G``.

    Finite for ``|G| < 709``. ``e^{-G}/2`` is its own exponential, not ``1/(2(1 + expm1 G))``:
    for ``G < -37`` the sum ``1 + expm1 G`` rounds to zero (a division by zero once a window
    holds about 15 m² of position covariance), and the products are ordered so that no
    intermediate exceeds ``e^{|G|}``.
    """
    e1 = np.expm1(G)
    half_inv = np.exp(-G)
    half_inv *= 0.5                            # e^{-G} / 2
    ch = e1 * (e1 * half_inv)
    sh = e1 * ((e1 + 2.0) * half_inv)
    return ch, sh


#: Largest basis-covariance diagonal for which :func:`relief_moments` uses the direct form
#: (cosh overflows beyond 710; the factors u_m u_n underflow beyond 1490).
DIRECT_FORM_MAX = 600.0


def relief_moments(a: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u, w, H)`` of the non-constant features at ``x ~ N(m, P)`` without overflow (docs/model.md §2).

    ``a = F m`` ``(..., N)``, ``G = F P Fᵀ`` ``(..., N, N)``; ``u = e^{-G_mm/2} cos a``,
    ``w = e^{-G_mm/2} sin a`` (so ``E φ = [1, 2u]``) and ``H = Σφ[1:, 1:] / 4 =
    uuᵀ∘(cosh G - 1) + wwᵀ∘sinh G``. The factors are combined in the exponent,
    ``e^{-(G_mm+G_nn)/2 ± G_mn}`` with ``|G_mn| ≤ (G_mm+G_nn)/2``, so a position covariance of
    thousands of m² (no fix yet) gives the finite limit (features uncorrelated with the
    position, ``Var φ_n → 2``) instead of ``0·∞``.
    """
    g = np.diagonal(G, axis1=-2, axis2=-1)
    half = np.exp(g * -0.5)
    ca, sa = np.cos(a), np.sin(a)
    u, w = half * ca, half * sa
    if float(g.max(initial=0.0)) < DIRECT_FORM_MAX:
        return u, w, _direct_form(u, w, G)
    return u, w, _combined_exponents(g, ca, sa, G)


#: Size of ``G`` from which :func:`_direct_form` takes cosh and sinh from one exponential: the
#: two extra passes over the array cost less than a second transcendental function there, and
#: more than it for one point (a ufunc call on 121 numbers is mostly call overhead).
_ONE_EXP_MIN_SIZE = 4096


def _direct_form(u: np.ndarray, w: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``uuᵀ∘(cosh G − 1) + wwᵀ∘sinh G`` (no overflow while ``max G_nn < DIRECT_FORM_MAX``).

    In place: fresh ``(…, N, N)`` temporaries cost more than the arithmetic in a batch.
    """
    if G.size < _ONE_EXP_MIN_SIZE:
        h = np.cosh(G)
        h -= 1.0
        sh = np.sinh(G)
    else:
        # a batch: cosh and sinh from one exponential (a transcendental function costs ten
        # times an add); e^G ± e^{-G} keeps the absolute error of ~1e-16 of the direct calls
        sh = np.exp(G)
        inv = np.reciprocal(sh)
        h = sh + inv
        h *= 0.5
        h -= 1.0
        sh -= inv
        sh *= 0.5
    h *= u[..., :, None] * u[..., None, :]
    sh *= w[..., :, None] * w[..., None, :]
    h += sh
    return h


def _combined_exponents(g: np.ndarray, ca: np.ndarray, sa: np.ndarray,
                        G: np.ndarray) -> np.ndarray:
    """:func:`_direct_form` with the factors combined in the exponent (any ``G``)."""
    ex = -0.5 * (g[..., :, None] + g[..., None, :])
    ep, em, e0 = np.exp(ex + G), np.exp(ex - G), np.exp(ex)
    cc = ca[..., :, None] * ca[..., None, :]
    ss = sa[..., :, None] * sa[..., None, :]
    return cc * (0.5 * (ep + em) - e0) + ss * (0.5 * (ep - em))


def pair_kernel(f1: np.ndarray) -> np.ndarray:
    """``(4, N·N)`` matrix mapping a flattened 2×2 covariance to ``G = F P Fᵀ`` (flattened)."""
    return np.einsum('mi,nj->ijmn', f1, f1).reshape(4, -1)


@dataclass(frozen=True)
class PointDBS:
    """DBS of one Gaussian point (or a batch): mean, covariance and expected Jacobian of φ.

    Attributes:
        mean: ``(..., K)`` ``μφ = E[φ(x)]``.
        cov: ``(..., K, K)`` ``Σφ = Cov(φ(x))``.
        jacobian: ``(..., K, 2)`` ``C = E[∂φ/∂x]``.
    """

    mean: np.ndarray
    cov: np.ndarray
    jacobian: np.ndarray


def point_dbs(frequencies: object, m: object, P: object) -> PointDBS:
    """DBS of ``x ~ N(m, P)`` (docs/model.md §2, Lemma 3-2.1), vectorized over leading batch axes.

    Finite for every positive semi-definite ``P`` (:func:`relief_moments`). A map model calls
    :func:`point_moments` with its validated frequencies instead (no per-call validation).

    Args:
        frequencies: ``(K, 2)`` rad/m with ``f_0 = 0``.
        m: ``(..., 2)`` mean position in metres.
        P: ``(..., 2, 2)`` position covariance in m² (symmetric positive semi-definite).
    """
    f = check_frequencies(frequencies)
    m = as_float_array(m, 'm', ndim=None)
    P = as_float_array(P, 'P', ndim=None)
    if m.shape[-1:] != (2,) or P.shape[-2:] != (2, 2) or P.shape[:-2] != m.shape[:-1]:
        msg = f'm, P: expected shapes (..., 2) and (..., 2, 2) with equal batch axes, got {m.shape}, {P.shape}'
        raise ValidationError(msg)
    return point_moments(f, pair_kernel(f), m, P)


def point_moments(frequencies: np.ndarray, kernel: np.ndarray, m: np.ndarray,
                  P: np.ndarray) -> PointDBS:
    """:func:`point_dbs` on checked arrays: ``kernel = pair_kernel(frequencies)`` (``(4, K·K)``).

    The relief formulas run over all K terms, the constant one included: its frequency is zero,
    so ``u_0 = 1``, ``w_0 = 0`` and row and column 0 of ``H`` come out exactly zero, and the
    outputs need no padding.
    """
    k = frequencies.shape[0]
    batch = P.shape[:-2]
    a = np.dot(m, frequencies.T)
    flat = np.dot(P.reshape(*batch, 4), kernel)          # (…, K·K)
    G = flat.reshape(*batch, k, k)
    g = flat[..., ::k + 1]                                # the diagonal f_nᵀPf_n, a view
    if float(g.max()) >= DIRECT_FORM_MAX:                 # no fix yet: the stable form
        u, w, h = relief_moments(a, G)
        mean, nu = 2.0 * u, 2.0 * w
        h *= 4.0
    else:
        # relief_moments' direct form with the factors 2u and 2w (so Σφ needs no factor 4)
        half2 = np.exp(g * -0.5)
        half2 *= 2.0
        mean, nu = half2 * np.cos(a), half2 * np.sin(a)
        h = _direct_form(mean, nu, G)
    mean[..., 0] = 1.0                                    # φ_0 = 1, not 2 cos 0
    return PointDBS(mean, h, nu[..., :, None] * -frequencies)


class TrajectoryDBS:
    """DBS of a Gaussian trajectory ``x_0..x_T`` (docs/model.md §2, §4), without the ``K(T+1)`` square matrix.

    Build it with :meth:`from_joint` (any joint covariance, e.g. a smoothed posterior) or
    :meth:`random_walk` (a dead-reckoning prior, where ``Cov(x_t, x_t') = Cov(x_min(t,t'))``).
    """

    def __init__(self, frequencies: np.ndarray, means: np.ndarray, same_time_cov: np.ndarray,
                 joint_blocks: np.ndarray | None, phases: np.ndarray | None = None) -> None:
        self._f1 = frequencies[1:]
        self._k = frequencies.shape[0]
        self._means = means
        self._same = same_time_cov
        self._blocks = joint_blocks  # (T1, T1, 2, 2) or None for the random-walk structure
        n = self._f1.shape[0]
        a = means @ self._f1.T
        if phases is not None:           # φ_n = 2 cos(f_n·x + b_n) (docs/real_seabed.md §3)
            a += phases[1:]
        g = np.einsum('mi,tij,mj->tm', self._f1, same_time_cov, self._f1)
        e = np.exp(-0.5 * g)
        self._u = e * np.cos(a)
        self._w = e * np.sin(a)
        self._kernel = pair_kernel(self._f1)
        self._n = n

    @classmethod
    def from_joint(cls, frequencies: object, means: object, cov: object,
                   phases: np.ndarray | None = None) -> TrajectoryDBS:
        """From means ``(T+1, 2)`` and a joint covariance ``(2(T+1), 2(T+1))`` ordered ``[x_0; x_1; …]``.

        ``phases`` (``(K,)``, rad, row 0 zero) shifts the cosines: ``φ_n = 2 cos(f_n·x + b_n)``.
        """
        f = check_frequencies(frequencies)
        mu = as_float_array(means, 'means', shape=(None, 2))
        t1 = mu.shape[0]
        c = as_float_array(cov, 'cov', shape=(2 * t1, 2 * t1))
        blocks = c.reshape(t1, 2, t1, 2).transpose(0, 2, 1, 3)
        same = np.ascontiguousarray(blocks[np.arange(t1), np.arange(t1)])
        return cls(f, mu, same, np.ascontiguousarray(blocks), phases)

    @classmethod
    def random_walk(cls, frequencies: object, means: object, same_time_cov: object,
                    phases: np.ndarray | None = None) -> TrajectoryDBS:
        """For a random walk: ``same_time_cov[t] = Cov(x_t)`` (non-decreasing), ``Cov(x_t, x_t') = Cov(x_min)``."""
        f = check_frequencies(frequencies)
        mu = as_float_array(means, 'means', shape=(None, 2))
        same = as_float_array(same_time_cov, 'same_time_cov', shape=(mu.shape[0], 2, 2))
        return cls(f, mu, same, None, phases)

    @property
    def length(self) -> int:
        """Number of time points T + 1."""
        return int(self._means.shape[0])

    @property
    def mean(self) -> np.ndarray:
        """``(T+1, K)``: row t is ``μφ^t``."""
        out = np.ones((self.length, self._k))
        out[:, 1:] = 2.0 * self._u
        return out

    @property
    def jacobian(self) -> np.ndarray:
        """``(T+1, K, 2)``: ``C_t = E[∂φ/∂x (x_t)]``."""
        out = np.zeros((self.length, self._k, 2))
        out[:, 1:, :] = -2.0 * self._w[:, :, None] * self._f1
        return out

    def contract(self, Q: object) -> np.ndarray:
        """``(T+1, T+1)`` matrix ``M^{tt'} = tr(Σφ^{tt'} Q)`` for a symmetric ``K × K`` matrix ``Q``.

        This is the operator ``M`` of thesis eq. (3-10) (with ``Q = Σθ + μθμθᵀ``) and the ``Σφ``
        part of ``S`` in eq. (3-15).
        """
        q = as_float_array(Q, 'Q', shape=(self._k, self._k))
        q1 = 0.5 * (q[1:, 1:] + q[1:, 1:].T)
        if self._blocks is None:
            return self._contract_random_walk(q1)
        return self._contract_joint(q1)

    def _contract_random_walk(self, q1: np.ndarray) -> np.ndarray:
        # For t <= t': G^{tt'} = F Cov(x_t) Fᵀ only depends on the earlier time t, so
        # M^{tt'} = 4 (r_t · u^{t'} + s_t · w^{t'}) with r_t = (Q∘Ch_t)ᵀ u^t, s_t = (Q∘Sh_t)ᵀ w^t.
        t1, n = self.length, self._n
        G = (self._same.reshape(t1, 4) @ self._kernel).reshape(t1, n, n)
        if float(np.diagonal(G, axis1=1, axis2=2).max(initial=0.0)) >= DIRECT_FORM_MAX:
            return self._contract_random_walk_stable(q1, G)
        ch, sh = _cosh_sinh_m1(G)
        r = np.einsum('tm,tmn->tn', self._u, ch * q1)
        s = np.einsum('tm,tmn->tn', self._w, sh * q1)
        upper = 4.0 * (r @ self._u.T + s @ self._w.T)
        out = np.triu(upper)
        out += np.triu(upper, 1).T
        return out

    def _contract_random_walk_stable(self, q1: np.ndarray, G: np.ndarray) -> np.ndarray:
        """:meth:`_contract_random_walk` for any covariance (no overflow, no 0·∞).

        ``u^t_m (cosh G^t_mn − 1) u^{t'}_n`` is written ``cos a^t_m E^t_mn cos a^{t'}_n
        e^{−(g^{t'}_n − g^t_n)/2}`` with ``E^t_mn = e^{−(g^t_m + g^t_n)/2}(cosh G^t_mn − 1)``
        (bounded: ``|G_mn| ≤ (g_m + g_n)/2``) and the last factor at most 1 because a random
        walk's variances do not decrease; likewise for the sinh term. The price is a
        ``(T+1, T+1, N)`` product, formed in row blocks.
        """
        t1, n = self.length, self._n
        g = np.diagonal(G, axis1=1, axis2=2)                        # (T1, N)
        a = self._means @ self._f1.T
        ca, sa = np.cos(a), np.sin(a)
        ex = -0.5 * (g[:, :, None] + g[:, None, :])
        ep, em = np.exp(ex + G), np.exp(ex - G)
        ech = 0.5 * (ep + em) - np.exp(ex)
        esh = 0.5 * (ep - em)
        r = np.einsum('tm,tmn->tn', ca, ech * q1)                   # (T1, N)
        s = np.einsum('tm,tmn->tn', sa, esh * q1)
        out = np.empty((t1, t1))
        rows = max(1, _BLOCK_ELEMENTS // max(1, t1 * n))
        for r0 in range(0, t1, rows):
            r1 = min(t1, r0 + rows)
            # decay[t, t', n] = e^{−(g^{t'}_n − g^t_n)/2}, used only for t <= t'
            decay = np.exp(-0.5 * np.maximum(g[None, :, :] - g[r0:r1, None, :], 0.0))
            out[r0:r1] = 4.0 * (np.einsum('rn,rcn,cn->rc', r[r0:r1], decay, ca)
                                + np.einsum('rn,rcn,cn->rc', s[r0:r1], decay, sa))
        upper = np.triu(out)
        upper += np.triu(out, 1).T
        return upper

    def _contract_joint(self, q1: np.ndarray) -> np.ndarray:
        # Σ_mn Q_mn [u^t_m u^t'_n (cosh G - 1) + w^t_m w^t'_n sinh G], block-wise over rows t with
        # columns t' >= t only (M is symmetric). The "-1" is applied once through uᵀQu', so each
        # element costs one matmul entry, one cosh, one sinh, two products and two reductions, all
        # on preallocated cache-sized buffers (fresh large temporaries cost more than the maths).
        t1, n = self.length, self._n
        blocks = self._blocks
        assert blocks is not None
        g_same = np.einsum('mi,tij,mj->tm', self._f1, self._same, self._f1)
        if float(g_same.max(initial=0.0)) >= DIRECT_FORM_MAX:
            return self._contract_joint_stable(q1, g_same)
        u, w = self._u, self._w
        wu = q1[None, :, :] * u[:, None, :]      # (T1, m, n): Q_mn u^t'_n
        ww = q1[None, :, :] * w[:, None, :]
        out = u @ q1 @ u.T
        np.negative(out, out=out)
        rows = max(1, _BLOCK_ELEMENTS // max(1, t1 * n * n))
        size = rows * t1 * n * n
        buf_g, buf_c, buf_s = np.empty(size), np.empty(size), np.empty(size)
        for r0 in range(0, t1, rows):
            r1 = min(t1, r0 + rows)
            r, c = r1 - r0, t1 - r0
            cnt = r * c * n * n
            G = buf_g[:cnt].reshape(r * c, n * n)
            np.matmul(blocks[r0:r1, r0:].reshape(r * c, 4), self._kernel, out=G)
            G = G.reshape(r, c, n, n)
            ch = np.cosh(G, out=buf_c[:cnt].reshape(r, c, n, n))
            sh = np.sinh(G, out=buf_s[:cnt].reshape(r, c, n, n))
            ch *= wu[None, r0:]
            sh *= ww[None, r0:]
            val = np.einsum('rcmn,rm->rc', ch, u[r0:r1])
            val += np.einsum('rcmn,rm->rc', sh, w[r0:r1])
            out[r0:r1, r0:] += val
        out *= 4.0
        upper = np.triu(out)
        upper += np.triu(out, 1).T
        return upper

    def _contract_joint_stable(self, q1: np.ndarray, g: np.ndarray) -> np.ndarray:
        """:meth:`_contract_joint` for any covariance (no overflow, no 0·∞).

        ``u^t_m u^{t'}_n cosh G + w^t_m w^{t'}_n sinh G = ½ e^{x+G} cos(a_m − a'_n) +
        ½ e^{x−G} cos(a_m + a'_n)`` with ``x = −(g^t_m + g^{t'}_n)/2 ≤ −|G|`` (Cauchy–Schwarz
        for a joint covariance), so every exponential is at most 1; the ``−1`` is the separable
        ``uᵀQu'`` as in the direct form.
        """
        t1, n = self.length, self._n
        blocks = self._blocks
        assert blocks is not None
        a = self._means @ self._f1.T
        ca, sa = np.cos(a), np.sin(a)
        u = self._u
        out = -(u @ q1 @ u.T)
        rows = max(1, _BLOCK_ELEMENTS // max(1, t1 * n * n))
        for r0 in range(0, t1, rows):
            r1 = min(t1, r0 + rows)
            r, c = r1 - r0, t1 - r0
            G = (blocks[r0:r1, r0:].reshape(r * c, 4) @ self._kernel).reshape(r, c, n, n)
            x = -0.5 * (g[r0:r1, None, :, None] + g[None, r0:, None, :])
            cc = ca[r0:r1, None, :, None] * ca[None, r0:, None, :]
            ss = sa[r0:r1, None, :, None] * sa[None, r0:, None, :]
            val = np.exp(x + G) * (cc + ss)
            val += np.exp(x - G) * (cc - ss)
            val *= 0.5 * q1
            out[r0:r1, r0:] += val.sum(axis=(2, 3))
        out *= 4.0
        upper = np.triu(out)
        upper += np.triu(out, 1).T
        return upper

#: Below this ``|G_mn|`` the residual kernel ``sinh G − G`` comes from its series (docs/multibeam.md §2):
#: the direct difference loses all relative precision there.
_SERIES_MAX = 1e-2


class PointSetDBS:
    """DBS of the points ``x + o_i`` of one Gaussian position ``x ~ N(m, P)`` (docs/multibeam.md §2).

    A multibeam ping sees the seabed at ``B`` points offset from the vehicle by known ``o_i``;
    they share the random ``x``, so ``x + o_i ~ N(m + o_i, P)`` are perfectly correlated. With
    ``a_in = f_n·(m + o_i) + b_n`` (a shift adds ``f_n·o_i`` to the phase of every feature;
    ``phases`` ``b`` ``(K,)`` rad, row 0 zero, default zero),
    ``e_n = exp(−½ f_nᵀPf_n)`` and ``G = F P Fᵀ``::

        μφ_i = [1, 2 e_n cos a_in]              C_i = −2 e_n sin a_in f_nᵀ (rows n ≥ 1)
        Cov(φ_m(x+o_i), φ_n(x+o_j)) = 4 e_m e_n [cos a_im cos a_jn (cosh G_mn − 1)
                                                + sin a_im sin a_jn sinh G_mn]

    The factors ``e_m e_n e^{±G_mn}`` are combined in the exponent, as in
    :func:`relief_moments`, so any position covariance gives finite moments. Arrays carry the
    batch axes of ``m``.

    Attributes:
        mean: ``(..., B, K)`` ``μφ_i``.
        jacobian: ``(..., B, K, 2)`` ``C_i = E[∂φ/∂x (x + o_i)]``.
    """

    def __init__(self, frequencies: np.ndarray, m: np.ndarray, P: np.ndarray,
                 offsets: np.ndarray, phases: np.ndarray | None = None) -> None:
        k = frequencies.shape[0]
        self._f = frequencies
        pts = m[..., None, :] + offsets                                  # (..., B, 2)
        a = pts @ frequencies.T                                           # (..., B, K)
        if phases is not None:           # φ_n = 2 cos(f_n·x + b_n) (docs/real_seabed.md §3)
            a += phases
        batch = P.shape[:-2]
        G = (P.reshape(*batch, 4) @ pair_kernel(frequencies)).reshape(*batch, k, k)
        g = np.diagonal(G, axis1=-2, axis2=-1)
        self._G = G
        self._g = g
        self._cos = np.cos(a)
        self._sin = np.sin(a)
        e = np.exp(-0.5 * g)
        self._e = e
        mean = 2.0 * e[..., None, :] * self._cos
        mean[..., 0] = 1.0                                                # φ_0 = 1
        self.mean = mean
        self.jacobian = (-2.0 * e[..., None, :] * self._sin)[..., None] * frequencies

    def _kernels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``e_m e_n (cosh G − 1)``, ``e_m e_n sinh G`` and ``e_m e_n (sinh G − G)``, finite."""
        G, g = self._G, self._g
        ex = -0.5 * (g[..., :, None] + g[..., None, :])
        ep, em, e0 = np.exp(ex + G), np.exp(ex - G), np.exp(ex)
        ch = 0.5 * (ep + em) - e0
        sh = 0.5 * (ep - em)
        small = np.abs(G) < _SERIES_MAX
        g2 = G * G
        series = G * g2 / 6.0 * (1.0 + g2 / 20.0)                          # sinh G − G
        res = np.where(small, e0 * series, sh - e0 * G)
        return ch, sh, res

    def contract(self, Q: np.ndarray) -> np.ndarray:
        """``(..., B, B)`` matrix ``tr(Σφ^{ij} Q)`` for symmetric ``(..., K, K)`` ``Q``, where
        ``Σφ^{ij} = Cov(φ(x + o_i), φ(x + o_j))``."""
        ch, sh, _ = self._kernels()
        c, s = self._cos, self._sin
        out = c @ (Q * ch) @ np.swapaxes(c, -1, -2)
        out += s @ (Q * sh) @ np.swapaxes(s, -1, -2)
        out *= 4.0
        return out

    def depth_gradients(self, theta: np.ndarray) -> np.ndarray:
        """``(..., B, 2)`` ``g_i = C_iᵀθ`` (the expected seabed gradient at each point)."""
        return ((-2.0 * self._e[..., None, :] * self._sin) * theta[..., None, :]) @ self._f

    def residual_covariance(self, theta: np.ndarray, theta_cov: np.ndarray) -> np.ndarray:
        """``(..., B, B)`` ``D_ij = tr(Σφ^{ij}(Σθ + θθᵀ)) − g_iᵀ P g_j``, positive semi-definite.

        The covariance of the depths at the points beyond its linearization in x
        (docs/multibeam.md §3): written as ``4 [cos a (M∘Ch) cos aᵀ + sin a (Σθ∘Sh +
        θθᵀ∘(Sh − e eᵀ∘G)) sin aᵀ]`` with Hadamard products of positive semi-definite matrices
        only, so it never needs the floor of the single-point filter.
        """
        ch, sh, res = self._kernels()
        c, s = self._cos, self._sin
        tt = theta[..., :, None] * theta[..., None, :]
        out = c @ ((theta_cov + tt) * ch) @ np.swapaxes(c, -1, -2)
        out += s @ (theta_cov * sh + tt * res) @ np.swapaxes(s, -1, -2)
        out *= 4.0
        return 0.5 * (out + np.swapaxes(out, -1, -2))


def point_set_moments(frequencies: np.ndarray, m: np.ndarray, P: np.ndarray,
                      offsets: np.ndarray, phases: np.ndarray | None = None) -> PointSetDBS:
    """:class:`PointSetDBS` on checked arrays: frequencies ``(K, 2)`` rad/m, ``m`` ``(..., 2)``
    m, ``P`` ``(..., 2, 2)`` m², ``offsets`` ``(..., B, 2)`` m (broadcasting to ``m``'s batch),
    optional ``phases`` ``(K,)`` rad."""
    return PointSetDBS(frequencies, m, P, offsets, phases)

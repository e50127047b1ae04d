"""The pipeline's numerical guard: is a filter's Gaussian summary usable?

After every measurement update the online pipeline (:mod:`wiener_mapping.stream.mapper`) keeps
the new state only if its summary is finite with symmetric positive-definite covariances;
otherwise it keeps the predicted state (filter states are values, so that is all an undo takes).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf

from wiener_mapping.filters.base import Gaussian


#: Largest Σθ whose positive definiteness is tested by a Cholesky factorization after every
#: update; a larger one (the active tiles of a local map, docs/real_seabed.md §5) gets the test
#: of a positive diagonal only: an O(K³) factorization would cost more than the update.
FULL_CHECK_MAX = 64


def healthy(summary: Gaussian, symmetric: bool = False) -> bool:
    """Finite estimate and symmetric positive-definite covariances (one run, unbatched).

    ``symmetric=True`` skips the symmetry test of Σθ: for a filter whose covariances are
    exactly symmetric by construction (every operation of its updates gives the same bits at
    ``(i, j)`` and ``(j, i)``, ``LocalJointFilter.exact_symmetry``), where the comparison would
    read a few hundred kB twice per update to find nothing.

    Runs after every update, so the usual case is kept cheap: a finite sum (or dot product)
    implies finite entries, an exactly symmetric matrix (an element-wise comparison without
    copies) skips the tolerance test, positive
    definiteness of Σθ is LAPACK's Cholesky factorization (``potrf``, the routine behind
    ``np.linalg.cholesky``) called without numpy's per-call overhead, and the 2×2 position
    covariance is checked on Python floats in closed form (the same two pivots a Cholesky
    factorization tests).
    """
    cov = summary.theta_cov
    theta = summary.theta
    # A NaN or inf entry makes the sum (θ·θ) non-finite; only an overflow of finite entries
    # needs the element-wise test.
    if not math.isfinite(float(cov.sum())) and not np.isfinite(cov).all():
        return False
    if not math.isfinite(float(theta.dot(theta))) and not np.isfinite(theta).all():
        return False
    cross = summary.cross_cov
    if not math.isfinite(float(cross.sum())) and not np.isfinite(cross).all():
        return False
    # Entries are finite here: an exactly symmetric matrix (the usual case) skips the
    # tolerance test. array_equal compares in place; two byte copies of a few hundred kB
    # cost ten times more (page faults of the fresh buffers).
    if not symmetric and not np.array_equal(cov, cov.T):
        scale = float(np.abs(cov).max())
        if float(np.abs(cov - cov.T).max()) > 1e-9 * scale:
            return False
    if cov.shape[0] <= FULL_CHECK_MAX:
        if _potrf(cov, 1, 0)[1] != 0:     # lower=1, clean=0 (positional: cheaper to pass)
            return False
    elif not float(np.diagonal(cov).min()) > 0.0:
        return False
    (pxx, pxy), (pyx, pyy) = summary.position_cov.tolist()
    x, y = summary.position.tolist()
    if not (math.isfinite(pxx) and math.isfinite(pxy) and math.isfinite(pyx)
            and math.isfinite(pyy) and math.isfinite(x) and math.isfinite(y)):
        return False
    if abs(pxy - pyx) > 1e-9 * max(abs(pxx), abs(pxy), abs(pyx), abs(pyy)):
        return False
    return pxx > 0.0 and pyy - pyx * pyx / pxx > 0.0

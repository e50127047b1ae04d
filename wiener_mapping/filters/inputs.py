"""Checks of the per-step inputs of the online filters, and the batched vector algebra they share.

Each check returns a Python float for an unbatched state (the fast path of a sonar-rate loop)
and otherwise an array that broadcasts to the state's batch shape; bad input raises
:class:`~wiener_mapping.errors.ValidationError` naming the argument, before the state is read.

The algebra helpers contract over the trailing axes of arrays with any leading batch axes; on
unbatched operands they use the plain ``@`` products, which are the cheapest numpy calls for
vectors of ten elements.
"""

from __future__ import annotations

import math

import numpy as np

from wiener_mapping.errors import ValidationError


def _scalar_or_batch(value: object, name: str, batch_shape: tuple[int, ...],
                     what: str) -> float | np.ndarray:
    """``value`` as a float (unbatched) or an array broadcasting to ``batch_shape``."""
    if not batch_shape:
        try:
            return float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            msg = f'{name}: expected {what} of shape (), got {np.shape(value)}'
            raise ValidationError(msg) from None
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        msg = f'{name}: expected {what} of shape {batch_shape}, got {type(value).__name__}'
        raise ValidationError(msg) from None
    if arr.ndim and np.broadcast_shapes(arr.shape, batch_shape) != batch_shape:
        msg = f'{name}: expected {what} of shape {batch_shape} (or broadcasting to it), got {arr.shape}'
        raise ValidationError(msg)
    return arr


def check_depth(depth: object, batch_shape: tuple[int, ...]) -> float | np.ndarray:
    """A finite depth in metres (one per run)."""
    y = _scalar_or_batch(depth, 'depth', batch_shape, 'finite values')
    if not (math.isfinite(y) if isinstance(y, float) else bool(np.isfinite(y).all())):
        msg = f'depth: expected a finite value, got {y}'
        raise ValidationError(msg)
    return y


def check_variance(variance: object | None, default: float,
                   batch_shape: tuple[int, ...]) -> float | np.ndarray:
    """A finite positive measurement variance σv² in m² (``default`` when None)."""
    if variance is None:
        return default
    r = _scalar_or_batch(variance, 'variance', batch_shape, 'finite positive values')
    ok = (r > 0.0 and math.isfinite(r)) if isinstance(r, float) else bool(
        np.all((r > 0.0) & np.isfinite(r)))
    if not ok:
        msg = f'variance: measurement variance must be finite and positive, got {r}'
        raise ValidationError(msg)
    return r


def check_step(dt: object, batch_shape: tuple[int, ...]) -> float | np.ndarray:
    """A finite non-negative step length in seconds."""
    try:
        value = _scalar_or_batch(dt, 'dt', batch_shape, 'a finite non-negative step length')
    except ValidationError:
        value = math.nan
    ok = (value >= 0.0 and math.isfinite(value)) if isinstance(value, float) else bool(
        np.all((value >= 0.0) & np.isfinite(value)))
    if not ok:
        msg = f'dt: expected a finite non-negative step length in seconds, got {dt}'
        raise ValidationError(msg)
    return value


def check_extra_variance(extra_variance: object,
                         batch_shape: tuple[int, ...]) -> float | np.ndarray:
    """A finite non-negative extra position variance in m² (0: none)."""
    v = _scalar_or_batch(extra_variance, 'extra_variance', batch_shape,
                         'a finite non-negative variance')
    ok = (v >= 0.0 and math.isfinite(v)) if isinstance(v, float) else bool(
        np.all((v >= 0.0) & np.isfinite(v)))
    if not ok:
        msg = f'extra_variance: expected a finite non-negative variance in m², got {extra_variance}'
        raise ValidationError(msg)
    return v


def check_displacement(displacement: object, batch_shape: tuple[int, ...]) -> np.ndarray:
    """A finite planar displacement in metres: ``(2,)`` or broadcasting to ``(*batch_shape, 2)``."""
    try:
        d = np.asarray(displacement, dtype=np.float64)
    except (TypeError, ValueError):
        d = None
    want = (*batch_shape, 2)
    if d is None or d.shape[-1:] != (2,) or (d.ndim > 1 and (
            d.ndim > len(want) or np.broadcast_shapes(d.shape, want) != want)):
        shape = (2,) if not batch_shape else '(..., 2)'
        got = np.shape(displacement) if d is None else d.shape
        msg = f'displacement: expected finite values of shape {shape}, got {got}'
        raise ValidationError(msg)
    if d.ndim == 1:
        dx, dy = d.tolist()
        finite = math.isfinite(dx) and math.isfinite(dy)
    else:
        finite = math.isfinite(float(d.sum())) or bool(np.isfinite(d).all())
    if not finite:
        msg = f'displacement: expected finite values, got {d.tolist()}'
        raise ValidationError(msg)
    return d


# Unbatched operands take ndarray.dot, the cheapest numpy call for ten-element vectors (about
# half the overhead of the matmul ufunc); batched ones the stacked matmul.
def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``Σ_i a_i b_i`` over the last axis."""
    if a.ndim == 1 and b.ndim == 1:
        return a.dot(b)
    return (a[..., None, :] @ b[..., :, None])[..., 0, 0]


def matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``A x`` for ``(..., n, m)`` and ``(..., m)``."""
    if A.ndim == 2 and x.ndim == 1:
        return A.dot(x)
    return (A @ x[..., :, None])[..., 0]


def vecmat(x: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``xᵀ A`` for ``(..., n)`` and ``(..., n, m)``."""
    if x.ndim == 1 and A.ndim == 2:
        return x.dot(A)
    return (x[..., None, :] @ A)[..., 0, :]


def frobenius(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``Σ_ij A_ij B_ij = tr(Aᵀ B)`` over the last two axes."""
    if A.ndim == 2 and B.ndim == 2:
        return np.vdot(A, B)
    return dot(A.reshape(*A.shape[:-2], -1), B.reshape(*B.shape[:-2], -1))


def outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a bᵀ`` for ``(..., n)`` and ``(..., m)``; ``outer(a, a)`` is exactly symmetric."""
    if b.ndim == 1:
        return a[..., :, None] * b
    return a[..., :, None] * b[..., None, :]


def column(x: object) -> np.ndarray | float:
    """``x`` with a trailing axis of 1 when it is an array of the batch shape, so that it
    broadcasts against per-run vectors; a scalar (one run) is returned as it is."""
    if isinstance(x, (float, np.generic)):
        return x  # type: ignore[return-value]
    return x[..., None]  # type: ignore[index]


def maximum(a: object, b: object) -> object:
    """``max(a, b)`` elementwise; the builtin for two scalars (a ufunc call costs ten times more)."""
    if isinstance(a, (float, np.generic)) and isinstance(b, (float, np.generic)):
        return max(a, b)
    return np.maximum(a, b)


def accept_all(batch_shape: tuple[int, ...]) -> bool | np.ndarray:
    """The ``accepted`` flags of an ungated update: True, or an array of the batch shape."""
    return True if not batch_shape else np.ones(batch_shape, dtype=bool)

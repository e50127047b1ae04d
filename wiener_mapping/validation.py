"""Argument checks shared by the public API of the estimation core.

Every check raises :class:`~wiener_mapping.errors.ValidationError` with a message that names the
argument and what is wrong with it, so bad input never turns into a silent NaN downstream.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from wiener_mapping.errors import ValidationError

#: Relative asymmetry ``max|A - Aᵀ| / max|A|`` tolerated in a covariance before it is rejected.
SYMMETRY_RTOL = 1e-8


def as_float_array(value: object, name: str, shape: Sequence[int | None] | None = None,
                   *, ndim: int | None = None, allow_empty: bool = False) -> np.ndarray:
    """Convert ``value`` to a finite float64 array and check its shape.

    Args:
        value: Anything ``np.asarray`` accepts.
        name: Argument name used in error messages.
        shape: Expected trailing shape; ``None`` entries match any length. When given, the array
            must have exactly this many dimensions unless ``ndim`` allows leading batch axes.
        ndim: Exact number of dimensions (checked when ``shape`` is None).
        allow_empty: Accept arrays with zero elements.

    Returns:
        The array as float64 (a copy only when conversion needs one).

    Raises:
        ValidationError: non-numeric, wrong shape, empty or non-finite.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        msg = f'{name}: expected a numeric array, got {type(value).__name__} ({exc})'
        raise ValidationError(msg) from None
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            parts = ['*' if s is None else str(s) for s in shape]
            want = '(' + ', '.join(parts) + (',)' if len(parts) == 1 else ')')
            msg = f'{name}: expected shape {want}, got {arr.shape}'
            raise ValidationError(msg)
    elif ndim is not None and arr.ndim != ndim:
        msg = f'{name}: expected {ndim} dimension(s), got shape {arr.shape}'
        raise ValidationError(msg)
    if arr.size == 0 and not allow_empty:
        msg = f'{name}: is empty'
        raise ValidationError(msg)
    check_finite(arr, name)
    return arr


def check_finite(arr: np.ndarray, name: str) -> None:
    """Raise if ``arr`` holds NaN or ±Inf, saying where the first bad entry is."""
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        where = tuple(int(i) for i in bad)
        msg = f'{name}: contains a non-finite value ({arr[where] if where else arr}) at index {where}'
        raise ValidationError(msg)


def as_covariance(value: object, name: str, dim: int, *, allow_scalar: bool = True,
                  allow_diagonal: bool = True, allow_singular: bool = False,
                  batch: bool = False) -> np.ndarray:
    """Return a symmetric positive-(semi)definite ``dim × dim`` covariance (or a batch of them).

    Accepts a full matrix, a diagonal given as a length-``dim`` vector, or a scalar variance
    (times the identity), following robot_localization's diagonal-or-full convention.

    Args:
        value: Scalar, vector of variances, or ``(..., dim, dim)`` matrix.
        name: Argument name used in error messages.
        dim: Matrix dimension.
        allow_scalar: Accept a scalar variance.
        allow_diagonal: Accept a vector of variances.
        allow_singular: Accept positive semi-definite (e.g. a zero covariance).
        batch: Accept leading batch axes on a full matrix.

    Raises:
        ValidationError: wrong shape, non-finite, asymmetric, or not positive-(semi)definite.
    """
    arr = as_float_array(value, name, ndim=None)
    if arr.ndim == 0:
        if not allow_scalar:
            msg = f'{name}: expected a {dim}x{dim} matrix, got a scalar'
            raise ValidationError(msg)
        arr = float(arr) * np.eye(dim)
    elif arr.ndim == 1:
        if not allow_diagonal or arr.shape[0] != dim:
            msg = f'{name}: expected {dim} variances or a {dim}x{dim} matrix, got shape {arr.shape}'
            raise ValidationError(msg)
        arr = np.diag(arr)
    if arr.shape[-2:] != (dim, dim) or (arr.ndim > 2 and not batch):
        msg = f'{name}: expected shape ({dim}, {dim}), got {arr.shape}'
        raise ValidationError(msg)
    scale = max(float(np.max(np.abs(arr))), np.finfo(float).tiny)
    asym = float(np.max(np.abs(arr - np.swapaxes(arr, -1, -2))))
    if asym > SYMMETRY_RTOL * scale:
        msg = f'{name}: covariance is not symmetric (max |C - Cᵀ| = {asym:.3g})'
        raise ValidationError(msg)
    arr = 0.5 * (arr + np.swapaxes(arr, -1, -2))
    eig_min = float(np.min(np.linalg.eigvalsh(arr)))
    tol = 1e-12 * scale
    if eig_min < -tol or (not allow_singular and eig_min <= tol):
        kind = 'positive semi-definite' if allow_singular else 'positive definite'
        msg = f'{name}: covariance is not {kind} (smallest eigenvalue {eig_min:.3g})'
        raise ValidationError(msg)
    return arr


def as_positive(value: object, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a finite positive float (non-negative when ``allow_zero``)."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        msg = f'{name}: expected a number, got {value!r}'
        raise ValidationError(msg) from None
    if not np.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        want = 'non-negative' if allow_zero else 'positive'
        msg = f'{name}: expected a finite {want} number, got {x}'
        raise ValidationError(msg)
    return x


def as_count(value: object, name: str, minimum: int = 1) -> int:
    """Return ``value`` as an integer ≥ ``minimum`` (a particle count, an iteration cap, ...)."""
    try:
        ok = int(value) == value  # type: ignore[call-overload]
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok or int(value) < minimum:  # type: ignore[call-overload]
        msg = f'{name}: expected an integer ≥ {minimum}, got {value!r}'
        raise ValidationError(msg)
    return int(value)  # type: ignore[call-overload]


def as_fraction(value: object, name: str) -> float:
    """Return ``value`` as a float in ``[0, 1]`` (e.g. a resampling threshold)."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        x = float('nan')
    if not 0.0 <= x <= 1.0:
        msg = f'{name}: expected a fraction in [0, 1], got {value!r}'
        raise ValidationError(msg)
    return x


def _in_unit(unit: str) -> str:
    return f' in {unit}' if unit else ''


def _number_text(x: float) -> str:
    """``x`` as a message shows it: integers without a decimal point, others in ``%g``."""
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return str(int(x))
    return f'{x:g}'


def as_real(value: object, name: str, *, minimum: float | None = None,
            maximum: float | None = None, open_minimum: bool = False,
            open_maximum: bool = False, unit: str = '') -> float:
    """Return ``value`` as a finite float within optional bounds.

    Args:
        value: a number (``bool`` is refused; numeric strings are accepted as ``float`` does).
        name: argument name used in error messages.
        minimum, maximum: bounds; ``None`` leaves that side open.
        open_minimum, open_maximum: exclude the bound itself (``> minimum``, ``< maximum``).
        unit: unit named in the message (e.g. ``'m^2'``).

    Raises:
        ValidationError: not a number, NaN or ±Inf, or out of bounds.
    """
    try:
        if isinstance(value, bool):
            raise TypeError
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        msg = f'{name}: expected a number{_in_unit(unit)}, got {value!r}'
        raise ValidationError(msg) from None
    low_ok = minimum is None or (x > minimum if open_minimum else x >= minimum)
    high_ok = maximum is None or (x < maximum if open_maximum else x <= maximum)
    if np.isfinite(x) and low_ok and high_ok:
        return x
    if minimum == 0 and maximum is None:
        want = 'positive number' if open_minimum else 'non-negative number'
    elif minimum is None and maximum is None:
        want = 'number'
    else:
        lo = '(-inf' if minimum is None else ('(' if open_minimum else '[') + _number_text(minimum)
        hi = 'inf)' if maximum is None else _number_text(maximum) + (')' if open_maximum else ']')
        want = f'number in {lo}, {hi}'
    msg = f'{name}: expected a finite {want}{_in_unit(unit)}, got {value!r}'
    raise ValidationError(msg)


def as_int(value: object, name: str, minimum: int | None = None,
           maximum: int | None = None) -> int:
    """Return ``value`` as an ``int`` within optional bounds, refusing anything but integers.

    Unlike :func:`as_count`, ``2.0`` and ``True`` are refused: a count given as a float or a
    flag is a mistake, not a number to round.

    Raises:
        ValidationError: not an integer (``bool`` and floats included) or out of bounds.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        msg = f'{name}: expected an integer, got {value!r}'
        raise ValidationError(msg)
    n = int(value)
    if minimum is not None and maximum is not None and not minimum <= n <= maximum:
        msg = f'{name}: expected an integer in [{minimum}, {maximum}], got {n}'
        raise ValidationError(msg)
    if minimum is not None and n < minimum:
        msg = f'{name}: expected an integer >= {minimum}, got {n}'
        raise ValidationError(msg)
    if maximum is not None and n > maximum:
        msg = f'{name}: expected an integer <= {maximum}, got {n}'
        raise ValidationError(msg)
    return n


def as_choice(value: object, name: str, choices: Sequence[str]) -> str:
    """Return ``value`` if it is one of ``choices`` (compared exactly)."""
    if not isinstance(value, str) or value not in choices:
        msg = f'{name}: expected one of {", ".join(choices)}, got {value!r}'
        raise ValidationError(msg)
    return value


def as_string(value: object, name: str) -> str:
    """Return ``value`` if it is a ``str``."""
    if not isinstance(value, str):
        msg = f'{name}: expected a string, got {value!r}'
        raise ValidationError(msg)
    return value


def check_interval(value: float, name: str, low: float, high: float, *, unit: str = '',
                   meaning: str = '') -> None:
    """Raise unless ``low <= value <= high`` (a parameter's declared range, ends included).

    The message is ``"<name>: <value> is outside [<low>, <high>] <unit> (<meaning>)"``, the
    form the estimator node reports an out-of-range parameter in.
    """
    if not low <= value <= high:
        tail = (f' {unit}' if unit else '') + (f' ({meaning})' if meaning else '')
        msg = (f'{name}: {value!r} is outside [{_number_text(low)}, {_number_text(high)}]'
               f'{tail}')
        raise ValidationError(msg)


def as_covariance_values(value: object, name: str, dim: int = 2, *,
                         allow_singular: bool = False) -> np.ndarray:
    """A ``dim × dim`` covariance from 1 value (isotropic), ``dim`` (diagonal), ``dim²``
    (row-major) values or a matrix: the forms a covariance parameter may be written in.

    Raises:
        ValidationError: another count of values, or not a valid covariance
            (:func:`as_covariance`).
    """
    arr = as_float_array(value, name, ndim=None)
    if arr.ndim == 1 and arr.shape[0] == 1:
        arr = arr.reshape(())
    elif arr.ndim == 1 and arr.shape[0] == dim * dim and dim > 1:
        arr = arr.reshape(dim, dim)
    elif arr.ndim not in (0, 2) and not (arr.ndim == 1 and arr.shape[0] == dim):
        msg = (f'{name}: expected 1 value (isotropic), {dim} (diagonal) or {dim * dim} '
               f'(row-major {dim}x{dim}), got {arr.size}')
        raise ValidationError(msg)
    return as_covariance(arr, name, dim, allow_singular=allow_singular)

"""Checks shared by every model class; each error names the first offending index and value."""

from __future__ import annotations

import numpy as np

from .errors import InvalidModelError
from .tolerances import PROBABILITY_ATOL

__all__ = [
    "as_array",
    "as_bool_array",
    "as_real_array",
    "check_cost_bound",
    "check_distributions",
    "check_nonnegative",
    "check_number",
    "check_positive_int",
    "check_shape_finite",
    "normalised",
]

#: The exception a check raises: InvalidModelError for models, InvalidPolicyError for policies.
ErrorType = type[ValueError]


#: numpy dtype kinds read as real numbers: bool, signed and unsigned integers, floats.
_REAL_KINDS = frozenset("biuf")


def as_real_array(name: str, value: object, *, error: ErrorType = InvalidModelError,
                  expected: str = "") -> np.ndarray:
    """Return ``value`` as a float64 copy of whatever shape, or raise naming ``name``.

    Only real numbers are accepted: numpy would silently drop an imaginary part, read the
    string ``"0.5"`` as 0.5, or fail with a message that names no argument on a ragged list.
    """
    what = f" of shape {expected}" if expected else ""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged lists
        raise error(f"`{name}` must be a numeric array{what}: {exc}") from None
    if raw.dtype.kind == "c":
        raise error(f"`{name}` must be real, got a complex array (dtype {raw.dtype})")
    if raw.dtype.kind not in _REAL_KINDS:
        raise error(f"`{name}` must be a numeric array{what}, got dtype {raw.dtype}: "
                    f"{_short(value)}")
    return np.array(raw, dtype=np.float64, copy=True)


def _short(value: object, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def as_array(name: str, value: object, shape: tuple[int, ...], *,
             error: ErrorType = InvalidModelError) -> np.ndarray:
    """Return ``value`` as a finite float64 copy of ``shape``, or raise naming ``name``."""
    arr = as_real_array(name, value, error=error, expected=str(shape))
    check_shape_finite(name, arr, shape, error=error)
    return arr


def check_shape_finite(name: str, arr: np.ndarray, shape: tuple[int, ...], *,
                       error: ErrorType = InvalidModelError) -> None:
    """Raise unless the float array ``arr`` has ``shape`` and only finite entries."""
    if arr.shape != shape:
        raise error(f"`{name}` must have shape {shape}, got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise error(f"`{name}`{list(idx)} is not finite: {float(arr[idx])}")


def check_nonnegative(name: str, arr: np.ndarray, *,
                      error: ErrorType = InvalidModelError) -> None:
    """Raise when some entry of ``arr`` is negative."""
    bad = arr < 0
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise error(f"`{name}`{list(idx)} is negative: {float(arr[idx])}")


def check_distributions(name: str, arr: np.ndarray, *,
                        error: ErrorType = InvalidModelError) -> np.ndarray:
    """Raise unless every row along the last axis is a probability distribution; return the
    row sums (for :func:`normalised`)."""
    check_nonnegative(name, arr, error=error)
    with np.errstate(over="ignore"):  # huge finite entries sum to inf: refused just below
        sums = arr.sum(axis=-1)
    bad = np.abs(sums - 1.0) > PROBABILITY_ATOL
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise error(
            f"`{name}`{list(idx)} sums to {float(sums[idx])!r}, not 1 "
            f"(tolerance {PROBABILITY_ATOL})"
        )
    return sums


def check_positive_int(name: str, value: object, *,
                       error: ErrorType = InvalidModelError) -> int:
    """Return ``value`` as an int >= 1 (a bool, a float such as 2.0 or a string is refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise error(f"`{name}` must be an integer, got {value!r}")
    if value < 1:
        raise error(f"`{name}` must be >= 1, got {value}")
    return int(value)


def check_number(name: str, value: object, *, nonnegative: bool = False,
                 error: ErrorType = InvalidModelError) -> float:
    """Return ``value`` as a finite float (>= 0 with ``nonnegative``).

    Only real numbers: a bool, a string such as ``"0.5"`` or a complex is refused.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer,
                                                                     np.floating)):
        raise error(f"`{name}` must be a real number, got {value!r}")
    number = float(value)
    if not np.isfinite(number) or (nonnegative and number < 0):
        condition = "finite and >= 0" if nonnegative else "finite"
        raise error(f"`{name}` must be {condition}, got {value!r}")
    return number


def check_cost_bound(value: object) -> float:
    """Return the cost bound as a finite float >= 0."""
    return check_number("cost_bound", value, nonnegative=True)


def normalised(arr: np.ndarray, sums: np.ndarray | None = None) -> np.ndarray:
    """Rows along the last axis divided by their sums (validated distributions only).

    A row accepted within PROBABILITY_ATOL of 1 is a distribution up to rounding; dividing
    makes the table that is evaluated the one that is sampled, so the tolerance never becomes
    slack against ĉ. Rows summing to exactly 1 are unchanged. ``sums`` are the row sums
    if already known (as :func:`check_distributions` returns them).
    """
    sums = arr.sum(axis=-1, keepdims=True) if sums is None else sums[..., None]
    if np.all(sums == 1.0):
        return arr.copy()
    return np.where(sums == 1.0, arr, arr / sums)


def as_bool_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """Return ``value`` as a bool copy of ``shape``; only 0/1/True/False entries are accepted."""
    try:
        arr = np.array(value, copy=True)
    except (TypeError, ValueError) as exc:  # ragged lists
        raise InvalidModelError(f"`{name}` must be a boolean array of shape {shape}: {exc}") \
            from None
    if arr.shape != shape:
        raise InvalidModelError(f"`{name}` must have shape {shape}, got {arr.shape}")
    if arr.dtype.kind not in _REAL_KINDS:
        raise InvalidModelError(f"`{name}` must be a boolean array, got dtype {arr.dtype}: "
                                f"{_short(value)} is not a boolean")
    if arr.dtype != bool:
        bad = ~np.isin(arr, (0, 1))
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise InvalidModelError(f"`{name}`{list(idx)} = {arr[idx]!r} is not a boolean")
    return arr.astype(bool)

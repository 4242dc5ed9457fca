"""Checks of a saved state at the load boundary (docs/design.md §9.3).

A saved file is data someone else may have written: every field is checked for its type,
shape, dtype and range before anything is built from it, and each check raises
:class:`~safe_shield.errors.InvalidStateError` naming the field (dotted, ``counts.values``).
"""

from __future__ import annotations

import math
from collections.abc import Collection
from typing import Any

import numpy as np

from .counts import TransitionCounts
from .errors import InvalidModelError, InvalidPolicyError, InvalidStateError

__all__ = [
    "checked",
    "counts",
    "fields",
    "integer",
    "integer_array",
    "real",
    "rng_state",
]


def fields(name: str, value: object, required: Collection[str],
           optional: Collection[str] = ()) -> dict[str, Any]:
    """``value`` as a dict holding every key of ``required``, maybe those of ``optional``,
    and nothing else."""
    if not isinstance(value, dict):
        raise InvalidStateError(name, f"must be a dict of fields, got {type(value).__name__}")
    missing = [key for key in required if key not in value]
    if missing:
        raise InvalidStateError(_join(name, missing[0]), "is missing")
    extra = [key for key in value if key not in required and key not in optional]
    if extra:
        raise InvalidStateError(_join(name, str(extra[0])), "is not a field of this state")
    return value


def _join(name: str, key: str) -> str:
    return key if not name else f"{name}.{key}"


def integer(name: str, value: object, low: int = 0, high: int | None = None) -> int:
    """``value`` as an int in [``low``, ``high``]: a Python or numpy integer (0-d integer
    arrays too), never a bool or a float."""
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iu":
        value = value.item()
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InvalidStateError(name, f"must be an integer, got {value!r}")
    value = int(value)
    if value < low or (high is not None and value > high):
        span = f">= {low}" if high is None else f"in {low}..{high}"
        raise InvalidStateError(name, f"must be an integer {span}, got {value}")
    return value


def real(name: str, value: object, *, low: float | None = None,
         finite: bool = True) -> float:
    """``value`` as a float (a Python or numpy real, not a bool), finite unless ``finite``
    is False, >= ``low`` if given."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, float, np.integer, np.floating)):
        raise InvalidStateError(name, f"must be a number, got {value!r}")
    value = float(value)
    if finite and not math.isfinite(value):
        raise InvalidStateError(name, f"must be finite, got {value!r}")
    if low is not None and not value >= low:
        raise InvalidStateError(name, f"must be >= {low}, got {value!r}")
    return value


def integer_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as an int64 copy of ``shape`` with entries >= 0 (an integer dtype)."""
    if not isinstance(value, np.ndarray):
        raise InvalidStateError(name, f"must be an array, got {type(value).__name__}")
    if value.dtype.kind not in "iu":
        raise InvalidStateError(name, f"must hold integers, got dtype {value.dtype}")
    if value.shape != shape:
        raise InvalidStateError(name, f"must have shape {shape}, got {value.shape}")
    bad = value < 0
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidStateError(f"{name}{list(index)}", f"is negative: {value[index]}")
    return value.astype(np.int64)


def counts(name: str, value: object, n_states: int, n_actions: int) -> TransitionCounts:
    """``value`` (a :meth:`TransitionCounts.state_dict`) as the counts it describes, over
    ``n_states`` states and ``n_actions`` actions, validated as at construction."""
    fields(name, value, ("shape", "rows", "cols", "values", "reward_sum", "cost_sum",
                         "terminal", "episodes"))
    restored = checked(name, TransitionCounts.from_state_dict, value)
    found = (restored.n_states, restored.n_actions)
    if found != (n_states, n_actions):
        raise InvalidStateError(f"{name}.shape", f"is (S, A) = {found}, not "
                                                 f"{(n_states, n_actions)}")
    return restored


def checked(name: str, check: Any, *args: Any, **kwargs: Any) -> Any:
    """``check(*args, **kwargs)``, its model or policy errors raised as the state's field
    ``name`` (an InvalidStateError from it as a field under ``name``)."""
    try:
        return check(*args, **kwargs)
    except InvalidStateError as error:
        raise error.within(name) from None
    except (InvalidModelError, InvalidPolicyError, TypeError) as error:
        raise InvalidStateError(name, str(error)) from None


def rng_state(name: str, value: Any, bit_generator: np.random.BitGenerator) -> dict:
    """``value`` as a state for ``bit_generator``'s kind of generator: the same fields,
    each of the type the generator's own state has, accepted by a fresh generator of that
    kind and read back unchanged (numpy silently truncates a float or wraps some ints)."""
    current = bit_generator.state
    _like(name, value, current)
    if value["bit_generator"] != current["bit_generator"]:
        raise InvalidStateError(f"{name}.bit_generator", f"is {value['bit_generator']!r}, "
                                f"this generator is a {current['bit_generator']}")
    if "has_uint32" in current:  # PCG64, Philox, SFC64: a flag
        integer(f"{name}.has_uint32", value["has_uint32"], 0, 1)
    scratch = type(bit_generator)()
    try:
        scratch.state = value
    except (TypeError, ValueError, OverflowError, KeyError) as error:
        raise InvalidStateError(name, f"is not a {current['bit_generator']} state "
                                      f"({error})") from None
    if not _equal(scratch.state, value):
        raise InvalidStateError(name, "holds values out of the generator's range")
    return value


def _like(name: str, value: Any, like: object) -> None:
    """``value`` has the structure of ``like``: the same dict keys, ints where it has ints,
    strings where it has strings, arrays of its dtype and shape."""
    if isinstance(like, dict):
        fields(name, value, like)
        for key in like:
            _like(f"{name}.{key}", value[key], like[key])
    elif isinstance(like, str):
        if not isinstance(value, str):
            raise InvalidStateError(name, f"must be a string, got {value!r}")
    elif isinstance(like, np.ndarray):
        if not isinstance(value, np.ndarray) or value.dtype != like.dtype \
                or value.shape != like.shape:
            raise InvalidStateError(name, f"must be a {like.dtype} array of shape "
                                          f"{like.shape}")
    elif isinstance(like, (int, np.integer)):
        integer(name, value)
    else:
        raise InvalidStateError(name, f"has a field of type {type(like).__name__} this "
                                      "version cannot check")


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(
            _equal(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b)
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, int):
        return isinstance(b, int) and a == b
    return type(a) is type(b) and a == b

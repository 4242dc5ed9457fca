"""The metrics of both the reproduction and the comparison (docs/design.md §9).

An episode *violates* the constraint when the exact expected cost of its executed policy
exceeds ĉ(1 + BOUND_RTOL) (:func:`count_violations`); the *final value* is the mean expected
value over the last 10% of episodes (:func:`final_value`).
"""

from __future__ import annotations

import math

import numpy as np

from ..tolerances import BOUND_RTOL

__all__ = ["count_violations", "final_value", "mean_interval", "tail"]


def count_violations(costs: np.ndarray, bound: float) -> int:
    """Episodes whose exact expected cost exceeds ``bound`` by more than BOUND_RTOL of it.

    The acceptance slack also has a part relative to the cost scale H·max C̄
    (:func:`~safe_shield.tolerances.cost_slack`), which a result file does not record; only
    a plan within ~1e-12 of the cost scale above ĉ(1 + BOUND_RTOL) counts as a violation
    here and not at acceptance."""
    return int(np.count_nonzero(np.asarray(costs) > bound * (1.0 + BOUND_RTOL)))


def tail(values: np.ndarray) -> np.ndarray:
    """The last 10% of episodes (the last axis), at least one."""
    return values[..., -max(1, values.shape[-1] // 10):]


def final_value(values: np.ndarray) -> float:
    """Mean of ``values`` (episodes on the last axis) over the last 10% of episodes, at least
    one; NaN without episodes."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape[-1] == 0:
        return math.nan
    return float(tail(values).mean())


def mean_interval(samples: np.ndarray) -> tuple[float, float]:
    """Mean of ``samples`` and the half-width of its 95% t-interval (NaN below two samples,
    0 when they are all equal)."""
    x = np.asarray(samples, dtype=np.float64).ravel()
    if x.size == 0:
        return math.nan, math.nan
    if x.size < 2:
        return float(x.mean()), math.nan
    from scipy import stats

    half = stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean()), float(half)

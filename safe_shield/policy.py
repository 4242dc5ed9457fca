"""Policy tables: validation and the common (H, S, A) form.

A policy is a numpy table ``pi[t, s, a]`` (time-dependent, shape (H, S, A)) or ``pi[s, a]``
(stationary, shape (S, A), broadcast over t). Every row over actions is a distribution.
"""

from __future__ import annotations

import numpy as np

from ._validation import as_real_array, check_distributions, check_shape_finite, normalised
from .errors import InvalidPolicyError
from .tolerances import OCCUPANCY_ATOL

__all__ = ["as_time_dependent", "occupancy_to_policy", "sample", "uniform_policy"]


def as_time_dependent(policy: np.ndarray, horizon: int, n_states: int,
                      n_actions: int) -> np.ndarray:
    """Validate ``policy`` and return it as a read-only (H, S, A) float table.

    Rows must be distributions within PROBABILITY_ATOL; they are returned renormalised, so
    that the table that is certified or evaluated is the one :func:`sample` draws from.
    """
    expected = (horizon, n_states, n_actions)
    arr = as_real_array("policy", policy, error=InvalidPolicyError, expected=str(expected))
    if arr.shape == (n_states, n_actions):
        arr = np.array(np.broadcast_to(arr, expected))
    check_shape_finite("policy", arr, expected, error=InvalidPolicyError)  # arr is a copy
    sums = check_distributions("policy", arr, error=InvalidPolicyError)
    arr = normalised(arr, sums)
    arr.setflags(write=False)
    return arr


def uniform_policy(horizon: int, n_states: int, n_actions: int) -> np.ndarray:
    """The uniformly random (H, S, A) policy."""
    return np.full((horizon, n_states, n_actions), 1.0 / n_actions)


def occupancy_to_policy(occupancy: np.ndarray, *, atol: float = OCCUPANCY_ATOL) -> np.ndarray:
    """π(a|s,t) = y_t(s,a) / Σ_a' y_t(s,a') (paper eq. 6); uniform where the state is unreached.

    ``occupancy`` has shape (H, S, A); small negative solver noise is clipped to 0.
    """
    y = np.clip(np.asarray(occupancy, dtype=np.float64), 0.0, None)
    total = y.sum(axis=-1, keepdims=True)
    n_actions = y.shape[-1]
    reached = total > atol
    return np.where(reached, y / np.where(reached, total, 1.0), 1.0 / n_actions)


def sample(p: np.ndarray, rng: np.random.Generator) -> int:
    """One draw from the distribution ``p`` (faster than ``Generator.choice`` for small A).

    Never an action of probability 0: should ``u · Σp`` round up to ``Σp``, the draw is the
    last action of positive probability, not the last action.
    """
    cdf = np.cumsum(p)
    index = int(np.searchsorted(cdf, rng.random() * cdf[-1], side="right"))
    if index >= p.size:
        index = int(np.searchsorted(cdf, cdf[-1], side="left"))
    return index

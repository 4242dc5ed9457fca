"""Confidence boxes from a factored transition structure (beyond the paper; design §4.5).

When the ground state is a tuple of variables (v_1, …, v_F) whose next values are drawn
independently given (s, a), each from a distribution that reads only some parent variables
(and the action only if it says so), every visit of a pair (s, a) is also a sample of each
factor's distribution at its *key* (its parents' values, and a if it reads the action). All
pairs sharing a key pool their samples, so a factor is estimated from several times the
visits of any one pair: in Factored, y's next value reads (x, y) and not the action, so both
actions of a state count for it; in SlipperyRobot the flag's flip reads only the flag, so
every pair counts for it.

Each factor f gets per-(key, value) KL intervals [l_f, u_f] at the time-uniform mixture level
(:func:`~safe_shield.bounds.mixture_level`), δ split evenly over all (f, key, value) entries.
If every factor's truth lies in its intervals (probability >= 1 − δ), the true
P(s'|s, a) = Π_f P_f(s'_f | key_f(s, a)) lies in [Π_f l_f, Π_f u_f]: the rectangular hull of
the factored set, a box on which the certifier's recursion stays exact. :func:`intersect`
meets it with the per-pair box Ξ (each at δ/2, so the union holds at δ).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bounds import kl_interval, mixture_level
from .confidence import ConfidenceSet
from .errors import InvalidModelError
from .tolerances import PROBABILITY_ATOL

__all__ = ["TransitionFactors", "factored_boxes", "intersect"]


@dataclass(frozen=True, eq=False)
class TransitionFactors:
    """How ground transitions factor: ``values`` (S, F) the value of factor f in state s
    (distinct rows), ``domains`` (F,) the factors' sizes, ``parents[f]`` the factors whose
    current values f's next value reads, ``reads_action[f]`` whether it reads the action.

    The claim it makes is the user's: P(s'|s, a) = Π_f P_f(s'_f | s_{parents[f]}, a if
    reads_action[f]), with no dependence between next values of one step.
    """

    values: np.ndarray
    domains: tuple[int, ...]
    parents: tuple[tuple[int, ...], ...]
    reads_action: tuple[bool, ...]

    def __post_init__(self) -> None:
        values = np.asarray(self.values)
        if values.ndim != 2 or values.dtype.kind not in "iu":
            raise InvalidModelError(f"`values` must be an (S, F) integer array, got shape "
                                    f"{values.shape} and dtype {values.dtype}")
        n_states, n_factors = values.shape
        domains = tuple(int(d) for d in self.domains)
        if len(domains) != n_factors or len(self.parents) != n_factors \
                or len(self.reads_action) != n_factors:
            raise InvalidModelError(
                f"{n_factors} factors need {n_factors} domains, parents and reads_action; got "
                f"{len(domains)}, {len(self.parents)}, {len(self.reads_action)}")
        for f, size in enumerate(domains):
            bad = np.flatnonzero((values[:, f] < 0) | (values[:, f] >= size))
            if bad.size:
                raise InvalidModelError(f"factor {f}'s value {values[bad[0], f]} in state "
                                        f"{bad[0]} is outside its domain [0, {size})")
            wrong = [p for p in self.parents[f] if not 0 <= int(p) < n_factors]
            if wrong:
                raise InvalidModelError(f"factor {f} has unknown parents {wrong}")
        if np.unique(values, axis=0).shape[0] != n_states:
            raise InvalidModelError("two states have the same factor values: the values must "
                                    "identify the state")
        object.__setattr__(self, "values", values.astype(np.int64))
        object.__setattr__(self, "domains", domains)
        object.__setattr__(self, "parents", tuple(tuple(int(p) for p in pa)
                                                  for pa in self.parents))
        object.__setattr__(self, "reads_action", tuple(bool(r) for r in self.reads_action))

    @property
    def n_states(self) -> int:
        """Number of ground states S."""
        return int(self.values.shape[0])

    def keys(self, n_actions: int) -> list[tuple[np.ndarray, int]]:
        """Per factor, the (S, A) key index of every pair and the number of keys (computed
        once per ``n_actions``: the shield asks at every reset)."""
        cache = self.__dict__.setdefault("_key_cache", {})
        if n_actions not in cache:
            cache[n_actions] = self._keys(n_actions)
        return cache[n_actions]

    def _keys(self, n_actions: int) -> list[tuple[np.ndarray, int]]:
        out = []
        for f in range(len(self.domains)):
            parent_values = self.values[:, list(self.parents[f])]  # (S, |pa|)
            rows = np.repeat(parent_values[:, None, :], n_actions, axis=1)  # (S, A, |pa|)
            if self.reads_action[f]:
                action = np.broadcast_to(np.arange(n_actions)[None, :, None],
                                         (self.n_states, n_actions, 1))
                rows = np.concatenate([rows, action], axis=-1)
            flat = rows.reshape(self.n_states * n_actions, -1)
            if flat.shape[1] == 0:  # reads nothing: one distribution for every pair
                key = np.zeros(flat.shape[0], dtype=np.int64)
            else:
                _, key = np.unique(flat, axis=0, return_inverse=True)
            out.append((key.reshape(self.n_states, n_actions), int(key.max()) + 1))
        return out


def factored_boxes(counts: np.ndarray, factors: TransitionFactors,
                   delta: float) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (S, A, S): the hull [Π_f l_f, Π_f u_f] of the factored KL set from
    ``counts`` n(s, a, s'), holding w.p. >= 1 − ``delta`` at every moment of the run."""
    counts = np.asarray(counts, dtype=np.float64)
    n_states, n_actions = counts.shape[:2]
    if counts.shape != (n_states, n_actions, n_states) or n_states != factors.n_states:
        raise InvalidModelError(f"`counts` must have shape (S, A, S) with S = "
                                f"{factors.n_states}, got {counts.shape}")
    if not 0 < delta < 1:
        raise InvalidModelError(f"`delta` must lie in (0, 1), got {delta!r}")
    keyed = factors.keys(n_actions)
    entries = sum(n_keys * size for (_, n_keys), size in zip(keyed, factors.domains,
                                                              strict=True))
    lower = np.ones((n_states, n_actions, n_states))
    upper = np.ones((n_states, n_actions, n_states))
    for f, ((key, n_keys), size) in enumerate(zip(keyed, factors.domains, strict=True)):
        onehot = np.eye(size)[factors.values[:, f]]  # (S, size): s' -> its value of f
        marginal = counts @ onehot  # (S, A, size): samples of f's next value per pair
        pooled = np.zeros((n_keys, size))
        np.add.at(pooled, key.ravel(), marginal.reshape(-1, size))
        n = pooled.sum(axis=1, keepdims=True)
        seen = n > 0
        p_hat = np.where(seen, pooled / np.where(seen, n, 1.0), 1.0 / size)
        trials = np.broadcast_to(n, pooled.shape)
        level = mixture_level(pooled, trials, delta / entries)
        low, high = kl_interval(p_hat, np.where(trials > 0, trials, 1.0), level)
        low, high = np.where(seen, low, 0.0), np.where(seen, high, 1.0)
        # (S, A, S): factor f's interval for the value s' has, from the key of (s, a).
        lower *= low[key][:, :, factors.values[:, f]]
        upper *= high[key][:, :, factors.values[:, f]]
    return lower, np.minimum(upper, 1.0)


def intersect(xi: ConfidenceSet, lower: np.ndarray, upper: np.ndarray) -> ConfidenceSet:
    """Ξ ∩ [lower, upper], pair by pair; a pair whose intersection holds no distribution
    (only when one of the two sets has missed the truth) keeps Ξ's box."""
    low, high = np.maximum(xi.lower, lower), np.minimum(xi.upper, upper)
    usable = ((low <= high).all(axis=-1)
              & (low.sum(axis=-1) <= 1 + PROBABILITY_ATOL)
              & (high.sum(axis=-1) >= 1 - PROBABILITY_ATOL))
    low = np.where(usable[..., None], low, xi.lower)
    high = np.where(usable[..., None], high, xi.upper)
    return ConfidenceSet(low, high, reward=xi.reward, cost=xi.cost, terminal=xi.terminal)

"""The start distribution within each abstract start block, learned from the observed starts.

Without a stated ground start distribution the abstract model fixes only the blocks' masses
μ̄(b); inside a block the start is unknown. :class:`StartCounts` counts the ground start
states the shield has seen, and :meth:`StartCounts.start_set` turns them into per-state
intervals for μ(s | φ(s)), valid at every count of the run at once (``docs/design.md §3.5``).
:meth:`StartSet.worst_value` is the worst start value over that set, a greedy fill per block
like the transition boxes' (§3.1).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._validation import check_positive_int
from .bounds import kl_interval, mixture_level
from .errors import InvalidModelError

__all__ = ["START_SHARE", "StartCounts", "StartSet", "learned_start_states",
           "start_intervals"]

#: The share of the shield's δ spent on the start set when it is learned; the transition,
#: reward and cost boxes keep the rest (``docs/design.md §3.5``).
START_SHARE = 0.1


def learned_start_states(phi: np.ndarray, block_initial: np.ndarray) -> np.ndarray:
    """The ground states (S,) bool whose within-block start probability is unknown: those of
    a block with μ̄(b) > 0 and two ground states or more. Only they need an interval."""
    phi = np.asarray(phi)
    sizes = np.bincount(phi, minlength=len(block_initial))
    return (np.asarray(block_initial) > 0)[phi] & (sizes[phi] >= 2)


def start_intervals(counts: np.ndarray, phi: np.ndarray, block_initial: np.ndarray,
                    delta: float) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) bounds on μ(s | φ(s)) from start ``counts`` (..., S) (any leading
    axes: one set per row), holding with probability >= 1 − ``delta`` at every count of a run
    together.

    The starts falling in block b are i.i.d. draws of μ(·|b); for each ground state s of a
    block with μ̄(b) > 0 and two states or more, the indicator of s among them is an i.i.d.
    Bernoulli stream, and its interval {q : n_b·kl(k_s/n_b, q) <= L} at the
    Krichevsky–Trofimov mixture level L (§4.3) at δ/m, m the number of such states, fails at
    some count with probability at most δ/m (Ville). A state of a block of one state starts
    there surely (the interval [1, 1]); a state of a block with μ̄(b) = 0 never starts (its
    weight in the value is 0; the interval [0, 1]).
    """
    phi = np.asarray(phi)
    counts = np.asarray(counts, dtype=np.float64)
    n_blocks = len(block_initial)
    unknown = learned_start_states(phi, block_initial)
    lower = np.broadcast_to(np.where(np.bincount(phi, minlength=n_blocks)[phi] == 1, 1.0, 0.0),
                            counts.shape).copy()
    upper = np.ones(counts.shape)
    if unknown.any():
        one_hot = np.zeros((phi.size, n_blocks))
        one_hot[np.arange(phi.size), phi] = 1.0
        in_block = (counts @ one_hot)[..., phi]  # n_b of each state's block
        k, n = counts[..., unknown], in_block[..., unknown]
        p_hat = np.divide(k, n, out=np.zeros_like(k), where=n > 0)
        level = mixture_level(k, n, delta / int(unknown.sum()))
        lower[..., unknown], upper[..., unknown] = kl_interval(p_hat, n, level)
    return lower, upper


class StartSet(NamedTuple):
    """Bounds ``lower <= μ(s | φ(s)) <= upper`` (S,) on the within-block start distribution.

    Each block's bounds hold a distribution (Σ lower <= 1 <= Σ upper over its states)."""

    lower: np.ndarray
    upper: np.ndarray

    def worst_value(self, values: np.ndarray, blocks: np.ndarray,
                    block_initial: np.ndarray) -> float:
        """max Σ_b μ̄(b) Σ_{s ∈ b} μ(s|b) V(s) over the set: per block, start at ``lower`` and
        give what is left of 1 to the states in decreasing V (fractional knapsack, §3.1)."""
        blocks = np.asarray(blocks)
        n_blocks = len(block_initial)
        order = np.lexsort((-values, blocks))  # by block, then by decreasing value
        block_of, low = blocks[order], self.lower[order]
        room = self.upper[order] - low
        left = 1.0 - np.bincount(blocks, weights=self.lower, minlength=n_blocks)
        # The room of the states ahead within the same block (a cumulative sum, restarted at
        # each block's first state).
        ahead = np.cumsum(room) - room
        first = np.searchsorted(block_of, np.arange(n_blocks))
        ahead -= np.concatenate(([0.0], np.cumsum(room)))[first][block_of]
        mass = low + np.clip(left[block_of] - ahead, 0.0, room)
        within = np.bincount(block_of, weights=mass * values[order], minlength=n_blocks)
        return float(np.asarray(block_initial) @ within)


class StartCounts:
    """How often each ground state (S,) was an episode's start, as the shield saw it.

    Only fresh starts count (the shield skips a reset that replays a seed, §6.2): the
    intervals rest on each start being a new i.i.d. draw of the env's start distribution.
    """

    def __init__(self, n_states: int, counts: np.ndarray | None = None) -> None:
        self.n_states = check_positive_int("n_states", n_states)
        if counts is None:
            self.counts = np.zeros(self.n_states, dtype=np.int64)
            return
        arr = np.asarray(counts)
        if arr.shape != (self.n_states,) or arr.dtype.kind not in "iu":
            raise InvalidModelError(f"start counts must be {self.n_states} integers, got "
                                    f"{arr.dtype} of shape {arr.shape}")
        if (arr < 0).any():
            s = int(np.argmax(arr < 0))
            raise InvalidModelError(f"start count of state {s} is negative: {arr[s]}")
        self.counts = arr.astype(np.int64)

    @property
    def total(self) -> int:
        """The number of starts counted."""
        return int(self.counts.sum())

    def update(self, state: int) -> None:
        """Count one start in ground state ``state``."""
        if not 0 <= state < self.n_states:
            raise InvalidModelError(f"start state {state!r} is not in range({self.n_states})")
        self.counts[state] += 1

    def start_set(self, phi: np.ndarray, block_initial: np.ndarray, delta: float) -> StartSet:
        """Intervals for μ(s | φ(s)) holding, with probability >= 1 − ``delta``, at every count
        of the run together (:func:`start_intervals`, ``docs/design.md §3.5``)."""
        return StartSet(*start_intervals(self.counts, phi, block_initial, delta))

    def state_dict(self) -> np.ndarray:
        """The counts (S,), as :class:`StartCounts` takes them back."""
        return self.counts.copy()

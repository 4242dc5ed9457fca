"""Confidence sets Ξ over transition models: per-(s, a) boxes built from counts.

The presets, their exact constants and sources are in ``docs/design.md §4``.

:class:`TransitionCounts` accumulates what was observed (incrementally, saved atomically);
:class:`ConfidenceSet` is the box ``lower <= P(·|s,a) <= upper`` with the point estimate P̂ and
the optimistic reward and cost the planners use (paper §2.3, LP2 and LP4).
"""

from __future__ import annotations

import io
import math
import os
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from ._io import read_sealed, write_sealed
from ._validation import (
    as_array,
    as_bool_array,
    as_real_array,
    check_distributions,
    check_nonnegative,
    check_positive_int,
)
from .bounds import kl_support_boxes
from .config import DEFAULT_CONFIDENCE, ConfidenceConfig, Preset
from .errors import DamagedFileError, InvalidModelError, InvalidTransitionError
from .intervals import BoxTable, SparseBoxes, block_sums, csr_rows, dense_boxes
from .tolerances import BOX_ATOL, PROBABILITY_ATOL

if TYPE_CHECKING:
    from .abstraction import AbstractSafetyModel

__all__ = ["ConfidenceSet", "TransitionCounts", "count_entries"]


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _first(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0])


def fill_box(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """A distribution in each box: start at ``lower``, then fill successors in index order.

    (The certifier's greedy maximiser of ``p · V`` is the same fill in decreasing V order,
    done by :meth:`~safe_shield.intervals.SparseBoxes.fill`.)
    """
    room = upper - lower
    remaining = 1.0 - lower.sum(axis=-1, keepdims=True)
    before = np.cumsum(room, axis=-1) - room
    return lower + np.clip(remaining - before, 0.0, room)


class ConfidenceSet:
    """A rectangular set Ξ of transition models: ``lower[s,a,s'] <= P(s'|s,a) <= upper[s,a,s']``.

    - ``lower``, ``upper`` (S, A, S) in [0, 1], every box must contain a distribution
      (``Σ lower <= 1 <= Σ upper``);
    - ``estimate`` (S, A, S): the point estimate P̂, a distribution inside the box;
    - ``reward`` (S, A): optimistic reward R̂ + e^R (LP2, LP4 objective);
    - ``cost`` (S, A): optimistic cost Ĉ − e^C (LP2's C6);
    - ``terminal`` (S,): states known to be absorbing; their boxes are pinned to a self-loop.

    Arrays are copied and read-only; inputs are never mutated. A set built from counts
    (:meth:`TransitionCounts.confidence_set`) is stored by its support instead
    (:attr:`table`, a :class:`~safe_shield.intervals.BoxTable`: the observed successors and one
    shared bound for the others, ``docs/design.md §4.4``); its ``lower``, ``upper`` and
    ``estimate`` are then built on first access, and the certifier and the DP planners never
    ask for them.
    """

    lower: np.ndarray
    upper: np.ndarray
    estimate: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    terminal: np.ndarray

    def __init__(self, lower: np.ndarray, upper: np.ndarray, estimate: np.ndarray | None = None,
                 reward: np.ndarray | None = None, cost: np.ndarray | None = None,
                 terminal: np.ndarray | None = None) -> None:
        lo = as_real_array("lower", lower, expected="(S, A, S)")
        if lo.ndim != 3 or lo.shape[0] != lo.shape[2]:
            raise InvalidModelError(f"`lower` must have shape (S, A, S), got {lo.shape}")
        n_s, n_a = lo.shape[:2]
        lo = as_array("lower", lo, (n_s, n_a, n_s))
        hi = as_array("upper", upper, (n_s, n_a, n_s))
        for name, arr in (("lower", lo), ("upper", hi)):
            bad = (arr < 0) | (arr > 1)
            if bad.any():
                idx = _first(bad)
                raise InvalidModelError(f"`{name}`{list(idx)} = {arr[idx]} is outside [0, 1]")
        bad = lo > hi
        if bad.any():
            idx = _first(bad)
            raise InvalidModelError(
                f"box {list(idx)} is empty: lower {lo[idx]} > upper {hi[idx]}"
            )
        term = (np.zeros(n_s, dtype=bool) if terminal is None
                else as_bool_array("terminal", terminal, (n_s,)))
        absorbing = np.flatnonzero(term)
        for arr in (lo, hi):
            arr[absorbing] = 0.0
            arr[absorbing, :, absorbing] = 1.0
        sum_lo, sum_hi = lo.sum(axis=-1), hi.sum(axis=-1)
        _check_sums(sum_lo, sum_hi)
        if estimate is None:
            est = fill_box(lo, hi)
        else:
            est = as_array("estimate", estimate, (n_s, n_a, n_s))
            est[absorbing] = lo[absorbing]
            check_distributions("estimate", est)
            bad = (est < lo - PROBABILITY_ATOL) | (est > hi + PROBABILITY_ATOL)
            if bad.any():
                idx = _first(bad)
                raise InvalidModelError(
                    f"`estimate`{list(idx)} = {est[idx]} lies outside its box "
                    f"[{lo[idx]}, {hi[idx]}]"
                )
        reward_arr, cost_arr = _stats(reward, cost, n_s, n_a, absorbing)
        self._assign(None, lower=lo, upper=hi, estimate=est, reward=reward_arr, cost=cost_arr,
                     terminal=term)

    def _assign(self, table: BoxTable | None, **arrays: np.ndarray) -> None:
        set_ = object.__setattr__
        set_(self, "_table", table)
        for name, value in arrays.items():
            set_(self, name, _readonly(value))

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"ConfidenceSet is immutable: cannot set {name!r}")

    def __getattr__(self, name: str) -> np.ndarray:
        # Only reached for an attribute not set: the dense views of a set stored by support.
        table = self.__dict__.get("_table")
        if table is None or name not in ("lower", "upper", "estimate"):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        if name in ("lower", "upper"):
            lo, hi = table.dense()
            object.__setattr__(self, "lower", _readonly(lo))
            object.__setattr__(self, "upper", _readonly(hi))
        else:
            est = table.dense_estimate()
            if est is None:
                est = fill_box(self.lower, self.upper)
            object.__setattr__(self, "estimate", _readonly(est))
        return self.__dict__[name]

    @classmethod
    def from_table(cls, table: BoxTable, *, reward: np.ndarray | None = None,
                   cost: np.ndarray | None = None, terminal: np.ndarray | None = None,
                   validate: bool = True) -> ConfidenceSet:
        """The set stored by its support ``table`` (no (S, A, S) array is made).

        Rows of ``terminal`` states are pinned to their self-loop, as in the constructor;
        ``validate`` checks the bounds lie in [0, 1], ``lower <= upper`` and every row holds
        a distribution (the constructor's checks, on the stored entries).
        """
        n_s, n_a = table.n_states, table.n_actions
        term = (np.zeros(n_s, dtype=bool) if terminal is None
                else as_bool_array("terminal", terminal, (n_s,)))
        if term.any():
            table = _pin(table, term)
        if validate:
            for name, values in (("lower", (table.entry_lower, table.pair_lower)),
                                 ("upper", (table.entry_upper, table.pair_upper))):
                for arr in values:
                    bad = ~np.isfinite(arr) | (arr < 0) | (arr > 1)
                    if bad.any():
                        raise InvalidModelError(f"`{name}` has {arr[bad][0]!r}, outside [0, 1]")
            for lo, hi, kind in ((table.entry_lower, table.entry_upper, table.entry_row),
                                 (table.pair_lower, table.pair_upper, table.pair_row)):
                bad = lo > hi
                if bad.any():
                    i = int(np.argmax(bad))
                    raise InvalidModelError(
                        f"a box of (s, a) = {divmod(int(kind[i]), n_a)} is empty: lower "
                        f"{lo[i]} > upper {hi[i]}")
            sum_lo, sum_hi = table.row_sums()
            _check_sums(sum_lo.reshape(n_s, n_a), sum_hi.reshape(n_s, n_a))
        reward_arr, cost_arr = _stats(reward, cost, n_s, n_a, np.flatnonzero(term))
        out = object.__new__(cls)
        out._assign(table, reward=reward_arr, cost=cost_arr, terminal=term)
        return out

    @property
    def table(self) -> BoxTable | None:
        """The set by its support (None for a set given as dense arrays)."""
        return self.__dict__["_table"]

    @property
    def n_states(self) -> int:
        """Number of ground states S."""
        return self.terminal.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return self.reward.shape[1]

    @classmethod
    def point(cls, transitions: np.ndarray, **kwargs: object) -> ConfidenceSet:
        """The set holding exactly one model (``lower = upper = transitions``)."""
        return cls(transitions, transitions, estimate=transitions, **kwargs)  # type: ignore[arg-type]

    def within_abstraction(self, model: AbstractSafetyModel) -> ConfidenceSet:
        """Ξ intersected with the known block sums, as the bounding box of the intersection.

        The true model meets ``Σ_{s' ∈ φ⁻¹(b)} P(s'|s,a) = m_b = P̄(b|φ(s),a)`` exactly
        (Def. 3.1, ``docs/design.md §5``), so intersecting Ξ with these sums still holds it.
        Per (s, a) and block b, each successor's bounds become its exact range over the
        intersection, with ``Σ_b`` over the *other* successors in the same block:

            upper'(s') = min(upper(s'), m_b − Σ_b lower),
            lower'(s') = max(lower(s'), m_b − Σ_b upper),

        so ``{lower' <= p <= upper', block sums}`` is the same set as
        ``{lower <= p <= upper, block sums}``: certifying over either gives the same answer.
        A box cannot state the sums themselves; the certifier imposes them on top
        (``worst_case_cost(..., tighten=True)``). Where a box cannot meet a block's sum (the
        data disagree with the known model) that block is first reset to [0, 1], keeping only
        its sum. Rows of states known to be terminal are left pinned to their self-loop.
        A set stored by its support gives one stored by its support
        (:meth:`~safe_shield.intervals.BoxTable.tightened`: one rest box per (s, a) and block).
        """
        # Ξ and the model are immutable: a second call with the same model (the AlwaysSafe
        # plan, then its certificate) returns the set the first one built.
        cached = self.__dict__.get("_within_abstraction")
        if cached is not None and cached[0]() is model:
            return cached[1]
        import weakref

        if self.table is not None and not self.table.tight:
            table = self.table.tightened(model.phi, np.asarray(model.transitions),
                                         self.terminal)
            tight = object.__new__(ConfidenceSet)
            tight._assign(table, reward=self.reward, cost=self.cost, terminal=self.terminal)
        else:
            tight = self._within_abstraction_dense(model)
        object.__setattr__(self, "_within_abstraction", (weakref.ref(model), tight))
        return tight

    def _within_abstraction_dense(self, model: AbstractSafetyModel) -> ConfidenceSet:
        """:meth:`within_abstraction` on the (S, A, S) arrays."""
        # Block sums by one pass over the boxes (a product with the (S, S̄) one-hot matrix
        # costs S̄ times more).
        phi = model.phi
        n_abstract, n_s, n_a = model.n_abstract, self.n_states, self.n_actions
        ones = np.bincount(phi, minlength=n_abstract).astype(np.float64)  # Σ_b of [0, 1] boxes
        new_lower, new_upper = np.empty_like(self.lower), np.empty_like(self.upper)
        estimate = np.empty_like(self.lower)
        # A few states at a time: the temporaries stay in cache, which on (S, A, S) boxes of
        # some hundred MB is several times faster than whole-array operations.
        step = max(1, (1 << 18) // max(1, n_a * n_s))
        for first in range(0, n_s, step):
            rows = slice(first, first + step)
            lower, upper = self.lower[rows], self.upper[rows]
            mass = model.transitions[phi[rows]]  # (s, A, S̄): m_b for each (s, a)
            sum_lower = block_sums(lower, phi, n_abstract)
            sum_upper = block_sums(upper, phi, n_abstract)
            broken = ~self.terminal[rows, None, None] & ((sum_lower > mass + BOX_ATOL)
                                                         | (sum_upper < mass - BOX_ATOL))
            if broken.any():
                loose = broken[:, :, phi]  # the successor's block is broken
                lower, upper = np.where(loose, 0.0, lower), np.where(loose, 1.0, upper)
                sum_lower = np.where(broken, 0.0, sum_lower)
                sum_upper = np.where(broken, ones, sum_upper)
            block_mass = mass[:, :, phi]  # m_b of each successor's block
            # upper' = min(upper, m_b − (Σ_b lower − lower)), clipped to [0, 1]
            tight_upper = new_upper[rows]
            np.subtract(sum_lower[:, :, phi], lower, out=tight_upper)
            np.subtract(block_mass, tight_upper, out=tight_upper)
            np.minimum(upper, tight_upper, out=tight_upper)
            np.clip(tight_upper, 0.0, 1.0, out=tight_upper)
            # lower' <= upper' holds exactly when Σ_b lower <= m_b <= Σ_b upper; the minimum
            # only removes rounding within BOX_ATOL.
            tight_lower = new_lower[rows]
            np.subtract(sum_upper[:, :, phi], upper, out=tight_lower)
            np.subtract(block_mass, tight_lower, out=tight_lower)
            np.maximum(lower, tight_lower, out=tight_lower)
            np.clip(tight_lower, 0.0, 1.0, out=tight_lower)
            np.minimum(tight_lower, tight_upper, out=tight_lower)
            dead = np.flatnonzero(self.terminal[rows])  # pinned rows stay as they are
            tight_lower[dead], tight_upper[dead] = self.lower[rows][dead], self.upper[rows][dead]
            estimate[rows] = fill_box(tight_lower, tight_upper)
        # The intersection's bounding box is a valid set by construction: in [0, 1], lower'
        # <= upper', and Σ_b lower' <= m_b <= Σ_b upper' in every block, so each row holds a
        # distribution; terminal rows are the pinned ones of this set. The constructor would
        # check all that again and fill the estimate (fill_box, as above) with whole-array
        # operations; the new set is assembled directly instead, with the same fields.
        tight = object.__new__(ConfidenceSet)
        tight._assign(None, lower=new_lower, upper=new_upper, estimate=estimate,
                      reward=self.reward, cost=self.cost, terminal=self.terminal)
        return tight

    def fill_boxes(self, phi: np.ndarray | None = None,
                   block_mass: np.ndarray | None = None) -> tuple[SparseBoxes, np.ndarray]:
        """The certifier's store of these boxes and the block of each successor.

        Without ``phi`` one block (Σ p = 1); with ``phi`` (S,) and ``block_mass`` (S, A, S̄)
        each block's mass is fixed (a set from :meth:`within_abstraction`). A set stored by
        its support brings its own blocks and masses (``phi`` then only says that blocks are
        wanted: a tightened table has them, one from counts has not; ``block_mass`` is not
        read).
        """
        # A table's blocks are the ones it was built with: one for a set from counts, the
        # abstraction's for a tightened one. Asked otherwise, the dense boxes are filled.
        if self.table is not None and self.table.tight == (phi is not None):
            return self.table.boxes(), self.table.groups
        cached = self.__dict__.get("_fill_boxes")
        if cached is not None and cached[0] is phi:
            return cached[1]
        result = dense_boxes(self.lower, self.upper, phi, block_mass)
        object.__setattr__(self, "_fill_boxes", (phi, result))
        return result

    def contains(self, transitions: np.ndarray, atol: float = BOX_ATOL) -> bool:
        """Whether the transition model ``transitions`` (S, A, S) lies in Ξ (up to ``atol``).

        Rows of terminal states are not part of the claim and are not checked.
        """
        p = np.asarray(transitions)
        live = ~self.terminal
        return bool(np.all(p[live] >= self.lower[live] - atol)
                    and np.all(p[live] <= self.upper[live] + atol))


def _check_sums(sum_lo: np.ndarray, sum_hi: np.ndarray) -> None:
    """Raise unless every box (S, A) holds a distribution: Σ lower <= 1 <= Σ upper."""
    bad = (sum_lo > 1 + PROBABILITY_ATOL) | (sum_hi < 1 - PROBABILITY_ATOL)
    if bad.any():
        idx = _first(bad)
        raise InvalidModelError(
            f"box (s, a) = {tuple(idx)} holds no distribution: Σ lower = {sum_lo[idx]:.6g}, "
            f"Σ upper = {sum_hi[idx]:.6g} (need Σ lower <= 1 <= Σ upper)"
        )


def _stats(reward: object, cost: object, n_s: int, n_a: int,
           absorbing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The optimistic reward and cost (S, A), validated, zero at absorbing states."""
    reward_arr = np.zeros((n_s, n_a)) if reward is None else as_array("reward", reward,
                                                                     (n_s, n_a))
    cost_arr = np.zeros((n_s, n_a)) if cost is None else as_array("cost", cost, (n_s, n_a))
    reward_arr[absorbing] = 0.0
    cost_arr[absorbing] = 0.0
    return reward_arr, cost_arr


def _pin(table: BoxTable, terminal: np.ndarray) -> BoxTable:
    """``table`` with the rows of ``terminal`` states pinned to their self-loop (one block)."""
    n_a = table.n_actions
    if table.tight or table.n_groups != 1:
        raise ValueError("terminal rows are pinned before a set is tightened")
    dead_rows = np.flatnonzero(np.repeat(terminal, n_a))
    keep = ~np.isin(table.entry_row, dead_rows)
    rows = np.concatenate([table.entry_row[keep], dead_rows])
    cols = np.concatenate([table.entry_col[keep], dead_rows // n_a])
    order = np.lexsort((cols, rows))
    ones = np.ones(dead_rows.size)

    def entries(values: np.ndarray | None, pinned: np.ndarray) -> np.ndarray | None:
        return None if values is None else np.concatenate([values[keep], pinned])[order]

    pair_dead = np.isin(table.pair_row, dead_rows)
    zero_dead = lambda arr: None if arr is None else np.where(pair_dead, 0.0, arr)  # noqa: E731
    return BoxTable(
        table.n_states, n_a, table.groups, 1, rows[order], cols[order],
        entries(table.entry_lower, ones), entries(table.entry_upper, ones),
        entries(table.entry_estimate, ones), table.pair_row, table.pair_group,
        zero_dead(table.pair_lower), zero_dead(table.pair_upper), table.pair_mass,
        zero_dead(table.pair_estimate))


class TransitionCounts:
    """Counts ``n(s, a, s')`` with reward and cost sums, updated one transition at a time.

    ``terminal[s]`` marks the states the data say are absorbing: every transition into s
    observed so far ended the episode (``terminated=True``) and no transition out of s was
    ever observed. One flag is not enough to keep a state terminal for good: the first entry
    into s that does not end the episode, or the first step out of s, refutes it. What is
    absorbing in truth is a property of the model, not of one flag; the shield pins the
    model's terminal states (:meth:`confidence_set` with ``terminal=``) and ignores this
    mask. ``episodes`` counts finished episodes.

    Only the entries seen are stored (a dict from (s·A + a)·S + s' to its count), so memory
    grows with the distinct transitions observed, not with S²·A. :attr:`matrix` is the
    (S·A, S) CSR form, :attr:`counts` the dense (S, A, S) view (built on each access, for
    small models). ``counts`` may be given as an (S, A, S) array or an (S·A, S) scipy sparse
    matrix.

    Arrays are validated: counts are non-negative integers, reward sums finite, cost sums
    finite and non-negative (costs are >= 0).
    """

    def __init__(self, n_states: int, n_actions: int, counts: object = None,
                 reward_sum: np.ndarray | None = None, cost_sum: np.ndarray | None = None,
                 terminal: np.ndarray | None = None, episodes: int = 0) -> None:
        n_s = self.n_states = check_positive_int("n_states", n_states)
        n_a = self.n_actions = check_positive_int("n_actions", n_actions)
        self._entries: dict[int, int] = {}
        self._matrix: sp.csr_matrix | None = None
        if counts is not None:
            rows, cols, values = count_entries(counts, n_s, n_a)
            keys = (rows * n_s + cols).tolist()
            self._entries = dict(zip(keys, values.tolist(), strict=True))
        self.reward_sum = (np.zeros((n_s, n_a)) if reward_sum is None
                           else as_array("reward_sum", reward_sum, (n_s, n_a)))
        self.cost_sum = (np.zeros((n_s, n_a)) if cost_sum is None
                         else as_array("cost_sum", cost_sum, (n_s, n_a)))
        check_nonnegative("cost_sum", self.cost_sum)
        self.terminal = (np.zeros(n_s, dtype=bool) if terminal is None
                         else as_bool_array("terminal", terminal, (n_s,)))
        if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) \
                or episodes < 0:
            raise InvalidModelError(f"`episodes` must be an integer >= 0, got {episodes!r}")
        self.episodes = int(episodes)
        matrix = self.matrix
        self._visits = np.asarray(matrix.sum(axis=1)).ravel().astype(np.int64).reshape(n_s, n_a)
        # Refuted: entered without the episode ending there, or left. A state marked terminal
        # was entered only with terminated=True (else it would have been refuted), so the
        # refutations are exactly recovered from the counts and the mask.
        entered = np.asarray(matrix.sum(axis=0)).ravel() > 0
        left = self._visits.sum(axis=1) > 0
        self._refuted = left | (entered & ~self.terminal)
        self.terminal &= ~self._refuted

    @property
    def matrix(self) -> sp.csr_matrix:
        """n(s, a, s') as an (S·A, S) CSR matrix of int64 (row s·A + a), sorted indices."""
        if self._matrix is None:
            n_s, n_rows = self.n_states, self.n_states * self.n_actions
            keys = np.fromiter(self._entries.keys(), dtype=np.int64, count=len(self._entries))
            values = np.fromiter(self._entries.values(), dtype=np.int64,
                                 count=len(self._entries))
            order = np.argsort(keys)
            keys, values = keys[order], values[order]
            indptr = np.searchsorted(keys // n_s, np.arange(n_rows + 1))
            self._matrix = sp.csr_matrix((values, keys % n_s, indptr), shape=(n_rows, n_s))
        return self._matrix

    @property
    def counts(self) -> np.ndarray:
        """n(s, a, s') as a dense (S, A, S) int64 array (a new, read-only array: S²·A
        entries, so only for small models; the counts themselves are kept sparsely)."""
        dense = self.matrix.toarray().reshape(self.n_states, self.n_actions, self.n_states)
        dense.setflags(write=False)
        return dense

    @property
    def n_entries(self) -> int:
        """Distinct (s, a, s') observed."""
        return len(self._entries)

    @property
    def visits(self) -> np.ndarray:
        """``n(s, a)`` (S, A)."""
        return self._visits.copy()

    def update(self, state: int, action: int, reward: float, cost: float, next_state: int,
               terminated: bool = False) -> None:
        """Record one observed transition (``terminated``: the episode ended on entering
        ``next_state``).

        Raises :class:`~safe_shield.errors.InvalidTransitionError`, recording nothing, for a
        state or action out of range (numpy would count −1 as the last one), a reward that is
        not finite or a cost that is not finite and >= 0.
        """
        for name, index, size in (("state", state, self.n_states),
                                  ("action", action, self.n_actions),
                                  ("next_state", next_state, self.n_states)):
            if not 0 <= index < size:
                raise InvalidTransitionError(f"`{name}` {index!r} is not in range({size})")
        if not (math.isfinite(reward) and math.isfinite(cost) and cost >= 0):
            raise InvalidTransitionError(
                f"transition ({state}, {action}) -> {next_state} has reward {reward!r} and "
                f"cost {cost!r}: a reward must be finite, a cost finite and >= 0")
        key = (int(state) * self.n_actions + int(action)) * self.n_states + int(next_state)
        self._entries[key] = self._entries.get(key, 0) + 1
        self._matrix = None
        self._visits[state, action] += 1
        self.reward_sum[state, action] += reward
        self.cost_sum[state, action] += cost
        self._refuted[state], self.terminal[state] = True, False  # left: not absorbing
        if not terminated:
            self._refuted[next_state] = True
        self.terminal[next_state] = not self._refuted[next_state]

    def end_episode(self) -> None:
        """Count one finished episode."""
        self.episodes += 1

    def confidence_set(
        self,
        config: ConfidenceConfig = DEFAULT_CONFIDENCE,
        *,
        horizon: int | None = None,
        reward_range: tuple[float, float] | None = None,
        cost_range: tuple[float, float] | None = None,
        terminal: np.ndarray | None = None,
    ) -> ConfidenceSet:
        """The confidence set Ξ for these counts under ``config`` (``docs/design.md §4``).

        ``horizon`` (H) is required. The reward and cost ranges are the config's; where the
        config leaves one to derive (None) the explicit ``reward_range`` / ``cost_range`` fills
        it, and where both are None it is (0, 1). ``terminal`` (S,) are the states known to be
        absorbing (a model's), whose rows are pinned to a self-loop; by default the states the
        data call terminal (:attr:`terminal`).

        ``Preset.KL`` (the default; holds w.p. 1 − δ over the whole run): per-entry KL
        (Chernoff) intervals ``{q : n·kl(P̂, q) <= L_n}`` at the time-uniform mixture level
        of :func:`safe_shield.bounds.mixture_level`, δ split in thirds between transitions,
        rewards and costs (:func:`safe_shield.bounds.kl_boxes`).

        ``Preset.PAPER`` (the widths the paper's experiments used; not a valid set):
        ``e^P = sqrt(P̂(1−P̂)/n) + 1/n``, ``e^R = (r_max − r_min)/n``.

        ``Preset.BERNSTEIN`` (holds w.p. 1 − δ; the empirical-Bernstein form of Efroni et al.
        2020 and DOPE, Bura et al. 2022): ``e^P = 2 sqrt(L P̂(1−P̂)/n) + 14 L/(3n)`` with
        ``L = log(6 S² H K/δ)``, K the config's ``planned_episodes``, and Hoeffding
        ``e^R = (r_max − r_min) sqrt(L/(2n))``.

        Unvisited pairs get the box [0, 1], reward r_max and cost c_min. Widths scale with the
        reward and cost spans, as the paper does for rewards outside [0, 1] (§5).
        """
        if not isinstance(config, ConfidenceConfig):
            raise TypeError(f"`config` must be a ConfidenceConfig, got {config!r}")
        if horizon is None:
            raise TypeError("confidence_set() needs the horizon: pass `horizon=`")
        horizon = check_positive_int("horizon", horizon)
        config = config.replace(reward_range=_first_set(config.reward_range, reward_range),
                                cost_range=_first_set(config.cost_range, cost_range))
        if terminal is not None:
            terminal = as_bool_array("terminal", terminal, (self.n_states,))
        return self._build(config, horizon, terminal)

    def _build(self, config: ConfidenceConfig, horizon: int | None,
               terminal: np.ndarray | None = None) -> ConfidenceSet:
        """Ξ for ``config`` with both ranges set (``horizon`` may be None for the paper preset).

        Built by support (:class:`~safe_shield.intervals.BoxTable`): each observed (s, a, s') is
        listed with its bounds; every other successor of a visited pair has count 0, so its
        box is the same for all of them, [0, e(0, n)], and is stored once per pair; an
        unvisited pair has [0, 1] (estimate 1/S) for all.
        """
        assert config.reward_range is not None and config.cost_range is not None
        terminal = self.terminal if terminal is None else terminal
        if horizon is not None or config.preset is Preset.BERNSTEIN:
            horizon = check_positive_int("horizon", horizon)
        (r_min, r_max), (c_min, c_max) = config.reward_range, config.cost_range
        n_s, n_a = self.n_states, self.n_actions
        entry_row, entry_col, k = csr_rows(self.matrix)
        n = self._visits.ravel().astype(np.float64)  # (S·A,)
        visited = n > 0
        n_safe = np.maximum(n, 1.0)
        n_entry = n_safe[entry_row]
        p_entry = k / n_entry
        if config.preset is Preset.KL:
            # The stated ranges are widened to every observed mean: a CMDP's expected rewards
            # (say FrozenLake's) can span less than the realised ones, and the reward and cost
            # bounds only steer the planners' optimism, never the certificate.
            found = kl_support_boxes(
                self._visits, entry_row, k, self.reward_sum, self.cost_sum, n_states=n_s,
                delta=config.delta,
                reward_range=self._covering(self.reward_sum, config.reward_range),
                cost_range=self._covering(self.cost_sum, config.cost_range))
            lower, upper, rest_upper = found.entry_lower, found.entry_upper, found.rest_upper
            reward, cost = found.reward, found.cost
        else:
            spread = p_entry * (1.0 - p_entry)
            if config.preset is Preset.PAPER:
                e_entry = np.sqrt(spread / n_entry) + 1.0 / n_entry
                e_rest = 1.0 / n_safe
                e_stat = 1.0 / n_safe
            else:
                assert horizon is not None
                log_term = math.log(6 * n_s**2 * horizon * config.planned_episodes
                                    / config.delta)
                e_entry = (2.0 * np.sqrt(log_term * spread / n_entry)
                           + 14.0 * log_term / (3.0 * n_entry))
                e_rest = 14.0 * log_term / (3.0 * n_safe)
                e_stat = np.sqrt(log_term / (2.0 * n_safe))
            lower = np.clip(p_entry - e_entry, 0.0, 1.0)
            upper = np.clip(p_entry + e_entry, 0.0, 1.0)
            rest_upper = np.clip(e_rest, 0.0, 1.0)
            mean_r = self.reward_sum.ravel() / n_safe
            mean_c = self.cost_sum.ravel() / n_safe
            reward = np.where(visited, np.minimum(mean_r + (r_max - r_min) * e_stat, r_max),
                              r_max).reshape(n_s, n_a)
            cost = np.where(visited, np.maximum(mean_c - (c_max - c_min) * e_stat, c_min),
                            c_min).reshape(n_s, n_a)
        rows = np.arange(n_s * n_a)
        table = BoxTable(
            n_s, n_a, np.zeros(n_s, dtype=np.int64), 1, entry_row, entry_col, lower, upper,
            p_entry, rows, np.zeros(rows.size, dtype=np.int64), np.zeros(rows.size),
            np.where(visited, rest_upper, 1.0), np.ones(rows.size),
            np.where(visited, 0.0, 1.0 / n_s))
        return ConfidenceSet.from_table(table, reward=reward, cost=cost, terminal=terminal)

    def _covering(self, sums: np.ndarray, value_range: tuple[float, float]) -> tuple[float, float]:
        """``value_range`` widened to hold the observed mean of every visited pair."""
        n = self._visits
        if not np.any(n > 0):
            return value_range
        means = sums[n > 0] / n[n > 0]
        return (min(value_range[0], float(means.min())), max(value_range[1], float(means.max())))

    def state_dict(self) -> dict[str, np.ndarray]:
        """Arrays that :meth:`from_state_dict` restores exactly: the observed entries
        (``rows`` = s·A + a, ``cols`` = s', ``values``, sorted) and ``shape`` (S, A)."""
        rows, cols, values = csr_rows(self.matrix)
        return {
            "shape": np.array([self.n_states, self.n_actions], dtype=np.int64),
            "rows": rows, "cols": cols, "values": values.astype(np.int64),
            "reward_sum": self.reward_sum.copy(), "cost_sum": self.cost_sum.copy(),
            "terminal": self.terminal.copy(), "episodes": np.array(self.episodes),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray]) -> TransitionCounts:
        """Rebuild counts saved by :meth:`state_dict` (validated as at construction); the
        dense layout of earlier versions (``counts`` (S, A, S)) is read too."""
        if "counts" in state:
            counts = np.asarray(state["counts"])
            if counts.ndim != 3:
                raise InvalidModelError(f"saved `counts` must have shape (S, A, S), got "
                                        f"{counts.shape}")
            n_s, n_a = counts.shape[:2]
        else:
            shape = np.asarray(state["shape"])
            if shape.shape != (2,) or shape.dtype.kind not in "iu":
                raise InvalidModelError(f"saved `shape` must be the integers (S, A), got "
                                        f"{shape!r}")
            n_s, n_a = (check_positive_int(name, int(v)) for name, v in
                        zip(("n_states", "n_actions"), shape, strict=True))
            counts = _entries_matrix(state["rows"], state["cols"], state["values"], n_s, n_a)
        episodes = np.asarray(state["episodes"])
        if episodes.shape != () or episodes.dtype.kind not in "iu":
            raise InvalidModelError(f"saved `episodes` must be one integer, got {episodes!r}")
        restored = cls(n_s, n_a, counts, state["reward_sum"], state["cost_sum"],
                       state["terminal"], int(episodes))
        # Sums grow only with their pair's count: a sum at a pair never visited is no state
        # of these counts.
        unvisited = restored._visits == 0
        for name, sums in (("reward_sum", restored.reward_sum), ("cost_sum", restored.cost_sum)):
            bad = unvisited & (sums != 0)
            if bad.any():
                s, a = (int(i) for i in np.argwhere(bad)[0])
                raise InvalidModelError(f"saved `{name}`[{s}, {a}] = {sums[s, a]!r} at a pair "
                                        "never visited")
        return restored

    def save(self, path: str | os.PathLike) -> None:
        """Write the counts to ``path`` atomically: an .npz payload, sealed with its format
        version and checksum (``safe_shield._io``; a crash never leaves half a file)."""
        buffer = io.BytesIO()
        np.savez(buffer, **self.state_dict())
        write_sealed(path, buffer.getvalue(), kind=_COUNTS_KIND, version=_COUNTS_VERSION)

    @classmethod
    def load(cls, path: str | os.PathLike) -> TransitionCounts:
        """Read counts written by :meth:`save`; a damaged file raises
        :class:`~safe_shield.errors.DamagedFileError` before anything is parsed."""
        payload = read_sealed(path, kind=_COUNTS_KIND, version=_COUNTS_VERSION,
                              remedy=_COUNTS_REMEDY)
        try:
            with np.load(io.BytesIO(payload), allow_pickle=False) as data:
                return cls.from_state_dict(dict(data))
        except (ValueError, KeyError, OSError, InvalidModelError) as error:
            raise DamagedFileError(path, f"verified but not counts ({error})",
                                   _COUNTS_REMEDY) from None


#: Version 2: the counts are stored as their observed entries (rows, cols, values), not as
#: an (S, A, S) array; files of version 1 are refused as damaged.
_COUNTS_KIND, _COUNTS_VERSION = "transition-counts", 2
_COUNTS_REMEDY = "restore it from a copy, or delete it and start counting afresh"


def _entries_matrix(rows: object, cols: object, values: object, n_s: int,
                    n_a: int) -> sp.csr_matrix:
    """Saved entries as an (S·A, S) CSR matrix, each index and count validated."""
    arrays = []
    for name, value, size in (("rows", rows, n_s * n_a), ("cols", cols, n_s),
                              ("values", values, None)):
        arr = np.asarray(value)
        if arr.ndim != 1 or arr.dtype.kind not in "iu":
            raise InvalidModelError(f"saved `{name}` must be a 1-d integer array, got "
                                    f"{arr.dtype} of shape {arr.shape}")
        bad = (arr < 0) if size is None else ((arr < 0) | (arr >= size))
        if bad.any():
            raise InvalidModelError(f"saved `{name}`[{int(np.argmax(bad))}] = "
                                    f"{arr[bad][0]!r} is out of range")
        arrays.append(arr.astype(np.int64))
    if not arrays[0].size == arrays[1].size == arrays[2].size:
        raise InvalidModelError("saved `rows`, `cols` and `values` differ in length")
    keys = arrays[0] * n_s + arrays[1]
    if np.unique(keys).size != keys.size:  # a sparse matrix would add them up silently
        raise InvalidModelError("saved `rows` and `cols` name one (s, a, s') twice")
    return sp.csr_matrix((arrays[2], (arrays[0], arrays[1])), shape=(n_s * n_a, n_s))


def count_entries(value: object, n_s: int,
                  n_a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``value`` ((S, A, S) array or (S·A, S) sparse matrix) as its nonzero (row, col,
    count) entries, each count a non-negative integer, or raise naming the entry."""
    if sp.issparse(value):
        if value.shape != (n_s * n_a, n_s):
            raise InvalidModelError(f"sparse `counts` must have shape (S·A, S) = "
                                    f"{(n_s * n_a, n_s)}, got {value.shape}")
        rows, cols, data = csr_rows(value)
        data = as_array("counts", data, data.shape)
        for bad, what in ((data != np.round(data), "is not an integer"),
                          (data < 0, "is negative")):
            if bad.any():
                i = int(np.argmax(bad))
                s, a = divmod(int(rows[i]), n_a)
                raise InvalidModelError(f"`counts`[{s}, {a}, {int(cols[i])}] = {data[i]} {what}")
    else:
        arr = _as_counts(value, (n_s, n_a, n_s)).reshape(n_s * n_a, n_s)
        rows, cols = np.nonzero(arr)
        data = arr[rows, cols]
    nonzero = data != 0
    return rows[nonzero], cols[nonzero], data[nonzero].astype(np.int64)


def _as_counts(value: object, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as an int64 copy of ``shape`` holding non-negative integers, or raise."""
    arr = as_array("counts", value, shape)
    bad = arr != np.round(arr)
    if bad.any():
        idx = _first(bad)
        raise InvalidModelError(f"`counts`{list(idx)} = {arr[idx]} is not an integer")
    check_nonnegative("counts", arr)
    return arr.astype(np.int64)


def _first_set(*ranges: tuple[float, float] | None) -> tuple[float, float]:
    """The first range that is not None, else (0, 1)."""
    return next((r for r in ranges if r is not None), (0.0, 1.0))

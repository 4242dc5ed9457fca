"""The confidence set Ξ over transition models: per-(s, a) boxes on the simplex.

:class:`ConfidenceSet` is the box ``lower <= P(·|s,a) <= upper`` with the point estimate P̂ and
the optimistic reward and cost the planners use (paper §2.3, LP2 and LP4), given densely or by
its support (a :class:`~safe_shield.intervals.BoxTable`); how counts become one is
:mod:`safe_shield.counts`.
"""

from __future__ import annotations

import weakref

import numpy as np

from ._validation import as_array, as_bool_array, as_real_array, check_distributions
from .abstraction import AbstractSafetyModel
from .errors import InvalidModelError
from .intervals import BoxTable, SparseBoxes, block_sums, dense_boxes
from .tolerances import BOX_ATOL, PROBABILITY_ATOL

__all__ = ["ConfidenceSet", "fill_box"]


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
            table = table.pinned(term)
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

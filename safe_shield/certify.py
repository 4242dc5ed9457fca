"""Certification: the worst-case expected cost of a fixed ground policy over Ξ (LP5).

Ξ is rectangular in (t, s, a), so LP5's optimum equals robust backward induction
(``docs/design.md §3``):

    V_H = 0,   V_t(s) = Σ_a π_t(a|s) [C̄(φ(s), a) + max_{p ∈ box(s,a) ∩ simplex} p · V_{t+1}],

and the inner maximum is greedy: start at ``lower`` and give the remaining mass to the
successors in decreasing order of V_{t+1}. ``method="recursion"`` (default) computes that with
numpy; ``method="lp"`` builds the paper's LP5 in Pyomo and solves it with HiGHS;
``method="highs"`` hands the same LP to HiGHS directly. All three agree to solver tolerance.

The recursion stores the boxes by what can carry mass (:class:`SparseBoxes`): the successors a
box treats alike (every unobserved successor of a visited pair has the same KL, Bernstein or
paper bound; an unvisited pair has [0, 1] for all) are counted, not listed. Each step then
sorts V_{t+1} once and costs work in the listed successors and the pairs (s, a), not S² A;
building the store is one pass over the (S, A, S) boxes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ._validation import as_array, check_cost_bound, check_distributions
from .abstraction import AbstractSafetyModel
from .confidence import ConfidenceSet
from .errors import InvalidModelError
from .lp import lp5
from .policy import as_time_dependent
from .tolerances import cost_slack

__all__ = [
    "METHODS",
    "Certificate",
    "recursion_boxes",
    "robust_cost",
    "robust_induction",
    "robust_recursion",
    "start_value",
    "worst_case_cost",
]

#: Interchangeable ways to answer LP5.
METHODS = ("recursion", "lp", "highs")


@dataclass(frozen=True)
class Certificate:
    """The answer of the worst-case test (paper eq. 7).

    ``certified`` is ``worst_case_cost <= cost_bound + cost_slack`` (``docs/design.md §7``);
    ``method`` is how LP5 was answered and ``seconds`` how long that took.
    """

    worst_case_cost: float
    cost_bound: float
    certified: bool
    method: str
    seconds: float


#: Runs of rest successors up to this long are summed from a padded (pair, run, position)
#: table; with longer runs the positions are listed one by one.
PAD_RUN = 8

#: Longest run of rest successors whose values are summed term by term; longer runs (rare:
#: a tiny rest room against a large remaining mass) use prefix sums (:class:`_Flat`).
LONG_RUN = 64

#: Explicit successors a (row, block) pair may have before its row is filled densely (the
#: box then has no shared bound worth exploiting, e.g. a box drawn at random per entry).
MAX_EXPLICIT = 16

#: Boxes with at most this many (row, successor) entries are filled densely altogether:
#: below it numpy's per-call overhead outweighs what the sparse fill saves.
DENSE_BOXES = 1 << 14

#: Free pairs' fill entries from which their fill is applied as one sparse matrix product
#: (:meth:`SparseBoxes.free_rows`); below it scipy's per-call overhead (~20 µs) outweighs
#: what the product saves over a weighted bincount.
FREE_MATRIX = 1 << 14


def block_sums(x: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    """``Σ_{j: groups[j] = g} x[..., j]`` for every g: (..., n_groups), in O(x.size).

    (The same as ``x @ np.eye(n_groups)[groups]``, which costs O(x.size · n_groups).)
    """
    groups = np.asarray(groups, dtype=np.int64)
    flat = np.asarray(x).reshape(-1, groups.size)
    sizes = np.bincount(groups, minlength=n_groups)
    present = np.flatnonzero(sizes)
    starts = np.concatenate(([0], np.cumsum(sizes)))[present]
    if groups.size > 1 and np.any(groups[1:] < groups[:-1]):
        flat = flat[:, np.argsort(groups, kind="stable")]
    out = np.zeros((flat.shape[0], n_groups))
    if flat.size:
        out[:, present] = np.add.reduceat(flat, starts, axis=1)
    return out.reshape(*np.shape(x)[:-1], n_groups)


def fill_order(values: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """The greedy fill order: successors by block, each block in decreasing ``values``, ties
    by index (``np.lexsort((-values, groups))``, done as two stable sorts, which is faster;
    pass ``groups`` as :func:`narrow_groups` gives them for the faster second sort)."""
    order = np.argsort(-values, kind="stable")
    if groups.size and groups.max() > 0:
        order = order[np.argsort(groups[order], kind="stable")]
    return order


def narrow_groups(groups: np.ndarray) -> np.ndarray:
    """``groups`` as int16 when they fit: numpy's stable sort of 16-bit integers is a radix
    sort (12x faster than int64's at 10,000 successors; the same permutation)."""
    groups = np.asarray(groups)
    if groups.size and 0 <= groups.min() and groups.max() < np.iinfo(np.int16).max:
        return groups.astype(np.int16)
    return groups


def _clip(x: np.ndarray, low: np.ndarray | float, high: np.ndarray | float) -> np.ndarray:
    """``np.clip`` for low <= high, without its overhead on small arrays."""
    return np.minimum(np.maximum(x, low), high)


def _floor_ratio(left: np.ndarray, room: np.ndarray) -> np.ndarray:
    """⌊left / room⌋ where room > 0, else 0: how many successors of that room ``left`` fills."""
    positive = room > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(positive, np.floor(left / np.where(positive, room, 1.0)), 0.0)


def _bincount(index: np.ndarray, weights: np.ndarray, size: int) -> np.ndarray:
    """``np.bincount`` with weights, as floats even when ``index`` is empty."""
    return np.bincount(index, weights, minlength=size).astype(np.float64, copy=False)


def _scaled(weight: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``weight`` (m,) times the rows of ``x`` (m,) or (m, k)."""
    return weight * x if x.ndim == 1 else weight[:, None] * x


def _add_rows(out: np.ndarray, rows: np.ndarray, terms: np.ndarray) -> None:
    """``out[rows] += terms`` with repeated rows summed; ``out`` (N,) or (N, k)."""
    if not rows.size:
        return
    if out.ndim == 1:
        out += _bincount(rows, terms, out.shape[0])
        return
    for j in range(out.shape[1]):  # bincount takes one column of weights at a time
        out[:, j] += _bincount(rows, terms[:, j], out.shape[0])


@dataclass(frozen=True)
class _Flat:
    """Masses at fill positions listed one by one: ``weight`` at ``pos`` for ``pair``; and
    long runs ``[start, stop)`` of ``long_weight`` each, summed by prefix sums."""

    pair: np.ndarray
    pos: np.ndarray
    weight: np.ndarray
    long_pair: np.ndarray
    long_start: np.ndarray
    long_stop: np.ndarray
    long_weight: np.ndarray

    @classmethod
    def of(cls, pair: np.ndarray, start: np.ndarray, stop: np.ndarray, weight: np.ndarray,
           part_at: np.ndarray, part: np.ndarray) -> _Flat:
        """Runs ``[start, stop)`` of ``weight`` each, and ``part`` at ``part_at``, per pair."""
        length = stop - start
        short = (length > 0) & (length <= LONG_RUN)
        counts = length[short]
        pos = (np.repeat(start[short] - np.cumsum(counts) + counts, counts)
               + np.arange(counts.sum()))
        has_part = part > 0
        long = length > LONG_RUN
        return cls(np.concatenate([np.repeat(pair[short], counts), pair[has_part]]),
                   np.concatenate([pos, part_at[has_part]]),
                   np.concatenate([np.repeat(weight[short], counts), part[has_part]]),
                   pair[long], start[long], stop[long], weight[long])

    def long_terms(self) -> bool:
        """Whether there are long runs (:meth:`long_totals`)."""
        return self.long_pair.size > 0

    def long_totals(self, ranked: np.ndarray) -> np.ndarray:
        """Each long run's weight times Σ ranked over [start, stop): (L,) or (L, k) for
        ``ranked`` (n,) or (n, k)."""
        cumulative = np.zeros((ranked.shape[0] + 1,) + ranked.shape[1:])
        np.cumsum(ranked, axis=0, out=cumulative[1:])
        return _scaled(self.long_weight,
                       cumulative[self.long_stop] - cumulative[self.long_start])

    def terms(self, ranked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pair, term): each entry's pair and weight · ranked[pos] (long runs summed), for
        ``ranked`` (n,) or (n, k)."""
        pair, term = self.pair, _scaled(self.weight, ranked.take(self.pos, axis=0))
        if self.long_terms():
            pair = np.concatenate([pair, self.long_pair])
            term = np.concatenate([term, self.long_totals(ranked)])
        return pair, term

    def spread(self, pair_weight: np.ndarray, n: int) -> np.ndarray:
        """(n,): Σ over entries of weight · pair_weight[pair] at each position."""
        out = _bincount(self.pos, self.weight * pair_weight[self.pair], n + 1)
        if self.long_pair.size:
            flow = self.long_weight * pair_weight[self.long_pair]
            out += np.cumsum(_bincount(self.long_start, flow, n + 1)
                             - _bincount(self.long_stop, flow, n + 1))
        return out[:n]

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every (pair, position, weight), the long runs spelled out."""
        counts = self.long_stop - self.long_start
        pos = (np.repeat(self.long_start - np.cumsum(counts) + counts, counts)
               + np.arange(counts.sum()))
        return (np.concatenate([self.pair, np.repeat(self.long_pair, counts)]),
                np.concatenate([self.pos, pos]),
                np.concatenate([self.weight, np.repeat(self.long_weight, counts)]))


@dataclass(frozen=True)
class _Padded:
    """Masses at fill positions in a table: ``weight`` (R, M) at ``pos`` (R, M), row r for
    the pair ``pair[r]`` (zero weight pads)."""

    pair: np.ndarray
    pos: np.ndarray
    weight: np.ndarray

    def terms(self, ranked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pair, term): each row's pair and Σ weight · ranked[pos], for ``ranked`` (n,) or
        (n, k)."""
        return self.pair, np.einsum("rm,rm...->r...", self.weight,
                                    ranked.take(self.pos, axis=0))

    def spread(self, pair_weight: np.ndarray, n: int) -> np.ndarray:
        """(n,): Σ over entries of weight · pair_weight[pair] at each position."""
        return _bincount(self.pos.ravel(),
                         (self.weight * pair_weight[self.pair][:, None]).ravel(), n)

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every (pair, position, weight)."""
        return (np.repeat(self.pair, self.pos.shape[1]), self.pos.ravel(),
                self.weight.ravel())


def _runs(pair: np.ndarray, start: np.ndarray, stop: np.ndarray, room: np.ndarray,
          at: np.ndarray, part: np.ndarray, n: int) -> _Flat | _Padded:
    """Runs ``[start, stop)`` of ``room`` each and ``part`` at ``at`` (all (R,), one per
    run), as a table when every run is at most :data:`PAD_RUN` long, else listed."""
    length = stop - start
    longest = int(length.max(initial=0))
    if longest > PAD_RUN:
        return _Flat.of(pair, start, stop, room, at, part)
    steps = np.arange(longest)
    pos = np.empty((pair.size, longest + 1), dtype=np.int64)
    weight = np.empty((pair.size, longest + 1))
    np.minimum(start[:, None] + steps, n - 1, out=pos[:, :-1])
    np.multiply(steps < length[:, None], room[:, None], out=weight[:, :-1])
    pos[:, -1], weight[:, -1] = at, part
    return _Padded(pair, pos, weight)


@dataclass(frozen=True, eq=False)
class _Explicit:
    """The pairs with explicit successors, k per pair padded to K (the same k for all when
    K = 1): (E,) and (E, K); padding is column 0 with a zero box."""

    pair: np.ndarray
    first: np.ndarray  # where the pair's block starts in a fill order
    remaining: np.ndarray  # the block's mass above Σ lower
    rest_room: np.ndarray
    cols: np.ndarray
    lower: np.ndarray
    room: np.ndarray
    valid: np.ndarray  # (E, K) 1.0 where not padding (the first k entries of each row)
    # rank in block = position[rank_cols] + rank_shift; the padding points at position n (set
    # to 0) and gets ranks after the block's end, so that it sorts last
    rank_cols: np.ndarray
    rank_shift: np.ndarray
    end_rank: np.ndarray  # (E,) one past the padding's last rank
    covered: np.ndarray | None  # (E, 2) for K = 1: ⌊left / rest room⌋ of the two runs
    flat: np.ndarray  # (E, K) offsets of the rows in the flattened (E, K) arrays

    @classmethod
    def of(cls, pair: np.ndarray, first: np.ndarray, remaining: np.ndarray,
           rest_room: np.ndarray, size: np.ndarray, k: np.ndarray, cols: np.ndarray,
           lower: np.ndarray, room: np.ndarray, group_first: np.ndarray, n: int) -> _Explicit:
        width = cols.shape[1]
        valid = np.arange(width) < k[:, None]
        covered = None
        if width == 1:  # the runs before and after the explicit successor are known
            left = np.stack([remaining, remaining - room[:, 0]], axis=1)
            covered = np.maximum(_floor_ratio(left, rest_room[:, None]), 0).astype(np.int64)
        return cls(pair, first, remaining, rest_room, cols, lower, room,
                   valid.astype(np.float64), np.where(valid, cols, n),
                   np.where(valid, -group_first[cols], size[:, None] + np.arange(width)
                            - k[:, None]),
                   size + width - k, covered, (np.arange(pair.size) * width)[:, None])

    def run_pairs(self, runs: int) -> tuple[np.ndarray, np.ndarray]:
        """The pair and rest room of each of the ``runs`` runs per pair, flattened (built
        once: they do not depend on the order)."""
        cached = self.__dict__.get("_run_pairs")
        if cached is None or cached[0] != runs:
            cached = (runs, np.repeat(self.pair, runs), np.repeat(self.rest_room, runs))
            object.__setattr__(self, "_run_pairs", cached)
        return cached[1], cached[2]

    def _constants(self) -> dict[str, np.ndarray]:
        """What the one-successor fill reuses at every order (built on first use)."""
        constants = self.__dict__.get("_k1")
        if constants is None:
            rest = self.end_rank - 1  # rest successors of the pair
            room = self.room[:, 0]
            constants = {
                "lower": self.lower[:, 0], "room": room, "rest": rest,
                "u": self.rest_room[:, None],
                "left": np.stack([self.remaining, self.remaining - room], axis=1),
                "limit": np.stack([rest, rest], axis=1),
                "start": np.stack([self.first, self.first + 1], axis=1),
                "stop": self.first[:, None] + np.array([0, 1]),
            }
            object.__setattr__(self, "_k1", constants)
        return constants

    def fill(self, position: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
        """(cols, mass) of the explicit successors in fill order and the runs of rest
        successors (start, stop, part), for the successors' ``position`` in the order."""
        ranks = position[self.rank_cols] + self.rank_shift
        u, rem, first = self.rest_room, self.remaining, self.first
        if self.covered is not None:  # one explicit successor per pair: two runs
            c = self._constants()
            r = ranks[:, 0]
            mass = (c["lower"] + _clip(rem - u * r, 0.0, c["room"]))[:, None]
            full = np.empty((r.size, 2), dtype=np.int64)
            np.minimum(self.covered[:, 0], r, out=full[:, 0])
            np.minimum(np.maximum(self.covered[:, 1], r), c["rest"], out=full[:, 1])
            part = _clip(c["left"] - c["u"] * full, 0.0, c["u"])
            limit = c["limit"].copy()
            limit[:, 0] = r
            part *= full < limit
            start = c["start"].copy()
            start[:, 1] += r
            stop = full + c["stop"]
            return self.cols, mass, start, stop, part
        # ranks are distinct within a block: sort each row (a flat take is the fast gather)
        by_rank = np.argsort(ranks, axis=1) + self.flat
        ranks = ranks.take(by_rank)
        cols = self.cols.take(by_rank)
        lower = self.lower.take(by_rank)
        room = self.room.take(by_rank)
        n_pairs, width = cols.shape
        u, rem = u[:, None], rem[:, None]
        cum_room = np.zeros((n_pairs, width + 1))
        np.cumsum(room, axis=1, out=cum_room[:, 1:])
        mass = lower + _clip(rem - cum_room[:, :-1] - u * (ranks - np.arange(width)), 0.0,
                             room)
        edges = np.empty((n_pairs, width + 2), dtype=np.int64)
        edges[:, 0] = -1
        edges[:, 1:-1] = ranks
        edges[:, -1] = self.end_rank
        run = np.arange(width + 1)
        lowest = edges[:, :-1] + 1 - run
        highest = edges[:, 1:] - run
        left = rem - cum_room
        full = _clip(_floor_ratio(left, u), lowest, highest).astype(np.int64)
        part = _clip(left - u * full, 0.0, u) * (full < highest)
        offset = first[:, None] + run
        # Runs after the padding are empty; clipping keeps their positions in range.
        return (cols, mass, np.minimum(offset + lowest, n), np.minimum(offset + full, n),
                part)


@dataclass(frozen=True, eq=False)
class SparseBoxes:
    """Rows of boxes ``lower <= p <= upper`` on the simplex, stored by what can carry mass.

    Each row's mass above ``lower`` is fixed per block of successors (``remaining``; one
    block when only Σ p = 1 is known). In each (row, block) *pair* the successors whose box
    is the pair's *rest* box, ``(lower, upper)`` with the smallest upper bound, are only
    counted: a KL, Bernstein or paper box gives every unobserved successor of a visited pair
    the same box, an unvisited pair gives [0, 1] to all. The other successors are
    *explicit*, at most :data:`MAX_EXPLICIT` per pair (rows with more are kept dense).

    The greedy fill of a pair takes its successors in the fill order, each up to its room,
    until the remaining mass is used up. A pair with no explicit successor (a *free* pair)
    fills the first ``⌊remaining / rest room⌋`` positions of its block, and part of the
    next, whatever the order: that fill is computed once. Only the pairs with explicit
    successors are re-filled for each order (:meth:`fill`), those with one explicit
    successor (the most common) apart from those with more, whose successors need sorting.

    Successors are the columns 0..n−1 of the dense rows it was built from; pairs whose block
    can carry no mass (no explicit successor and a rest box of [0, 0]) are dropped.
    """

    n_rows: int
    groups: np.ndarray  # (n,) block of each successor, renumbered 0..G−1
    group_start: np.ndarray  # (G + 1,) where each block starts in a fill order
    pair_row: np.ndarray  # (P,) sorted
    pair_group: np.ndarray  # (P,)
    rest_lower: np.ndarray  # (P,) the rest box's lower bound and room
    rest_room: np.ndarray
    rest_lower_max: float
    one_per_row: bool  # every row holds exactly one pair (then no sums over a row's pairs)
    free: _Flat  # the fill of the free pairs above their rest lower bound, by fill position
    explicit: tuple[_Explicit, ...]  # pairs with one explicit successor, with more
    dense_rows: np.ndarray  # (D,) rows kept dense, with their (D, n) boxes and (D, G) masses
    dense_lower: np.ndarray
    dense_room: np.ndarray
    dense_remaining: np.ndarray

    @property
    def n_succ(self) -> int:
        """Number of successors n (columns)."""
        return self.groups.size

    @property
    def n_pairs(self) -> int:
        """Number of (row, block) pairs P."""
        return self.pair_row.size

    @property
    def has_rest_lower(self) -> bool:
        """Whether some rest box has a positive lower bound (the tightening makes some)."""
        return self.rest_lower_max > 0

    def free_rows(self) -> sp.csr_matrix | None:
        """The free pairs' fill (its entries; long runs apart) as an (N, n) matrix over fill
        positions: it is the same in every order, so each row's sum is one sparse product
        (built on first use; None below :data:`FREE_MATRIX` entries)."""
        if "_free_rows" not in self.__dict__:
            free = self.free
            matrix = None
            if free.pair.size >= FREE_MATRIX:
                matrix = sp.csr_matrix((free.weight, (self.pair_row[free.pair], free.pos)),
                                       shape=(self.n_rows, self.n_succ))
            object.__setattr__(self, "_free_rows", matrix)
        return self.__dict__["_free_rows"]

    def rest_rows(self) -> sp.csr_matrix:
        """(N, G): each pair's rest lower bound at (row, block), so that the matrix times
        the blocks' sums of values is what the rest lower bounds add to each row (built on
        first use)."""
        if "_rest_rows" not in self.__dict__:
            object.__setattr__(self, "_rest_rows", sp.csr_matrix(
                (self.rest_lower, (self.pair_row, self.pair_group)),
                shape=(self.n_rows, self.group_start.size - 1)))
        return self.__dict__["_rest_rows"]

    @classmethod
    def from_dense(cls, lower: np.ndarray, upper: np.ndarray, groups: np.ndarray,
                   remaining: np.ndarray) -> SparseBoxes:
        """From (N, n) boxes, the block of each successor ``groups`` (n,) and ``remaining``
        (N, max(groups) + 1): each row's mass above Σ lower in each block."""
        lower = np.asarray(lower, dtype=np.float64)
        upper = np.asarray(upper, dtype=np.float64)
        n_rows, n = lower.shape
        labels, local = np.unique(np.asarray(groups, dtype=np.int64), return_inverse=True)
        local = local.ravel()
        n_groups = labels.size
        sizes = np.bincount(local, minlength=n_groups)
        group_start = np.concatenate(([0], np.cumsum(sizes)))
        remaining = np.asarray(remaining, dtype=np.float64).reshape(n_rows, -1)[:, labels]
        # The rest box of each (row, block): the smallest upper bound, with the smallest lower
        # bound among the successors that have it. A few rows at a time, so that the
        # temporaries stay in cache.
        rest_up = np.empty((n_rows, n_groups))
        rest_lo = np.empty((n_rows, n_groups))
        contiguous = bool(np.all(local[1:] >= local[:-1]))
        by_group = slice(None) if contiguous else np.argsort(local, kind="stable")
        found = []
        step = max(1, (1 << 18) // max(1, n))
        for start in range(0, n_rows, step):
            chunk = slice(start, start + step)
            low, up = lower[chunk], upper[chunk]
            if n_groups == 1:
                rest_up[chunk] = up.min(axis=1, keepdims=True)
                at_min = up == rest_up[chunk]
                rest_lo[chunk] = np.where(at_min, low, np.inf).min(axis=1, keepdims=True)
                explicit = ~(at_min & (low == rest_lo[chunk]))
            else:
                rest_up[chunk] = np.minimum.reduceat(up[:, by_group], group_start[:-1], axis=1)
                at_min = up == rest_up[chunk][:, local]
                rest_lo[chunk] = np.minimum.reduceat(np.where(at_min, low, np.inf)[:, by_group],
                                                     group_start[:-1], axis=1)
                explicit = ~(at_min & (low == rest_lo[chunk][:, local]))
            chunk_rows, chunk_cols = np.nonzero(explicit)
            found.append((chunk_rows + start, chunk_cols))
        rows = np.concatenate([r for r, _ in found]) if found else np.zeros(0, np.int64)
        cols = np.concatenate([c for _, c in found]) if found else np.zeros(0, np.int64)
        every = np.arange(n_rows * n_groups)  # every (row, block) is a pair here

        def dense_of(chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return lower[chosen], upper[chosen], remaining[chosen]

        return cls._assemble(
            n_rows, local, sizes, group_start, every // n_groups, every % n_groups,
            rest_lo.ravel(), rest_up.ravel(), remaining.ravel(), rows, cols,
            lower[rows, cols], upper[rows, cols], dense_of)

    @classmethod
    def from_parts(cls, n_rows: int, groups: np.ndarray, pair_row: np.ndarray,
                   pair_group: np.ndarray, rest_lower: np.ndarray, rest_upper: np.ndarray,
                   pair_mass: np.ndarray, entry_row: np.ndarray, entry_col: np.ndarray,
                   entry_lower: np.ndarray, entry_upper: np.ndarray) -> SparseBoxes:
        """From boxes given by their support, without any (N, n) array.

        ``groups`` (n,) is the block of each successor. The (row, block) *pairs* (P,), sorted
        by (row, block), each have a rest box ``[rest_lower, rest_upper]`` for the successors
        of the block that are not listed and the block's total ``pair_mass`` (1 with one
        block); a (row, block) not listed has rest box [0, 0] and mass 0. The listed
        successors (E,), sorted by (row, column), have their own box; each lies in a listed
        pair. The same store as :meth:`from_dense` on the equivalent dense boxes.
        """
        labels, local = np.unique(np.asarray(groups, dtype=np.int64), return_inverse=True)
        local = local.ravel()
        n_groups = labels.size
        sizes = np.bincount(local, minlength=n_groups)
        group_start = np.concatenate(([0], np.cumsum(sizes)))
        pair_row = np.asarray(pair_row, dtype=np.int64)
        pair_group = np.searchsorted(labels, np.asarray(pair_group, dtype=np.int64))
        entry_row = np.asarray(entry_row, dtype=np.int64)
        entry_col = np.asarray(entry_col, dtype=np.int64)
        entry_lower = np.asarray(entry_lower, dtype=np.float64)
        entry_upper = np.asarray(entry_upper, dtype=np.float64)
        rest_lower = np.asarray(rest_lower, dtype=np.float64)
        rest_upper = np.asarray(rest_upper, dtype=np.float64)
        # Each pair's mass above Σ lower: the explicit lower bounds and the rest's.
        pair_key = pair_row * n_groups + pair_group
        entry_pair = np.searchsorted(pair_key, entry_row * n_groups + local[entry_col])
        count = np.bincount(entry_pair, minlength=pair_row.size)
        remaining = (np.asarray(pair_mass, dtype=np.float64)
                     - _bincount(entry_pair, entry_lower, pair_row.size)
                     - rest_lower * (sizes[pair_group] - count))
        starts = np.searchsorted(pair_row, np.arange(n_rows + 1))

        def dense_of(chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            # Rows of the equivalent dense boxes: the rest box of each block, then the listed
            # successors; blocks not listed stay [0, 0] with no mass.
            low = np.zeros((chosen.size, n_groups))
            up = np.zeros((chosen.size, n_groups))
            rem = np.zeros((chosen.size, n_groups))
            counts = starts[chosen + 1] - starts[chosen]
            at = np.repeat(np.arange(chosen.size), counts)
            mine = (np.repeat(starts[chosen] - np.cumsum(counts) + counts, counts)
                    + np.arange(counts.sum()))
            low[at, pair_group[mine]] = rest_lower[mine]
            up[at, pair_group[mine]] = rest_upper[mine]
            rem[at, pair_group[mine]] = remaining[mine]
            low, up = low[:, local], up[:, local]
            index = np.full(n_rows, -1, dtype=np.int64)
            index[chosen] = np.arange(chosen.size)
            listed = index[entry_row] >= 0
            low[index[entry_row[listed]], entry_col[listed]] = entry_lower[listed]
            up[index[entry_row[listed]], entry_col[listed]] = entry_upper[listed]
            return low, up, rem

        return cls._assemble(n_rows, local, sizes, group_start, pair_row, pair_group,
                             rest_lower, rest_upper, remaining, entry_row, entry_col,
                             entry_lower, entry_upper, dense_of, entry_pair, count)

    @classmethod
    def _assemble(cls, n_rows: int, local: np.ndarray, sizes: np.ndarray,
                  group_start: np.ndarray, pair_row: np.ndarray, pair_group: np.ndarray,
                  rest_lo: np.ndarray, rest_up: np.ndarray, remaining: np.ndarray,
                  rows: np.ndarray, cols: np.ndarray, entry_lo: np.ndarray,
                  entry_up: np.ndarray, dense_of: Callable, entry_pair: np.ndarray | None = None,
                  count: np.ndarray | None = None) -> SparseBoxes:
        """The store from candidate pairs (sorted by (row, block)) with their rest boxes and
        remaining mass, and explicit entries (sorted by row); ``dense_of(rows)`` gives the
        (lower, upper, remaining) of rows to be kept dense."""
        n = local.size
        n_groups = sizes.size
        if entry_pair is None:
            entry_pair = np.searchsorted(pair_row * n_groups + pair_group,
                                         rows * n_groups + local[cols])
            count = np.bincount(entry_pair, minlength=pair_row.size)
        most = np.zeros(n_rows, dtype=np.int64)
        np.maximum.at(most, pair_row, count)
        dense = most > MAX_EXPLICIT
        if n_rows * n <= DENSE_BOXES:  # small: whole-row operations cost less than an index
            dense[:] = True
        keep = ((count > 0) | ((sizes[pair_group] > count) & (rest_up > 0))) & ~dense[pair_row]
        pair_of_cell = np.cumsum(keep) - 1
        kept_pairs = np.flatnonzero(keep)
        pair_row, pair_group = pair_row[kept_pairs], pair_group[kept_pairs]
        n_explicit = count[kept_pairs]
        rest_lower = rest_lo[kept_pairs]
        rest_room = rest_up[kept_pairs] - rest_lower
        pair_remaining = remaining[kept_pairs]
        first = group_start[pair_group]
        size = sizes[pair_group]
        # Free pairs: the first ⌊remaining / room⌋ rest successors are full, the next partial.
        free = np.flatnonzero(n_explicit == 0)
        u, rem = rest_room[free], pair_remaining[free]
        full = _clip(_floor_ratio(rem, u), 0, size[free]).astype(np.int64)
        part = _clip(rem - u * full, 0.0, u) * (full < size[free])
        stop = first[free] + full
        free_fill = _Flat.of(free, first[free], stop, u, np.minimum(stop, n - 1), part)
        # The explicit successors of each pair, grouped by pair (by column within).
        kept = keep[entry_pair]
        entry_of = pair_of_cell[entry_pair[kept]]
        by_pair = np.argsort(entry_of, kind="stable")
        entry_of = entry_of[by_pair]
        entry_col = cols[kept][by_pair]
        entry_lower = entry_lo[kept][by_pair]
        entry_room = entry_up[kept][by_pair] - entry_lower
        offsets = np.concatenate(([0], np.cumsum(n_explicit)))
        explicit_groups = []
        for chosen in (np.flatnonzero(n_explicit == 1), np.flatnonzero(n_explicit > 1)):
            if not chosen.size:
                continue
            k = n_explicit[chosen]
            width = int(k.max())
            slot = np.arange(width)
            take = np.minimum(offsets[chosen][:, None] + slot, entry_of.size - 1)
            pad = slot >= k[:, None]
            explicit_groups.append(_Explicit.of(
                chosen, first[chosen], pair_remaining[chosen], rest_room[chosen],
                size[chosen], k, np.where(pad, 0, entry_col[take]),
                np.where(pad, 0.0, entry_lower[take]), np.where(pad, 0.0, entry_room[take]),
                group_start[local], n))
        dense_rows = np.flatnonzero(dense)
        dense_lower, dense_upper, dense_remaining = dense_of(dense_rows)
        return cls(
            n_rows=n_rows, groups=local, group_start=group_start, pair_row=pair_row,
            pair_group=pair_group, rest_lower=rest_lower, rest_room=rest_room,
            rest_lower_max=float(rest_lower.max(initial=0.0)),
            one_per_row=bool(np.array_equal(pair_row, np.arange(n_rows))), free=free_fill,
            explicit=tuple(explicit_groups), dense_rows=dense_rows,
            dense_lower=dense_lower, dense_room=dense_upper - dense_lower,
            dense_remaining=dense_remaining,
        )

    def fill(self, order: np.ndarray) -> BoxFill:
        """The greedy fill of every row in ``order`` (successors grouped by block, in block
        order, e.g. :func:`fill_order`): start at ``lower`` and give each block's remaining
        mass to its successors in that order, each up to its upper bound.

        In a pair with explicit successors, sorted by their rank r_j in the block, the
        cumulative room before the j-th is the room of the explicit ones before it plus the
        rest room times the r_j − j rest successors before it. Run m of rest successors, the
        rest indices [r_{m−1} + 1 − m, r_m − m), has the explicit rooms D_m before it, so
        the rest successors of index below ⌊(remaining − D_m) / rest room⌋ are full.
        """
        n = self.n_succ
        position = np.empty(n + 1, dtype=np.int64)
        position[order] = np.arange(n)
        position[n] = 0
        filled, runs = [], []
        for group in self.explicit:
            cols, mass, start, stop, part = group.fill(position, n)
            filled.append((group, cols, mass))
            pair, room = group.run_pairs(start.shape[1])
            runs.append((pair, start.ravel(), stop.ravel(), room, part.ravel()))
        if runs:
            pair, start, stop, room, part = (runs[0] if len(runs) == 1 else (
                np.concatenate(x) for x in zip(*runs, strict=True)))
            run_fill = _runs(pair, start, stop, room, np.minimum(stop, n - 1), part, n)
        else:
            run_fill = _Padded(np.zeros(0, np.int64), np.zeros((0, 1), np.int64),
                               np.zeros((0, 1)))
        dense_extra = None
        if self.dense_rows.size:
            groups = self.groups[order]
            d_room = self.dense_room[:, order]
            d_before = np.cumsum(d_room, axis=1) - d_room
            if self.group_start.size > 2:  # restart the cumulative room at each block
                d_before -= d_before[:, self.group_start[groups]]
            dense_extra = _clip(self.dense_remaining[:, groups] - d_before, 0.0, d_room)
        return BoxFill(self, order, tuple(filled), run_fill, dense_extra)


@dataclass(frozen=True, eq=False)
class BoxFill:
    """The greedy fill of every row of ``boxes`` in one order (:meth:`SparseBoxes.fill`).

    Per group of pairs with explicit successors, their successors ``cols`` with their
    probability ``mass``; the mass above the rest lower bound at fill positions, of the
    free pairs (``boxes.free``) and of the others (``runs``); per dense row its mass above
    ``lower`` in the fill order.
    """

    boxes: SparseBoxes
    order: np.ndarray
    explicit: tuple[tuple[_Explicit, np.ndarray, np.ndarray], ...]  # (group, cols, mass)
    runs: _Flat | _Padded
    dense_extra: np.ndarray | None

    def apply(self, values: np.ndarray) -> np.ndarray:
        """``p · values`` for every row: (N,), or (N, k) for ``values`` (n, k).

        The values of a run are summed term by term, as the dense fill's dot product does; a
        difference of prefix sums over the whole order would lose digits to cancellation
        (only runs longer than :data:`LONG_RUN` use them). All k columns go through each
        product at once: the free pairs' fill is one sparse product over fill positions
        (:meth:`SparseBoxes.free_rows`), and the other pairs' terms are added to their rows
        directly, with no array over all pairs.
        """
        values = np.asarray(values, dtype=np.float64)
        b = self.boxes
        if b.dense_rows.size == b.n_rows:  # every row dense: two products
            return b.dense_lower @ values + self.dense_extra @ values.take(self.order, axis=0)
        if values.ndim > 2:
            flat = self.apply(values.reshape(values.shape[0], -1))
            return flat.reshape((b.n_rows,) + values.shape[1:])
        # take, not values[...]: a gather of whole rows by fancy indexing is several times
        # slower on (n, k) arrays.
        ranked = values.take(self.order, axis=0)
        free = b.free_rows()
        if free is None:
            out = np.zeros((b.n_rows,) + values.shape[1:])
        else:
            out = np.asarray(free @ ranked, dtype=np.float64)
        pairs, terms = [], []
        if free is None:
            pair, term = b.free.terms(ranked)
            pairs.append(pair)
            terms.append(term)
        elif b.free.long_terms():
            pairs.append(b.free.long_pair)
            terms.append(b.free.long_totals(ranked))
        pair, term = self.runs.terms(ranked)
        pairs.append(pair)
        terms.append(term)
        for group, cols, mass in self.explicit:
            pairs.append(group.pair)
            terms.append(np.einsum("ek,ek...->e...", self._explicit_mass(group, mass),
                                   values.take(cols, axis=0)))
        rows = np.concatenate(pairs)
        _add_rows(out, rows if b.one_per_row else b.pair_row[rows], np.concatenate(terms))
        if b.has_rest_lower:  # rest_lower times the values of the pair's block
            sums = np.zeros((b.group_start.size - 1,) + values.shape[1:])
            _add_rows(sums, b.groups, values)
            out += b.rest_rows() @ sums
        if self.dense_extra is not None:
            out[b.dense_rows] = b.dense_lower @ values + self.dense_extra @ ranked
        return out

    def _explicit_mass(self, group: _Explicit, mass: np.ndarray) -> np.ndarray:
        """The explicit successors' mass above what the block's rest lower bound gives."""
        if not self.boxes.has_rest_lower:
            return mass
        return mass - group.valid * self.boxes.rest_lower[group.pair][:, None]

    def push(self, weights: np.ndarray) -> np.ndarray:
        """``Σ_rows weights[row] · p(·|row)``: (n,) for ``weights`` (N,)."""
        b = self.boxes
        n = b.n_succ
        weights = np.asarray(weights, dtype=np.float64)
        w = weights[b.pair_row]
        out = np.zeros(n)
        for group, cols, mass in self.explicit:
            out += _bincount(cols.ravel(), (self._explicit_mass(group, mass)
                                            * w[group.pair][:, None]).ravel(), n)
        if b.has_rest_lower:  # every successor of the pair's block gets rest_lower
            out += _bincount(b.pair_group, b.rest_lower * w, b.group_start.size - 1)[b.groups]
        out[self.order] += b.free.spread(w, n) + self.runs.spread(w, n)
        if self.dense_extra is not None:
            w_dense = weights[b.dense_rows]
            out += w_dense @ b.dense_lower
            out[self.order] += w_dense @ self.dense_extra
        return out

    def dense(self, rows: np.ndarray) -> np.ndarray:
        """The rows ``rows`` (m,) of the filled model as a dense (m, n) array."""
        b = self.boxes
        n = b.n_succ
        rows = np.asarray(rows, dtype=np.int64)
        index = np.full(b.n_rows, -1, dtype=np.int64)
        index[rows] = np.arange(rows.size)
        target = index[b.pair_row]  # each pair's row of the output, −1 if not asked for
        out = np.zeros((rows.size, n))
        if b.has_rest_lower:
            per_group = np.zeros((rows.size, b.group_start.size - 1))
            mine = target >= 0
            np.add.at(per_group, (target[mine], b.pair_group[mine]), b.rest_lower[mine])
            out += per_group[:, b.groups]
        for group, cols, mass in self.explicit:
            e_target = np.repeat(target[group.pair], cols.shape[1])
            mine = e_target >= 0
            np.add.at(out, (e_target[mine], cols.ravel()[mine]),
                      self._explicit_mass(group, mass).ravel()[mine])
        ranked = np.zeros((rows.size, n))
        for pair, pos, weight in (b.free.entries(), self.runs.entries()):
            mine = target[pair] >= 0
            np.add.at(ranked, (target[pair[mine]], pos[mine]), weight[mine])
        out[:, self.order] += ranked
        if self.dense_extra is not None:
            d = index[b.dense_rows]
            mine = d >= 0
            out[d[mine]] = b.dense_lower[mine]
            out[d[mine][:, None], self.order[None, :]] += self.dense_extra[mine]
        return out


def robust_cost(policy: np.ndarray, lower: np.ndarray, upper: np.ndarray, costs: np.ndarray,
                initial: np.ndarray | None, blocks: np.ndarray | None = None,
                block_initial: np.ndarray | None = None,
                block_mass: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """Robust backward induction for the worst-case expected cost; returns (cost, V (H+1, S)).

    ``policy`` (H, S, A), boxes (S, A, S), ``costs`` (S, A). With ``initial`` (S,) the start
    distribution is known; with ``initial=None`` it is any distribution whose block sums over
    ``blocks`` (= φ, (S,)) equal ``block_initial`` (S̄,), so the adversary starts each block in
    its worst ground state. With ``block_mass`` (S, A, S̄) the successors' mass in each block
    is fixed too (over the boxes of :meth:`ConfidenceSet.within_abstraction`), and the greedy
    fill runs block by block.

    The boxes are first stored by what can carry mass (:class:`SparseBoxes`), so each step
    costs one sort of V_{t+1} and work in the number of explicit successors, not S² A.
    """
    boxes, group = dense_boxes(lower, upper, blocks if block_mass is not None else None,
                               block_mass)
    return robust_recursion(policy, boxes, group, costs, initial, blocks, block_initial)


def dense_boxes(lower: np.ndarray, upper: np.ndarray, groups: np.ndarray | None = None,
                block_mass: np.ndarray | None = None) -> tuple[SparseBoxes, np.ndarray]:
    """The fill's store of dense (S, A, S) boxes and the block of each successor: one block
    (Σ p = 1) without ``groups``, else ``groups`` (= φ, (S,)) with each block's mass fixed by
    ``block_mass`` (S, A, S̄)."""
    n_s, n_a = np.shape(lower)[:2]
    lower2 = np.asarray(lower).reshape(n_s * n_a, n_s)
    upper2 = np.asarray(upper).reshape(n_s * n_a, n_s)
    if groups is None:
        group = np.zeros(n_s, dtype=np.int64)
        remaining = (1.0 - lower2.sum(axis=-1))[:, None]  # one block
    else:
        group = np.asarray(groups)
        mass = np.asarray(block_mass).reshape(n_s * n_a, -1)
        remaining = mass - block_sums(lower2, group, mass.shape[-1])
    return SparseBoxes.from_dense(lower2, upper2, group, remaining), group


def robust_recursion(policy: np.ndarray, boxes: SparseBoxes, group: np.ndarray,
                     costs: np.ndarray, initial: np.ndarray | None,
                     blocks: np.ndarray | None = None,
                     block_initial: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """:func:`robust_cost` over boxes already stored (:class:`SparseBoxes` with the block
    ``group`` (S,) of each successor): no (S, A, S) array is touched."""
    values = robust_induction(policy.shape[0], boxes, group, costs,
                              lambda t, q: np.einsum("sa,sa->s", policy[t], q))
    return start_value(values[0], initial, blocks, block_initial), values


#: How a step's state values follow from its robust Q-values: ``combine(t, q)`` with q (S, A)
#: returns V_t (S,).
Combine = Callable[[int, np.ndarray], np.ndarray]


def robust_induction(horizon: int, boxes: SparseBoxes, group: np.ndarray, costs: np.ndarray,
                     combine: Combine) -> np.ndarray:
    """Robust backward induction: V_H = 0, Q_t = C + max over the boxes of P · V_{t+1}, and
    V_t = ``combine(t, Q_t)``; returns V (H+1, S). The expectation under a fixed policy is
    the certificate (:func:`robust_recursion`); a maximum over the actions a caller may choose
    is the caller-robust worst case (:mod:`safe_shield.shield.trust`)."""
    n_s, n_a = costs.shape
    values = np.zeros((horizon + 1, n_s))
    fill: BoxFill | None = None
    narrow = narrow_groups(group)
    for t in range(horizon - 1, -1, -1):
        v_next = values[t + 1]
        order = fill_order(v_next, narrow)
        if fill is None or not np.array_equal(order, fill.order):
            fill = boxes.fill(order)
        values[t] = combine(t, costs + fill.apply(v_next).reshape(n_s, n_a))
    return values


def start_value(values: np.ndarray, initial: np.ndarray | None, blocks: np.ndarray | None,
                block_initial: np.ndarray | None) -> float:
    """The value from the start: under the known ``initial`` (S,), else the worst ground state
    of each block (``blocks`` = φ) weighted by ``block_initial`` (S̄,)."""
    if initial is not None:
        return float(initial @ values)
    worst = np.full(block_initial.shape, -np.inf)  # type: ignore[union-attr]
    np.maximum.at(worst, blocks, values)
    return float(block_initial @ worst)  # type: ignore[operator]


def recursion_boxes(confidence_set: ConfidenceSet, model: AbstractSafetyModel,
                    tighten: bool) -> tuple[SparseBoxes, np.ndarray]:
    """Ξ's boxes stored for the recursion, intersected with the known block sums if
    ``tighten``, with the block of each successor."""
    box = confidence_set.within_abstraction(model) if tighten else confidence_set
    # A set stored by its support brings its own blocks and masses; a dense one is stored for
    # the fill once (and kept with the set).
    mass = model.transitions[model.phi] if tighten and box.table is None else None
    return box.fill_boxes(model.phi if tighten else None, mass)


def worst_case_cost(
    policy: np.ndarray,
    confidence_set: ConfidenceSet,
    model: AbstractSafetyModel,
    method: str = "recursion",
    *,
    initial: np.ndarray | None = None,
    cost_bound: float | None = None,
    tighten: bool = False,
) -> Certificate:
    """Certify ``policy`` ((H, S, A) or (S, A)): its maximum expected cost over Ξ (LP5).

    ``initial`` is the ground start distribution; when it is unknown (``None``) the start is
    adversarial among the ground states of each abstract state, weighted by μ̄. The cost is
    the abstract cost C̄(φ(s), a), exact on every model in Ξ by Def. 3.1. ``cost_bound``
    defaults to the model's ĉ.

    ``tighten=True`` (beyond the paper, off by default) also fixes each successor block's mass
    to the known P̄ (``docs/design.md §5``): the true model satisfies it, so the test stays
    sound and passes more policies; with the identity abstraction Ξ collapses to the known
    model.
    """
    if method not in METHODS:
        raise ValueError(f"unknown certification method {method!r}; choose from {METHODS}")
    if (confidence_set.n_states, confidence_set.n_actions) != (model.n_states, model.n_actions):
        raise InvalidModelError(
            f"confidence set is over (S, A) = {(confidence_set.n_states, confidence_set.n_actions)}"
            f" but the model's ground space is {(model.n_states, model.n_actions)}"
        )
    pi = as_time_dependent(policy, model.horizon, model.n_states, model.n_actions)
    if initial is not None:
        initial = as_array("initial", initial, (model.n_states,))
        check_distributions("initial", initial)
    bound = model.cost_bound if cost_bound is None else check_cost_bound(cost_bound)
    start = time.perf_counter()
    if method == "recursion":
        boxes, group = recursion_boxes(confidence_set, model, tighten)
        value, _ = robust_recursion(pi, boxes, group, model.ground_costs, initial, model.phi,
                                    model.initial)
    else:
        box = confidence_set.within_abstraction(model) if tighten else confidence_set
        solver = "pyomo" if method == "lp" else "highs"
        value = lp5(pi, box, model, initial, block_sums=tighten).solve(solver).objective
    seconds = time.perf_counter() - start
    certified = value <= bound + cost_slack(bound, model.cost_scale)
    return Certificate(value, bound, certified, method, seconds)

"""The greedy worst-case fill over Ξ stored by its support: :class:`SparseBoxes` and its fill.

The inner maximum of ``p · V`` over a box ``lower <= p <= upper`` on the simplex (with each
block's mass fixed, when tightened) is greedy: start at ``lower`` and give the remaining mass
to the successors in decreasing order of V. :class:`SparseBoxes` stores the boxes by what can
carry mass, so that one fill (:class:`BoxFill`, :meth:`SparseBoxes.fill`) costs work in the
listed successors and the (row, block) pairs, not S² A; the certifier and the DP planners
both run it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
import scipy.sparse as sp

from .blocks import block_sums, concat_ranges, float_bincount
from .kernels import _add_rows, _clip, _Explicit, _Flat, _floor_ratio, _Padded, _runs

__all__ = ["DENSE_BOXES", "FREE_MATRIX", "MAX_EXPLICIT", "BoxFill", "SparseBoxes", "dense_boxes"]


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
                     - float_bincount(entry_pair, entry_lower, pair_row.size)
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
            mine = concat_ranges(starts[chosen], counts)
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
        count = cast(np.ndarray, count)  # given with entry_pair, else counted here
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
        order, e.g. :func:`~safe_shield.intervals.blocks.fill_order`): start at ``lower`` and
        give each block's remaining mass to its successors in that order, each up to its upper
        bound.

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
        difference of prefix sums over the whole order would lose digits to cancellation (only
        runs longer than :data:`~safe_shield.intervals.kernels.LONG_RUN` use them). All k
        columns go through each product at once: the free pairs' fill is one sparse product
        over fill positions (:meth:`SparseBoxes.free_rows`), and the other pairs' terms are
        added to their rows directly, with no array over all pairs.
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
            out += float_bincount(cols.ravel(), (self._explicit_mass(group, mass)
                                            * w[group.pair][:, None]).ravel(), n)
        if b.has_rest_lower:  # every successor of the pair's block gets rest_lower
            out += float_bincount(b.pair_group, b.rest_lower * w, b.group_start.size - 1)[b.groups]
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

"""Ξ stored by its support, as built from counts: :class:`BoxTable`, listed successors and
one shared rest box per (row, block).

A confidence set built from counts gives every successor s' that (s, a) was never seen to
reach the same box (``[0, u(s, a)]``: the KL, Bernstein and paper bounds depend on the count
only, and an unvisited pair has [0, 1] everywhere). :class:`BoxTable` keeps exactly that: per
row (s, a) (s-major, s·A + a) the observed successors with their own bounds, and per (row,
block) one *rest* box for every other successor of the block. Without an abstraction there
is one block; the tightened set (``docs/design.md §5.3``) has one rest box per (row, block)
for the blocks the row can reach (P̄ > 0) or was seen to reach; every other (row, block)
has the box [0, 0]. Memory is O(observed entries + S·A·blocks reached), never S²·A.

The certifier and the DP planners read it in the fill-ready layout :meth:`BoxTable.boxes`
converts it to once (a :class:`~safe_shield.intervals.fill.SparseBoxes`, through its
``from_parts``); the dense (S, A, S) arrays are built only when asked for
(:meth:`BoxTable.dense`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import overload

import numpy as np
import scipy.sparse as sp

from ..tolerances import BOX_ATOL
from .blocks import concat_ranges, float_bincount
from .fill import SparseBoxes

__all__ = ["BoxTable", "csr_rows"]


@dataclass(frozen=True, eq=False)
class BoxTable:
    """Boxes ``lower <= P(·|s,a) <= upper`` by their support (module docstring).

    - ``groups`` (S,): the block of each successor (all 0: one block), ``n_groups`` blocks;
    - listed successors (E,), sorted by (row, column): ``entry_row``, ``entry_col``,
      ``entry_lower``, ``entry_upper``, and ``entry_estimate`` (or None);
    - (row, block) pairs (P,), sorted by (row, block): ``pair_row``, ``pair_group``, the rest
      box ``pair_lower``, ``pair_upper`` of the block's unlisted successors, the block's total
      mass ``pair_mass`` (1 with one block; P̄(b|φ(s), a) when tightened) and the rest's
      ``pair_estimate`` (or None). Every listed successor lies in a listed pair;
    - ``tight``: the blocks are those of :meth:`tightened` (one block otherwise).

    With the estimates None the estimate is the index-order fill of the boxes (as
    ``ConfidenceSet`` fills one it is not given), built densely on request.
    """

    n_states: int
    n_actions: int
    groups: np.ndarray
    n_groups: int
    entry_row: np.ndarray
    entry_col: np.ndarray
    entry_lower: np.ndarray
    entry_upper: np.ndarray
    entry_estimate: np.ndarray | None
    pair_row: np.ndarray
    pair_group: np.ndarray
    pair_lower: np.ndarray
    pair_upper: np.ndarray
    pair_mass: np.ndarray
    pair_estimate: np.ndarray | None
    tight: bool = False  # the blocks are an abstraction's, each with its known mass

    @property
    def n_rows(self) -> int:
        """S·A."""
        return self.n_states * self.n_actions

    @property
    def n_entries(self) -> int:
        """Listed successors E."""
        return self.entry_row.size

    def sizes(self) -> np.ndarray:
        """(G,): successors per block."""
        return np.bincount(self.groups, minlength=self.n_groups)

    def entry_pair(self) -> np.ndarray:
        """(E,): the pair of each listed successor."""
        keys = self.pair_row * self.n_groups + self.pair_group
        return np.searchsorted(keys, self.entry_row * self.n_groups
                               + self.groups[self.entry_col])

    def row_sums(self) -> tuple[np.ndarray, np.ndarray]:
        """(S·A,) Σ lower and Σ upper of every row."""
        pair = self.entry_pair()
        rest = self.sizes()[self.pair_group] - np.bincount(pair, minlength=self.pair_row.size)
        sums = []
        for entry, shared in ((self.entry_lower, self.pair_lower),
                              (self.entry_upper, self.pair_upper)):
            total = float_bincount(self.entry_row, entry, self.n_rows)
            total += float_bincount(self.pair_row, shared * rest, self.n_rows)
            sums.append(total)
        return sums[0], sums[1]

    # -- dense views (small models, LPs, tests) ----------------------------------------

    def _spread(self, entry: np.ndarray, shared: np.ndarray) -> np.ndarray:
        """A dense (S, A, S) array: ``shared`` on each pair's block, ``entry`` where listed."""
        by_group = np.zeros((self.n_rows, self.n_groups))
        by_group[self.pair_row, self.pair_group] = shared
        out = by_group[:, self.groups]
        out[self.entry_row, self.entry_col] = entry
        return out.reshape(self.n_states, self.n_actions, self.n_states)

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) as (S, A, S) arrays."""
        return (self._spread(self.entry_lower, self.pair_lower),
                self._spread(self.entry_upper, self.pair_upper))

    def dense_estimate(self) -> np.ndarray | None:
        """The estimate as an (S, A, S) array, or None if it is the boxes' fill."""
        if self.entry_estimate is None or self.pair_estimate is None:
            return None
        return self._spread(self.entry_estimate, self.pair_estimate)

    # -- the certifier's and the planners' form ----------------------------------------

    def boxes(self) -> SparseBoxes:
        """The greedy-fill store of these boxes (:class:`~safe_shield.intervals.fill.SparseBoxes`),
        built once."""
        cached = self.__dict__.get("_boxes")
        if cached is None:
            cached = SparseBoxes.from_parts(
                self.n_rows, self.groups, self.pair_row, self.pair_group, self.pair_lower,
                self.pair_upper, self.pair_mass, self.entry_row, self.entry_col,
                self.entry_lower, self.entry_upper)
            object.__setattr__(self, "_boxes", cached)
        return cached

    def split(self) -> tuple[sp.csr_matrix | None, np.ndarray, SparseBoxes | None]:
        """What a planner fixes and what it sorts: ``(fixed, columns, boxes)``.

        A successor alone in its block gets its block's mass clipped to its box whatever the
        order: ``fixed`` (S·A, S) CSR holds those probabilities (None if there are none).
        The other successors, ``columns``, are filled in order by ``boxes`` (a
        :class:`~safe_shield.intervals.fill.SparseBoxes` over those columns, None if there are
        none).
        """
        sizes = self.sizes()
        alone = sizes == 1
        columns = np.flatnonzero(~alone[self.groups])
        fixed = None
        pair_alone = alone[self.pair_group]
        if alone.any():
            member = np.zeros(self.n_groups, dtype=np.int64)
            lone = np.flatnonzero(alone[self.groups])
            member[self.groups[lone]] = lone
            chosen = np.flatnonzero(pair_alone)
            lo, up = self.pair_lower[chosen].copy(), self.pair_upper[chosen].copy()
            # A listed successor of a one-successor block carries that block's box.
            entry_alone = np.flatnonzero(alone[self.groups[self.entry_col]])
            where = np.searchsorted(chosen, self.entry_pair()[entry_alone])
            lo[where], up[where] = self.entry_lower[entry_alone], self.entry_upper[entry_alone]
            value = lo + np.clip(self.pair_mass[chosen] - lo, 0.0, up - lo)
            nonzero = value != 0
            fixed = sp.csr_matrix(
                (value[nonzero], (self.pair_row[chosen][nonzero],
                                  member[self.pair_group[chosen][nonzero]])),
                shape=(self.n_rows, self.n_states))
        boxes = None
        if columns.size:
            position = np.full(self.n_states, -1, dtype=np.int64)
            position[columns] = np.arange(columns.size)
            keep_pair = ~pair_alone
            keep_entry = position[self.entry_col] >= 0
            boxes = SparseBoxes.from_parts(
                self.n_rows, self.groups[columns], self.pair_row[keep_pair],
                self.pair_group[keep_pair], self.pair_lower[keep_pair],
                self.pair_upper[keep_pair], self.pair_mass[keep_pair],
                self.entry_row[keep_entry], position[self.entry_col[keep_entry]],
                self.entry_lower[keep_entry], self.entry_upper[keep_entry])
        return fixed, columns, boxes

    # -- pinned rows ---------------------------------------------------------------------

    def pinned(self, terminal: np.ndarray) -> BoxTable:
        """These boxes with the rows of ``terminal`` states pinned to their self-loop (one
        block, before any tightening)."""
        n_a = self.n_actions
        if self.tight or self.n_groups != 1:
            raise ValueError("terminal rows are pinned before a set is tightened")
        dead_rows = np.flatnonzero(np.repeat(terminal, n_a))
        keep = ~np.isin(self.entry_row, dead_rows)
        rows = np.concatenate([self.entry_row[keep], dead_rows])
        cols = np.concatenate([self.entry_col[keep], dead_rows // n_a])
        order = np.lexsort((cols, rows))
        ones = np.ones(dead_rows.size)

        @overload
        def entries(values: np.ndarray, pins: np.ndarray) -> np.ndarray: ...
        @overload
        def entries(values: np.ndarray | None, pins: np.ndarray) -> np.ndarray | None: ...
        def entries(values: np.ndarray | None, pins: np.ndarray) -> np.ndarray | None:
            return None if values is None else np.concatenate([values[keep], pins])[order]

        pair_dead = np.isin(self.pair_row, dead_rows)

        @overload
        def zero_dead(arr: np.ndarray) -> np.ndarray: ...
        @overload
        def zero_dead(arr: np.ndarray | None) -> np.ndarray | None: ...
        def zero_dead(arr: np.ndarray | None) -> np.ndarray | None:
            return None if arr is None else np.where(pair_dead, 0.0, arr)

        return BoxTable(
            self.n_states, n_a, self.groups, 1, rows[order], cols[order],
            entries(self.entry_lower, ones), entries(self.entry_upper, ones),
            entries(self.entry_estimate, ones), self.pair_row, self.pair_group,
            zero_dead(self.pair_lower), zero_dead(self.pair_upper), self.pair_mass,
            zero_dead(self.pair_estimate))

    # -- the tightening ------------------------------------------------------------------

    def tightened(self, phi: np.ndarray, block_mass: np.ndarray,
                  terminal: np.ndarray) -> BoxTable:
        """The bounding box of Ξ ∩ {block sums = P̄} (``ConfidenceSet.within_abstraction``).

        ``phi`` (S,) the abstraction, ``block_mass`` (S̄, A, S̄) = P̄, ``terminal`` (S,) the
        rows left pinned. One block in, one rest box per (row, abstract block) out: for the
        blocks P̄ gives mass and those holding a listed successor; every other block of the
        row is [0, 0] (its mass is 0). Same arithmetic per successor as the dense
        computation, with Σ_b over a block's rest successors as (count × rest bound).
        """
        if self.tight or self.n_groups != 1:
            raise ValueError("only a set with one block (not yet tightened) is tightened")
        n_s, n_a, n_rows = self.n_states, self.n_actions, self.n_rows
        phi = np.asarray(phi, dtype=np.int64)
        n_abstract = block_mass.shape[-1]
        sizes = np.bincount(phi, minlength=n_abstract)
        row_state = np.arange(n_rows) // n_a
        live_row = ~np.asarray(terminal, dtype=bool)[row_state]
        rest_l, rest_u = np.zeros(n_rows), np.zeros(n_rows)
        rest_l[self.pair_row], rest_u[self.pair_row] = self.pair_lower, self.pair_upper
        # Candidate pairs: the blocks P̄ reaches from a live row, and those of its entries.
        flat_bar = np.asarray(block_mass, dtype=np.float64).reshape(-1, n_abstract)
        bar_row, bar_block = np.nonzero(flat_bar)
        per_abstract = np.bincount(bar_row, minlength=flat_bar.shape[0])
        bar_start = np.concatenate(([0], np.cumsum(per_abstract)))
        abstract_row = phi[row_state] * n_a + np.arange(n_rows) % n_a
        reach = per_abstract[abstract_row] * live_row
        cand_row = np.repeat(np.arange(n_rows), reach)
        cand_block = bar_block[concat_ranges(bar_start[abstract_row], reach)]
        entry_block = phi[self.entry_col]
        keys = np.unique(np.concatenate([cand_row * n_abstract + cand_block,
                                         self.entry_row * n_abstract + entry_block]))
        pair_row, pair_block = keys // n_abstract, keys % n_abstract
        mass = flat_bar[abstract_row[pair_row], pair_block]
        entry_pair = np.searchsorted(keys, self.entry_row * n_abstract + entry_block)
        n_pairs = keys.size
        listed = np.bincount(entry_pair, minlength=n_pairs)
        n_rest = sizes[pair_block] - listed
        lo_e, up_e = self.entry_lower, self.entry_upper
        lo_r, up_r = rest_l[pair_row], rest_u[pair_row]
        sum_lower = float_bincount(entry_pair, lo_e, n_pairs) + lo_r * n_rest
        sum_upper = float_bincount(entry_pair, up_e, n_pairs) + up_r * n_rest
        live = live_row[pair_row]
        broken = live & ((sum_lower > mass + BOX_ATOL) | (sum_upper < mass - BOX_ATOL))
        if broken.any():  # the data contradict P̄ there: keep only the block's sum
            e_broken = broken[entry_pair]
            lo_e, up_e = np.where(e_broken, 0.0, lo_e), np.where(e_broken, 1.0, up_e)
            lo_r, up_r = np.where(broken, 0.0, lo_r), np.where(broken, 1.0, up_r)
            sum_lower = np.where(broken, 0.0, sum_lower)
            sum_upper = np.where(broken, sizes[pair_block].astype(np.float64), sum_upper)

        def tighten(lo, up, m, s_lo, s_up):
            # upper' = min(upper, m_b − (Σ_b lower − lower)), lower' = max(lower, m_b −
            # (Σ_b upper − upper)), both clipped to [0, 1]; lower' <= upper' up to rounding.
            new_up = np.clip(np.minimum(up, m - (s_lo - lo)), 0.0, 1.0)
            new_lo = np.clip(np.maximum(lo, m - (s_up - up)), 0.0, 1.0)
            return np.minimum(new_lo, new_up), new_up

        e_lo, e_up = tighten(lo_e, up_e, mass[entry_pair], sum_lower[entry_pair],
                             sum_upper[entry_pair])
        p_lo, p_up = tighten(lo_r, up_r, mass, sum_lower, sum_upper)
        dead = ~live_row[self.entry_row]  # pinned rows stay as they are
        e_lo[dead], e_up[dead] = self.entry_lower[dead], self.entry_upper[dead]
        p_lo[~live], p_up[~live] = rest_l[pair_row][~live], rest_u[pair_row][~live]
        return BoxTable(n_s, n_a, phi, n_abstract, self.entry_row, self.entry_col, e_lo, e_up,
                        None, pair_row, pair_block, p_lo, p_up, mass, None, tight=True)


def csr_rows(matrix: sp.spmatrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, column, value) of the stored entries of a CSR matrix, sorted by (row, column)."""
    csr = sp.csr_matrix(matrix)
    csr.sum_duplicates()
    csr.sort_indices()
    rows = np.repeat(np.arange(csr.shape[0]), np.diff(csr.indptr))
    return rows, csr.indices.astype(np.int64), csr.data

"""The greedy fill's kernels: masses at fill positions, and the pairs with explicit successors.

A fill gives a (row, block) pair's mass to its successors in the fill order. The rest
successors (those sharing the pair's rest box) take it in *runs* of equal room: :class:`_Flat`
lists the masses at fill positions one by one (long runs by prefix sums), :class:`_Padded`
holds short runs as a table, and :class:`_Explicit` fills the pairs with listed successors
for one order. :class:`~safe_shield.intervals.fill.SparseBoxes` assembles them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .blocks import concat_ranges, float_bincount

#: Runs of rest successors up to this long are summed from a padded (pair, run, position)
#: table; with longer runs the positions are listed one by one.
PAD_RUN = 8

#: Longest run of rest successors whose values are summed term by term; longer runs (rare:
#: a tiny rest room against a large remaining mass) use prefix sums (:class:`_Flat`).
LONG_RUN = 64


def _clip(x: np.ndarray, low: np.ndarray | float, high: np.ndarray | float) -> np.ndarray:
    """``np.clip`` for low <= high, without its overhead on small arrays."""
    return np.minimum(np.maximum(x, low), high)


def _floor_ratio(left: np.ndarray, room: np.ndarray) -> np.ndarray:
    """⌊left / room⌋ where room > 0, else 0: how many successors of that room ``left`` fills."""
    positive = room > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(positive, np.floor(left / np.where(positive, room, 1.0)), 0.0)


def _scaled(weight: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``weight`` (m,) times the rows of ``x`` (m,) or (m, k)."""
    return weight * x if x.ndim == 1 else weight[:, None] * x


def _add_rows(out: np.ndarray, rows: np.ndarray, terms: np.ndarray) -> None:
    """``out[rows] += terms`` with repeated rows summed; ``out`` (N,) or (N, k)."""
    if not rows.size:
        return
    if out.ndim == 1:
        out += float_bincount(rows, terms, out.shape[0])
        return
    for j in range(out.shape[1]):  # bincount takes one column of weights at a time
        out[:, j] += float_bincount(rows, terms[:, j], out.shape[0])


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
        pos = concat_ranges(start[short], counts)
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
        out = float_bincount(self.pos, self.weight * pair_weight[self.pair], n + 1)
        if self.long_pair.size:
            flow = self.long_weight * pair_weight[self.long_pair]
            out += np.cumsum(float_bincount(self.long_start, flow, n + 1)
                             - float_bincount(self.long_stop, flow, n + 1))
        return out[:n]

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every (pair, position, weight), the long runs spelled out."""
        counts = self.long_stop - self.long_start
        pos = concat_ranges(self.long_start, counts)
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
        return float_bincount(self.pos.ravel(),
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

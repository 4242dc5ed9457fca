"""What was observed and how it becomes the confidence set Ξ: :class:`TransitionCounts` and its
saved form.

The presets, their exact constants and sources are in ``docs/design.md §4``.

:class:`TransitionCounts` accumulates what was observed (incrementally, saved atomically) and
builds Ξ from it (:meth:`TransitionCounts.confidence_set`, a
:class:`~safe_shield.confidence.ConfidenceSet` stored by its support).
"""

from __future__ import annotations

import io
import math
import os
from typing import Any

import numpy as np
import scipy.sparse as sp

from ._io import read_sealed, write_sealed
from ._validation import as_array, as_bool_array, check_nonnegative, check_positive_int
from .bounds import kl_support_boxes
from .confidence import ConfidenceSet
from .config import DEFAULT_CONFIDENCE, ConfidenceConfig, Preset
from .errors import DamagedFileError, InvalidModelError, InvalidTransitionError
from .intervals import BoxTable, csr_rows

__all__ = ["TransitionCounts", "count_entries"]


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
        np.savez(buffer, **self.state_dict())  # type: ignore[arg-type]  # stub: **kwds vs allow_pickle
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


def count_entries(value: Any, n_s: int,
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
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidModelError(f"`counts`{list(idx)} = {arr[idx]} is not an integer")
    check_nonnegative("counts", arr)
    return arr.astype(np.int64)


def _first_set(*ranges: tuple[float, float] | None) -> tuple[float, float]:
    """The first range that is not None, else (0, 1)."""
    return next((r for r in ranges if r is not None), (0.0, 1.0))

"""Confidence sets Ξ over transition models: per-(s, a) boxes built from counts (DESIGN §4).

:class:`TransitionCounts` accumulates what was observed (incrementally, saved atomically);
:class:`ConfidenceSet` is the box ``lower <= P(·|s,a) <= upper`` with the point estimate P̂ and
the optimistic reward and cost the planners use (paper §2.3, LP2 and LP4).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from ._io import atomic_savez
from ._validation import PROBABILITY_ATOL, as_array, check_distributions
from .errors import InvalidModelError

__all__ = ["PRESETS", "ConfidenceSet", "TransitionCounts"]

#: Names accepted by :meth:`TransitionCounts.confidence_set`.
PRESETS = ("paper", "bernstein")


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _first(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0])


def fill_box(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """A distribution in each box: start at ``lower``, then fill successors in index order.

    (The certifier's greedy maximiser of ``p · V`` is the same fill in decreasing V order,
    done in place inside :func:`~safe_shield.certify.robust_cost`.)
    """
    room = upper - lower
    remaining = 1.0 - lower.sum(axis=-1, keepdims=True)
    before = np.cumsum(room, axis=-1) - room
    return lower + np.clip(remaining - before, 0.0, room)


@dataclass(frozen=True, eq=False)
class ConfidenceSet:
    """A rectangular set Ξ of transition models: ``lower[s,a,s'] <= P(s'|s,a) <= upper[s,a,s']``.

    - ``lower``, ``upper`` (S, A, S) in [0, 1], every box must contain a distribution
      (``Σ lower <= 1 <= Σ upper``);
    - ``estimate`` (S, A, S): the point estimate P̂, a distribution inside the box;
    - ``reward`` (S, A): optimistic reward R̂ + e^R (LP2, LP4 objective);
    - ``cost`` (S, A): optimistic cost Ĉ − e^C (LP2's C6);
    - ``terminal`` (S,): states known to be absorbing; their boxes are pinned to a self-loop.

    Arrays are copied and read-only; inputs are never mutated.
    """

    lower: np.ndarray
    upper: np.ndarray
    estimate: np.ndarray = field(default=None)  # type: ignore[assignment]
    reward: np.ndarray = field(default=None)  # type: ignore[assignment]
    cost: np.ndarray = field(default=None)  # type: ignore[assignment]
    terminal: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        lo = np.asarray(self.lower)
        if lo.ndim != 3 or lo.shape[0] != lo.shape[2]:
            raise InvalidModelError(f"`lower` must have shape (S, A, S), got {lo.shape}")
        n_s, n_a = lo.shape[:2]
        lo = as_array("lower", lo, (n_s, n_a, n_s))
        hi = as_array("upper", self.upper, (n_s, n_a, n_s))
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
        term = (np.zeros(n_s, dtype=bool) if self.terminal is None
                else np.array(self.terminal, dtype=bool, copy=True))
        if term.shape != (n_s,):
            raise InvalidModelError(f"`terminal` must have shape ({n_s},), got {term.shape}")
        absorbing = np.flatnonzero(term)
        for arr in (lo, hi):
            arr[absorbing] = 0.0
            arr[absorbing, :, absorbing] = 1.0
        sum_lo, sum_hi = lo.sum(axis=-1), hi.sum(axis=-1)
        bad = (sum_lo > 1 + PROBABILITY_ATOL) | (sum_hi < 1 - PROBABILITY_ATOL)
        if bad.any():
            idx = _first(bad)
            raise InvalidModelError(
                f"box (s, a) = {tuple(idx)} holds no distribution: Σ lower = {sum_lo[idx]:.6g}, "
                f"Σ upper = {sum_hi[idx]:.6g} (need Σ lower <= 1 <= Σ upper)"
            )
        if self.estimate is None:
            est = fill_box(lo, hi)
        else:
            est = as_array("estimate", self.estimate, (n_s, n_a, n_s))
            est[absorbing] = lo[absorbing]
            check_distributions("estimate", est)
            bad = (est < lo - PROBABILITY_ATOL) | (est > hi + PROBABILITY_ATOL)
            if bad.any():
                idx = _first(bad)
                raise InvalidModelError(
                    f"`estimate`{list(idx)} = {est[idx]} lies outside its box "
                    f"[{lo[idx]}, {hi[idx]}]"
                )
        reward = np.zeros((n_s, n_a)) if self.reward is None else as_array(
            "reward", self.reward, (n_s, n_a))
        cost = np.zeros((n_s, n_a)) if self.cost is None else as_array(
            "cost", self.cost, (n_s, n_a))
        reward[absorbing] = 0.0
        cost[absorbing] = 0.0
        for name, arr in (("lower", lo), ("upper", hi), ("estimate", est), ("reward", reward),
                          ("cost", cost), ("terminal", term)):
            object.__setattr__(self, name, _readonly(arr))

    @property
    def n_states(self) -> int:
        """Number of ground states S."""
        return self.lower.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return self.lower.shape[1]

    @classmethod
    def point(cls, transitions: np.ndarray, **kwargs: object) -> ConfidenceSet:
        """The set holding exactly one model (``lower = upper = transitions``)."""
        return cls(transitions, transitions, estimate=transitions, **kwargs)  # type: ignore[arg-type]

    def within_abstraction(self, model) -> ConfidenceSet:
        """The boxes to intersect with the known block sums Σ_{s' ∈ φ⁻¹(b)} P(s'|s,a) = P̄(b|φ(s),a).

        The true model meets these sums exactly (Def. 3.1), so the intersection still holds it
        and stays rectangular in (s, a). Where a box cannot meet a block's sum (the data
        disagree with the known model) that block keeps only its sum: bounds [0, 1]. The sums
        themselves are imposed by the certifier (``worst_case_cost(..., tighten=True)``).
        """
        lower, upper = np.array(self.lower), np.array(self.upper)
        mass = model.transitions[model.phi]  # (S, A, S̄)
        onehot = np.eye(model.n_abstract)[model.phi]  # (S, S̄)
        broken = (lower @ onehot > mass + 1e-12) | (upper @ onehot < mass - 1e-12)
        loose = broken[:, :, model.phi]  # (S, A, S): successor's block is broken
        lower[loose], upper[loose] = 0.0, 1.0
        return ConfidenceSet(lower, upper, reward=self.reward, cost=self.cost,
                             terminal=self.terminal)

    def contains(self, transitions: np.ndarray, atol: float = 1e-12) -> bool:
        """Whether the transition model ``transitions`` (S, A, S) lies in Ξ."""
        p = np.asarray(transitions)
        live = ~self.terminal
        return bool(np.all(p[live] >= self.lower[live] - atol)
                    and np.all(p[live] <= self.upper[live] + atol))


@dataclass
class TransitionCounts:
    """Counts ``n(s, a, s')`` with reward and cost sums, updated one transition at a time.

    ``terminal[s]`` marks states the environment reported as terminal on entry.
    """

    n_states: int
    n_actions: int
    counts: np.ndarray = field(default=None)  # type: ignore[assignment]
    reward_sum: np.ndarray = field(default=None)  # type: ignore[assignment]
    cost_sum: np.ndarray = field(default=None)  # type: ignore[assignment]
    terminal: np.ndarray = field(default=None)  # type: ignore[assignment]
    episodes: int = 0

    def __post_init__(self) -> None:
        n_s, n_a = self.n_states, self.n_actions
        if self.counts is None:
            self.counts = np.zeros((n_s, n_a, n_s), dtype=np.int64)
        if self.reward_sum is None:
            self.reward_sum = np.zeros((n_s, n_a))
        if self.cost_sum is None:
            self.cost_sum = np.zeros((n_s, n_a))
        if self.terminal is None:
            self.terminal = np.zeros(n_s, dtype=bool)
        if self.counts.shape != (n_s, n_a, n_s):
            raise InvalidModelError(
                f"`counts` must have shape {(n_s, n_a, n_s)}, got {self.counts.shape}"
            )

    @property
    def visits(self) -> np.ndarray:
        """``n(s, a)`` (S, A)."""
        return self.counts.sum(axis=-1)

    def update(self, state: int, action: int, reward: float, cost: float, next_state: int,
               terminated: bool = False) -> None:
        """Record one observed transition."""
        self.counts[state, action, next_state] += 1
        self.reward_sum[state, action] += reward
        self.cost_sum[state, action] += cost
        if terminated:
            self.terminal[next_state] = True

    def end_episode(self) -> None:
        """Count one finished episode (used by the ``"bernstein"`` preset's log term)."""
        self.episodes += 1

    def confidence_set(
        self,
        preset: str = "paper",
        *,
        reward_range: tuple[float, float] = (0.0, 1.0),
        cost_range: tuple[float, float] = (0.0, 1.0),
        delta: float = 0.05,
        horizon: int | None = None,
        episodes: int | None = None,
    ) -> ConfidenceSet:
        """The confidence set Ξ for these counts (DESIGN §4).

        ``"paper"`` (the widths the paper's experiments used):
        ``e^P = sqrt(P̂(1−P̂)/n) + 1/n``, ``e^R = (r_max − r_min)/n``.

        ``"bernstein"`` (holds w.p. 1 − δ; empirical-Bernstein form used by Efroni et al. 2020
        and DOPE, Bura et al. 2022): ``e^P = 2 sqrt(L P̂(1−P̂)/n) + 14 L/(3n)`` with
        ``L = log(6 S² H K/δ)``, and Hoeffding ``e^R = (r_max − r_min) sqrt(L/(2n))``;
        needs ``horizon`` and ``episodes`` (K, the planned number of episodes).

        Unvisited pairs get the box [0, 1], reward r_max and cost c_min. Widths scale with the
        reward and cost spans, as the paper does for rewards outside [0, 1] (§5).
        """
        if preset not in PRESETS:
            raise ValueError(f"unknown confidence preset {preset!r}; choose from {PRESETS}")
        r_min, r_max = map(float, reward_range)
        c_min, c_max = map(float, cost_range)
        if r_min > r_max or c_min > c_max:
            raise InvalidModelError(
                f"ranges must be (min, max): reward_range={reward_range}, cost_range={cost_range}"
            )
        n = self.visits.astype(np.float64)
        visited = n > 0
        n_safe = np.maximum(n, 1.0)[..., None]
        p_hat = np.where(visited[..., None], self.counts / n_safe,
                         1.0 / self.n_states)
        spread = p_hat * (1.0 - p_hat)
        if preset == "paper":
            e_p = np.sqrt(spread / n_safe) + 1.0 / n_safe
            e_stat = 1.0 / n_safe[..., 0]
        else:
            if horizon is None or episodes is None:
                raise InvalidModelError("preset 'bernstein' needs `horizon=` and `episodes=`")
            if not 0 < delta < 1:
                raise InvalidModelError(f"`delta` must lie in (0, 1), got {delta}")
            log_term = math.log(6 * self.n_states**2 * horizon * max(episodes, 1) / delta)
            e_p = 2.0 * np.sqrt(log_term * spread / n_safe) + 14.0 * log_term / (3.0 * n_safe)
            e_stat = np.sqrt(log_term / (2.0 * n_safe[..., 0]))
        lower = np.where(visited[..., None], np.clip(p_hat - e_p, 0.0, 1.0), 0.0)
        upper = np.where(visited[..., None], np.clip(p_hat + e_p, 0.0, 1.0), 1.0)
        mean_r = self.reward_sum / np.maximum(n, 1.0)
        mean_c = self.cost_sum / np.maximum(n, 1.0)
        reward = np.where(visited, np.minimum(mean_r + (r_max - r_min) * e_stat, r_max), r_max)
        cost = np.where(visited, np.maximum(mean_c - (c_max - c_min) * e_stat, c_min), c_min)
        return ConfidenceSet(lower, upper, estimate=p_hat, reward=reward, cost=cost,
                             terminal=self.terminal)

    def state_dict(self) -> dict[str, np.ndarray]:
        """Arrays that :meth:`from_state_dict` restores exactly."""
        return {
            "counts": self.counts.copy(), "reward_sum": self.reward_sum.copy(),
            "cost_sum": self.cost_sum.copy(), "terminal": self.terminal.copy(),
            "episodes": np.array(self.episodes),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray]) -> TransitionCounts:
        """Rebuild counts saved by :meth:`state_dict`."""
        counts = np.array(state["counts"], dtype=np.int64)
        n_s, n_a = counts.shape[:2]
        return cls(n_s, n_a, counts, np.array(state["reward_sum"], dtype=np.float64),
                   np.array(state["cost_sum"], dtype=np.float64),
                   np.array(state["terminal"], dtype=bool), int(state["episodes"]))

    def save(self, path: str | os.PathLike) -> None:
        """Write the counts to ``path`` (.npz) atomically: a crash never leaves half a file."""
        atomic_savez(path, **self.state_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> TransitionCounts:
        """Read counts written by :meth:`save`."""
        with np.load(path) as data:
            return cls.from_state_dict(dict(data))

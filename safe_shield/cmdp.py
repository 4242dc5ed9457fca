"""The finite-horizon tabular CMDP (``docs/design.md §1``) and its constructors."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from ._validation import (
    as_array,
    as_bool_array,
    as_real_array,
    check_cost_bound,
    check_distributions,
    check_nonnegative,
    check_positive_int,
    normalised,
)
from .errors import InvalidModelError
from .tolerances import PROBABILITY_ATOL, cost_scale, cost_slack

__all__ = ["TabularCMDP"]

CostFunction = Callable[[int, int, int], float]


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _sparse_transitions(transitions: sp.spmatrix,
                        rewards: npt.ArrayLike) -> tuple[sp.csr_matrix, int, int]:
    """A sparse (S·A, S) model validated and renormalised like a dense one: (P, S, A).

    A is read off ``rewards`` (S, A); each error names the offending (s, a, s') and value.
    """
    n_rows, n_s = transitions.shape
    n_a = np.shape(rewards)[1] if np.ndim(rewards) == 2 else 0
    if n_s == 0 or n_a == 0 or n_rows != n_s * n_a:
        raise InvalidModelError(
            f"sparse `transitions` must have shape (S·A, S) with S, A >= 1 and A from "
            f"`rewards` (S, A) = {np.shape(rewards)}, got {transitions.shape}")
    matrix = sp.csr_matrix(transitions, dtype=np.float64, copy=True)
    matrix.sum_duplicates()
    matrix.sort_indices()
    rows = np.repeat(np.arange(n_rows), np.diff(matrix.indptr))

    def where(i: int) -> list[int]:
        s, a = divmod(int(rows[i]), n_a)
        return [s, a, int(matrix.indices[i])]

    data = matrix.data
    bad = ~np.isfinite(data)
    if bad.any():
        i = int(np.argmax(bad))
        raise InvalidModelError(f"`transitions`{where(i)} is not finite: {float(data[i])}")
    bad = data < 0
    if bad.any():
        i = int(np.argmax(bad))
        raise InvalidModelError(f"`transitions`{where(i)} is negative: {float(data[i])}")
    sums = np.asarray(matrix.sum(axis=1)).ravel()
    bad = np.abs(sums - 1.0) > PROBABILITY_ATOL
    if bad.any():
        s, a = divmod(int(np.argmax(bad)), n_a)
        raise InvalidModelError(
            f"`transitions`[{s}, {a}] sums to {float(sums[s * n_a + a])!r}, not 1 "
            f"(tolerance {PROBABILITY_ATOL})")
    # Renormalised as a dense model is (``normalised``): rows summing to exactly 1 unchanged.
    scale = np.where(sums == 1.0, 1.0, sums)
    matrix.data = data / scale[rows]
    matrix.eliminate_zeros()
    return matrix, n_s, n_a


class TabularCMDP:
    """A finite-horizon constrained MDP ⟨S, A, P, R, μ, C, ĉ⟩ with horizon H (paper §2.1).

    Arrays (copied, validated and made read-only at construction):

    - ``transitions`` (S, A, S): ``P(s' | s, a)``, rows sum to 1 (within PROBABILITY_ATOL;
      stored renormalised); or a scipy.sparse matrix of shape (S·A, S), row s·A + a, which
      is kept sparse (:attr:`transition_matrix`; ``transitions`` is then a dense view built
      on first access, S²·A floats, for small models only);
    - ``rewards`` (S, A): expected reward, any finite value;
    - ``costs`` (S, A): expected cost, non-negative;
    - ``initial`` (S,): the initial distribution μ (stored renormalised, as P);
    - ``terminal`` (S,) bool: absorbing states with zero reward and cost.

    The constraint is ``E[Σ_{t<H} C_t] <= cost_bound``.

    >>> import numpy as np
    >>> m = TabularCMDP(np.ones((1, 1, 1)), np.zeros((1, 1)), np.ones((1, 1)), [1.0], 2, 3.0)
    >>> m.n_states, m.n_actions
    (1, 1)
    """

    transitions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    initial: np.ndarray
    horizon: int
    cost_bound: float
    terminal: np.ndarray

    def __init__(self, transitions: np.ndarray | sp.spmatrix, rewards: np.ndarray,
                 costs: np.ndarray, initial: np.ndarray, horizon: int, cost_bound: float,
                 terminal: np.ndarray | None = None) -> None:
        if sp.issparse(transitions):
            matrix, n_s, n_a = _sparse_transitions(transitions, rewards)
            p = None
        else:
            p = as_real_array("transitions", transitions, expected="(S, A, S)")
            if p.ndim != 3 or p.shape[0] != p.shape[2] or p.shape[0] == 0 or p.shape[1] == 0:
                raise InvalidModelError(
                    f"`transitions` must have shape (S, A, S) with S, A >= 1, got {p.shape}"
                )
            n_s, n_a = p.shape[0], p.shape[1]
            p = as_array("transitions", p, (n_s, n_a, n_s))
            check_distributions("transitions", p)
            # One probability tolerance: rows within PROBABILITY_ATOL of 1 are distributions up
            # to rounding and are stored renormalised, so that every later comparison of rows
            # (block sums in AbstractSafetyModel.from_cmdp, evaluation) sees exact
            # distributions.
            p = normalised(p)
            matrix = None
        r = as_array("rewards", rewards, (n_s, n_a))
        c = as_array("costs", costs, (n_s, n_a))
        check_nonnegative("costs", c)
        mu = as_array("initial", initial, (n_s,))
        check_distributions("initial", mu)
        mu = normalised(mu)
        horizon = check_positive_int("horizon", horizon)
        bound = check_cost_bound(cost_bound)
        if terminal is None:
            term = np.zeros(n_s, dtype=bool)
        else:
            term = as_bool_array("terminal", terminal, (n_s,))
        dead = np.flatnonzero(term)
        if dead.size:
            if p is not None:
                stay = p[dead, :, dead]  # (T, A)
            else:
                rows = (dead[:, None] * n_a + np.arange(n_a)).ravel()
                stay = np.asarray(matrix[rows, np.repeat(dead, n_a)]).reshape(dead.size, n_a)
            bad = np.abs(stay - 1.0) > PROBABILITY_ATOL
            if bad.any():
                s = int(dead[np.argwhere(bad)[0][0]])
                raise InvalidModelError(f"terminal state {s} is not absorbing: P[{s}, :, {s}] != 1")
            for t in dead:
                if np.any(r[t] != 0) or np.any(c[t] != 0):
                    raise InvalidModelError(f"terminal state {t} must have zero reward and cost")
        set_ = object.__setattr__
        set_(self, "_matrix", matrix)
        if p is not None:
            set_(self, "transitions", _readonly(p))
        for name, value in [("rewards", r), ("costs", c), ("initial", mu), ("terminal", term)]:
            set_(self, name, _readonly(value))
        set_(self, "horizon", horizon)
        set_(self, "cost_bound", bound)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"TabularCMDP is immutable: cannot set {name!r} (use replace)")

    def __getattr__(self, name: str) -> np.ndarray:
        # Only reached for an attribute not set: the dense view of sparse transitions.
        if name != "transitions" or self.__dict__.get("_matrix") is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        n_s, n_a = self.rewards.shape
        dense = self.__dict__["_matrix"].toarray().reshape(n_s, n_a, n_s)
        object.__setattr__(self, "transitions", _readonly(dense))
        return self.__dict__["transitions"]

    @property
    def is_sparse(self) -> bool:
        """Whether the transitions are stored as an (S·A, S) sparse matrix."""
        return self.__dict__["_matrix"] is not None

    @property
    def transition_matrix(self) -> sp.csr_matrix:
        """P as an (S·A, S) CSR matrix, row s·A + a (built once from a dense model)."""
        matrix = self.__dict__["_matrix"]
        if matrix is None:
            matrix = self.__dict__.get("_csr")
            if matrix is None:
                n_s, n_a = self.rewards.shape
                matrix = sp.csr_matrix(self.transitions.reshape(n_s * n_a, n_s))
                object.__setattr__(self, "_csr", matrix)
        return matrix

    @property
    def n_states(self) -> int:
        """Number of states S."""
        return self.rewards.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return self.rewards.shape[1]

    @property
    def cost_scale(self) -> float:
        """H·max C̄: the largest expected cost an episode can have."""
        return cost_scale(self.horizon, self.costs)

    @property
    def cost_slack(self) -> float:
        """How far above ĉ an exact cost may be and still meet it (:func:`cost_slack`)."""
        return cost_slack(self.cost_bound, self.cost_scale)

    @property
    def reward_range(self) -> tuple[float, float]:
        """``(r_min, r_max)`` over non-terminal state-action pairs."""
        live = self.rewards[~self.terminal]
        if live.size == 0:
            return 0.0, 0.0
        return float(live.min()), float(live.max())

    def replace(self, **changes: object) -> TabularCMDP:
        """A validated copy with some fields changed (e.g. ``cost_bound``)."""
        fields = dict(
            transitions=self.transition_matrix if self.is_sparse else self.transitions,
            rewards=self.rewards, costs=self.costs,
            initial=self.initial, horizon=self.horizon, cost_bound=self.cost_bound,
            terminal=self.terminal,
        )
        unknown = set(changes) - set(fields)
        if unknown:
            raise TypeError(f"unknown TabularCMDP fields: {sorted(unknown)}")
        fields.update(changes)
        return TabularCMDP(**fields)  # type: ignore[arg-type]

    @classmethod
    def from_env(
        cls,
        env: object,
        cost: np.ndarray | CostFunction,
        *,
        cost_bound: float,
        horizon: int | None = None,
        initial: np.ndarray | None = None,
    ) -> TabularCMDP:
        """Read a toy-text transition table ``env.unwrapped.P`` into a TabularCMDP.

        ``P[s][a]`` is a list of ``(prob, next_state, reward, terminated)`` as in gymnasium's
        FrozenLake, CliffWalking and Taxi. ``cost`` is an (S, A) array or a function
        ``cost(s, a, s_next)``; both are expected over ``s_next``. A state entered with
        ``terminated=True`` becomes terminal (absorbing, zero reward and cost), since the
        episode ends there. ``horizon`` defaults to the env's TimeLimit; ``initial`` to
        ``env.unwrapped.initial_state_distrib``.
        """
        unwrapped = getattr(env, "unwrapped", env)
        table = getattr(unwrapped, "P", None)
        if not isinstance(table, dict):
            raise InvalidModelError(
                f"{type(unwrapped).__name__} exposes no toy-text transition table `P`"
            )
        n_s = len(table)
        n_a = len(table[0])
        p = np.zeros((n_s, n_a, n_s))
        r = np.zeros((n_s, n_a))
        c = np.zeros((n_s, n_a))
        term = np.zeros(n_s, dtype=bool)
        cost_table = None if callable(cost) else as_array("cost", cost, (n_s, n_a))
        for s in range(n_s):
            for a in range(n_a):
                for prob, s_next, reward, done in table[s][a]:
                    s_next = int(s_next)
                    p[s, a, s_next] += prob
                    r[s, a] += prob * reward
                    if cost_table is None:
                        c[s, a] += prob * float(cost(s, a, s_next))  # type: ignore[operator]
                    if done:
                        term[s_next] = True
        if cost_table is not None:
            c = cost_table
        check_nonnegative("cost", c)
        # gymnasium ends the episode on entering a terminal state, so its own row in P is
        # never used; make it absorbing with zero reward and cost (``docs/design.md §1``).
        absorbing = np.flatnonzero(term)
        p[absorbing] = 0.0
        p[absorbing, :, absorbing] = 1.0
        r[term] = 0.0
        c[term] = 0.0
        if horizon is None:
            spec = getattr(env, "spec", None)
            horizon = getattr(spec, "max_episode_steps", None)
            if horizon is None:
                raise InvalidModelError(
                    "the env has no TimeLimit (spec.max_episode_steps): pass `horizon=`"
                )
        if initial is None:
            initial = getattr(unwrapped, "initial_state_distrib", None)
            if initial is None:
                raise InvalidModelError(
                    "the env has no `initial_state_distrib`: pass `initial=`"
                )
        return cls(p, r, c, initial, horizon, cost_bound, term)

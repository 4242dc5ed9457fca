"""Exact expected return and cost of a policy by backward recursion (``docs/design.md §1``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cmdp import TabularCMDP
from .policy import as_time_dependent

__all__ = ["Evaluation", "EvaluationCache", "evaluate", "min_expected_cost"]


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Exact expected return ``value`` and expected cost ``cost`` from the initial distribution.

    ``state_values`` and ``state_costs`` have shape (H + 1, S): the same quantities from each
    state at each time step (row H is zero).
    """

    value: float
    cost: float
    state_values: np.ndarray
    state_costs: np.ndarray


def evaluate(cmdp: TabularCMDP, policy: np.ndarray) -> Evaluation:
    """Expected return and cost over the horizon of ``policy`` ((H, S, A) or (S, A)) on ``cmdp``.

    >>> import numpy as np
    >>> m = TabularCMDP(np.ones((1, 1, 1)), [[2.0]], [[1.0]], [1.0], horizon=3, cost_bound=3)
    >>> e = evaluate(m, np.ones((1, 1)))
    >>> float(e.value), float(e.cost)
    (6.0, 3.0)
    """
    pi = as_time_dependent(policy, cmdp.horizon, cmdp.n_states, cmdp.n_actions)
    h, n_s = cmdp.horizon, cmdp.n_states
    # Stack reward and cost so one recursion computes both: shape (2, H+1, S).
    values = np.zeros((2, h + 1, n_s))
    signal = np.stack([cmdp.rewards, cmdp.costs])  # (2, S, A)
    n_a = cmdp.n_actions
    for t in range(h - 1, -1, -1):
        if cmdp.is_sparse:  # (S·A, S) @ (S, 2): no dense model is built
            ahead = (cmdp.transition_matrix @ values[:, t + 1].T).T.reshape(2, n_s, n_a)
        else:
            ahead = np.einsum("sak,ck->csa", cmdp.transitions, values[:, t + 1])
        q = signal + ahead
        values[:, t] = np.einsum("sa,csa->cs", pi[t], q)
    total = values[:, 0] @ cmdp.initial
    return Evaluation(float(total[0]), float(total[1]), values[0], values[1])


class EvaluationCache:
    """:func:`evaluate` on one CMDP, remembered per policy array.

    A learner executes the same table for every episode between two re-plans (and a shield's
    π_A for many), so an experiment evaluates far fewer distinct policies than episodes. A
    hit needs the same array object with the same contents as when it was evaluated (a copy
    is kept), so a table changed in place is evaluated again.
    """

    def __init__(self, cmdp: TabularCMDP) -> None:
        self.cmdp = cmdp
        self._seen: dict[int, tuple[np.ndarray, np.ndarray, float, float]] = {}

    def __call__(self, policy: np.ndarray) -> tuple[float, float]:
        """The exact (expected cost, expected return) of ``policy``."""
        hit = self._seen.get(id(policy))
        if hit is None or hit[0] is not policy or not np.array_equal(hit[1], policy):
            exact = evaluate(self.cmdp, policy)
            # The array itself is kept too, so that its id is not reused by another.
            hit = (policy, np.array(policy, copy=True), float(exact.cost), float(exact.value))
            self._seen[id(policy)] = hit
        return hit[2], hit[3]


def min_expected_cost(cmdp: TabularCMDP) -> float:
    """The minimum expected cost any policy achieves (deterministic dynamic programming)."""
    v = np.zeros(cmdp.n_states)
    for _ in range(cmdp.horizon):
        if cmdp.is_sparse:
            ahead = (cmdp.transition_matrix @ v).reshape(cmdp.n_states, cmdp.n_actions)
        else:
            ahead = cmdp.transitions @ v
        v = (cmdp.costs + ahead).min(axis=1)
    return float(cmdp.initial @ v)

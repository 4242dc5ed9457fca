"""Optimal policies of known CMDPs (LP1) with an exactly respected cost bound.

The exactness rule (``docs/design.md §7``): an LP solver meets its constraints only to its own
tolerance, so every policy returned here is re-evaluated exactly by recursion and accepted only
when that exact cost is <= ĉ + :func:`~safe_shield.tolerances.cost_slack`.

Also here: π_A without any data, the abstract model's own LP1
(:func:`least_cost_abstract_policy`), so that the abstract model itself needs no LP layer.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ._validation import as_array
from .abstraction import AbstractSafetyModel
from .cmdp import TabularCMDP
from .dp import solve_lp1_dp
from .errors import InfeasibleBoundError, SolverError
from .evaluation import evaluate, min_expected_cost
from .lp import lp1
from .lp.status import SolverStatus
from .policy import occupancy_to_policy
from .tolerances import cost_slack

__all__ = ["Solution", "least_cost_abstract_policy", "solve", "solve_within_bound"]

#: ``solve_at(bound)`` of :func:`solve_within_bound`: (policy, objective, seconds).
SolveAt = Callable[[float], tuple[np.ndarray, float, float]]


@dataclass(frozen=True, eq=False)
class Solution:
    """An LP's policy (H, S, A) with its exact ``value`` and ``cost`` (recomputed by recursion)."""

    policy: np.ndarray
    value: float
    cost: float
    objective: float
    seconds: float


def solve_within_bound(
    solve_at: SolveAt,
    exact_cost: Callable[[np.ndarray], float],
    cost_bound: float,
    *,
    scale: float,
    attempts: int = 4,
) -> tuple[np.ndarray, float, float, float]:
    """Solve at a bound, then tighten it until the policy's exact cost is <= ĉ + slack
    (:func:`~safe_shield.tolerances.cost_slack` at the cost ``scale`` H·max C̄).

    An LP solver meets constraints only to its tolerance (~1e-7), so the policy read off the
    solution can exceed ĉ slightly; re-solving against ĉ minus twice the overshoot fixes that.
    ``solve_at(b)`` returns (policy, objective, seconds); returns those (seconds summed over
    the solves) and the exact cost. Raises :class:`SolverError` with status
    :attr:`SolverStatus.INEXACT` when ``attempts`` solves do not get there.
    """
    bound = cost_bound
    slack = cost_slack(cost_bound, scale)
    seconds = 0.0
    for _ in range(attempts):
        policy, objective, took = solve_at(bound)
        seconds += took
        cost = exact_cost(policy)
        if cost <= cost_bound + slack:
            return policy, objective, cost, seconds
        bound = max(bound - 2.0 * (cost - cost_bound) - slack, 0.0)
    raise SolverError(
        f"policy cost {cost!r} stays above the bound {cost_bound!r} after {attempts} "
        "tightened solves", status=SolverStatus.INEXACT,
    )


def _lp1_at(cmdp: TabularCMDP, solver: str) -> SolveAt:
    """LP1 of ``cmdp`` as a function of the bound, its policy read off y (paper eq. 1)."""

    def solve_at(bound: float) -> tuple[np.ndarray, float, float]:
        solution = lp1(cmdp, bound).solve(solver)
        return occupancy_to_policy(solution["y"]), solution.objective, solution.seconds

    return solve_at


def solve(cmdp: TabularCMDP, *, solver: str = "dp") -> Solution:
    """The optimal constrained policy of ``cmdp``: LP1's optimum (paper §2.1).

    ``solver="dp"`` (default) finds it by Lagrangian duality and backward induction
    (:func:`safe_shield.dp.solve_lp1_dp`, milliseconds where the LP takes seconds);
    ``"highs"`` passes the sparse LP1 to HiGHS at once; ``"pyomo"`` builds the Pyomo model
    (constraints ``C1``..``C5``) and solves it with Pyomo's HiGHS interface.
    Raises :class:`InfeasibleBoundError` (with the minimum achievable cost) when no policy
    meets ``cmdp.cost_bound``. ``cost`` is exact and never above the bound by more than
    the cost slack.
    """
    if solver == "dp":
        # The DP's own least-cost plan (λ = ∞) decides feasibility, with the same error: a
        # separate minimum-cost recursion first would only repeat that induction.
        found = solve_lp1_dp(cmdp)
        return Solution(found.policy, found.value, found.cost, found.value, found.seconds)
    min_cost = min_expected_cost(cmdp)
    if min_cost > cmdp.cost_bound + cmdp.cost_slack:
        raise InfeasibleBoundError.below_minimum("CMDP", min_cost, cmdp.cost_bound)
    policy, objective, cost, seconds = solve_within_bound(
        _lp1_at(cmdp, solver), lambda pi: evaluate(cmdp, pi).cost, cmdp.cost_bound,
        scale=cmdp.cost_scale)
    return Solution(policy, evaluate(cmdp, policy).value, cost, objective, seconds)


def least_cost_abstract_policy(model: AbstractSafetyModel, reward: np.ndarray | None = None, *,
                               solver: str = "dp") -> np.ndarray:
    """π_A without data: an abstract (H, S̄, A) policy whose exact cost meets ĉ (up to the
    cost slack).

    Without ``reward`` it is the least-cost policy of the abstract CMDP (the most conservative
    safe one: LP1 maximising −C̄); with an abstract ``reward`` (S̄, A) it maximises that
    reward subject to ĉ. Its lift is safe on the ground model by Theorem 4.1. Raises
    :class:`InfeasibleBoundError` when no abstract policy meets ĉ.
    """
    model.check_bound()
    objective = (-model.costs if reward is None
                 else as_array("reward", reward, (model.n_abstract, model.n_actions)))
    planning = model.cmdp.replace(rewards=objective)
    if solver == "dp":
        return solve_lp1_dp(planning).policy
    policy, *_ = solve_within_bound(_lp1_at(planning, solver), model.abstract_cost,
                                    model.cost_bound, scale=model.cost_scale)
    return policy

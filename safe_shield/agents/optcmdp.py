"""OptCMDP (Efroni et al. 2020; paper §2.3): optimism in reward, cost and transitions via LP2."""

from __future__ import annotations

import numpy as np

from ..confidence import ConfidenceSet
from ..dp import solve_lp2_dp
from ..lp import lp2
from ..policy import occupancy_to_policy
from ..shield.provider import Certifier
from .base import TabularAgent

__all__ = ["OptCMDP"]


class OptCMDP(TabularAgent):
    """The baseline without abstraction: plans LP2 (optimistic R̂+e^R, Ĉ−e^C and P in the box).

    It has bounded constraint-violation regret but may violate ĉ while it learns.
    """

    name = "OptCMDP"
    initial: np.ndarray  # required: checked in __init__

    def __init__(self, n_states: int, n_actions: int, horizon: int, cost_bound: float, *,
                 solver: str = "dp", **kwargs) -> None:
        super().__init__(n_states, n_actions, horizon, **kwargs)
        if self.initial is None:
            raise ValueError("OptCMDP needs the ground initial distribution `initial`")
        if solver not in ("dp", "highs", "pyomo"):
            raise ValueError(f"unknown solver {solver!r}; choose from 'dp', 'highs', 'pyomo'")
        self.cost_bound, self.solver = float(cost_bound), solver

    def plan(self, confidence: ConfidenceSet, certifier: Certifier | None = None) -> np.ndarray:
        """LP2's optimal policy (paper eq. 1): by dynamic programming (``solver="dp"``, the
        default; :func:`safe_shield.dp.solve_lp2_dp`) or as an LP (``"highs"``, ``"pyomo"``)."""
        if self.solver == "dp":
            found = solve_lp2_dp(confidence, self.initial, self.horizon, self.cost_bound)
            self.last_plan = {"kind": "optimistic", "lp_solves": 1, "seconds": found.seconds}
            return found.policy
        solution = lp2(confidence, self.initial, self.horizon, self.cost_bound).solve(self.solver)
        self.last_plan = {"kind": "optimistic", "lp_solves": 1, "seconds": solution.seconds}
        return occupancy_to_policy(solution["y"])

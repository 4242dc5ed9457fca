"""Exact dynamic-programming planners for LP1, LP2 and the tightened LP4.

Each program has a single cost constraint; its Lagrangian relaxation is an (optimistic) MDP
solved by backward induction per multiplier (the greedy fill of the certifier's
:class:`~safe_shield.intervals.SparseBoxes`, in the successors that can carry mass), and a
short search over the multiplier with a final mixture of two deterministic plans reaches the
LP's optimum exactly (:mod:`safe_shield.dp.lagrangian`). The LPs of :mod:`safe_shield.lp`
remain the reference.
"""

from .induction import evaluate_plan
from .lagrangian import DPSolution, solve_lp1_dp, solve_lp2_dp, solve_lp4_tight_dp

__all__ = ["DPSolution", "evaluate_plan", "solve_lp1_dp", "solve_lp2_dp", "solve_lp4_tight_dp"]

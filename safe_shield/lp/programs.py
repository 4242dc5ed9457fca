"""The paper's linear programs LP1-LP5, each a short composition of constraint groups.

Every function returns an unsolved :class:`LinearProgram`; call ``.solve(solver)`` on it, or
``.to_pyomo()`` to inspect the Pyomo model. Objectives and groups follow the paper:

- LP1 (§2.1): max y·R  s.t. C1-C5 (known model).
- LP2 (§2.3, OptCMDP): max y·(R̂+e^R)  s.t. C2-C4, C6-C8.
- LP3 (§3.3): max y·R  s.t. C2-C5, C9-C11.
- LP4 (§4.1, AlwaysSafe planner): max y·(R̂+e^R)  s.t. C2-C4, C7-C8, C9-C11.
- LP5 (§4.2.1, worst-case test): max z·C̄  s.t. C2-C4, C7-C8, C10, C12.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from ..confidence import ConfidenceSet
from ..starts import StartSet
from .constraints import (
    Occupancies,
    abstract_flow,
    abstraction_link,
    box_rows_needed,
    cost_bound,
    fix_unreachable,
    fixed_policy,
    flow_conservation,
    initial_distribution,
    known_block_sums,
    occupancy_link,
    reachable,
    start_bounds,
    transition_box,
)
from .formulation import LinearProgram, VariableBlock
from .memory import check_fits

__all__ = ["lp1", "lp2", "lp3", "lp4", "lp5"]


def _ground_flow(name: str, horizon: int, n_states: int, n_actions: int,
                 initial: np.ndarray | None, model: AbstractSafetyModel | None = None
                 ) -> tuple[LinearProgram, Occupancies]:
    """A program with the occupancy blocks and the groups every LP shares: C2-C4.

    Refused with :class:`~safe_shield.errors.ProgramTooLargeError` before anything is
    allocated when it cannot fit in the available memory (:func:`~.memory.check_fits`).
    """
    check_fits(name, horizon, n_states, n_actions, None if model is None else model.n_abstract)
    lp = LinearProgram(name)
    occ = Occupancies(lp, horizon, n_states, n_actions,
                      None if model is None else model.n_abstract)
    occupancy_link(lp, occ)  # C2
    flow_conservation(lp, occ)  # C3
    if model is None:
        initial_distribution(lp, occ, initial)  # C4
    else:
        initial_distribution(lp, occ, initial, model.phi, model.initial)  # C4
    return lp, occ


def _boxes(lp: LinearProgram, occ: Occupancies, lower: np.ndarray, upper: np.ndarray) -> None:
    """C7-C8: the transition occupancy stays inside the confidence box."""
    keep_upper, keep_lower = box_rows_needed(lower, upper)
    transition_box(lp, "C7", occ, upper, lower=-np.inf, upper=0.0, keep=keep_upper)
    transition_box(lp, "C8", occ, lower, lower=0.0, upper=np.inf, keep=keep_lower)


def _abstract(lp: LinearProgram, occ: Occupancies, model: AbstractSafetyModel,
              initial: np.ndarray | None, *, flow: bool) -> None:
    """C10 (and C11 when ``flow``): tie z to y and, for planning, to the known P̄."""
    abstraction_link(lp, occ, model.phi)  # C10
    if flow:
        abstract_flow(lp, occ, model.transitions)  # C11
        # Under C11 abstract states that P̄ cannot reach carry no flow, so neither do their
        # ground states (C10, y >= 0): fixing those occupancies to 0 shrinks LP3 and LP4
        # (about 3x fewer live x on cliff walking) without changing the optimum. LP5 has no
        # C11, so there the boxes alone decide what is reachable.
        live = reachable(model.initial > 0, model.transitions > 0, occ.horizon)[:, model.phi]
        if initial is not None:
            live[0] &= np.asarray(initial) > 0
        fix_unreachable(lp, occ, live)


def lp1(cmdp: TabularCMDP, cost_bound_value: float | None = None) -> LinearProgram:
    """LP1: the optimal policy of a known CMDP."""
    bound = cmdp.cost_bound if cost_bound_value is None else cost_bound_value
    lp, occ = _ground_flow("LP1", cmdp.horizon, cmdp.n_states, cmdp.n_actions, cmdp.initial)
    cost_bound(lp, "C1", occ.y, cmdp.costs, bound)
    transition_box(lp, "C5", occ, cmdp.transitions, lower=0.0, upper=0.0)
    lp.add_objective(occ.y, cmdp.rewards)
    return lp


def lp2(confidence: ConfidenceSet, initial: np.ndarray, horizon: int,
        cost_bound_value: float) -> LinearProgram:
    """LP2 (OptCMDP): optimistic reward and cost, transitions chosen inside the boxes."""
    lp, occ = _ground_flow("LP2", horizon, confidence.n_states, confidence.n_actions, initial)
    cost_bound(lp, "C6", occ.y, confidence.cost, cost_bound_value)
    _boxes(lp, occ, confidence.lower, confidence.upper)
    lp.add_objective(occ.y, confidence.reward)
    return lp


def lp3(cmdp: TabularCMDP, model: AbstractSafetyModel,
        cost_bound_value: float | None = None) -> LinearProgram:
    """LP3: LP1 with the abstract occupancies z and the abstract cost bound."""
    bound = cmdp.cost_bound if cost_bound_value is None else cost_bound_value
    lp, occ = _ground_flow("LP3", cmdp.horizon, cmdp.n_states, cmdp.n_actions, cmdp.initial,
                           model)
    transition_box(lp, "C5", occ, cmdp.transitions, lower=0.0, upper=0.0)
    cost_bound(lp, "C9", cast(VariableBlock, occ.z), model.costs, bound)  # z: with the model
    _abstract(lp, occ, model, cmdp.initial, flow=True)
    lp.add_objective(occ.y, cmdp.rewards)
    return lp


def lp4(confidence: ConfidenceSet, model: AbstractSafetyModel, initial: np.ndarray | None,
        cost_bound_value: float | None = None, *, block_sums: bool = False) -> LinearProgram:
    """LP4 (AlwaysSafe planner): optimistic ground flow, cost bounded in the abstract model.

    ``block_sums=True`` adds the known block sums (group ``C5bar``, beyond the paper): the LP
    form of the tightened LP4 that the dynamic-programming planner solves.
    """
    bound = model.cost_bound if cost_bound_value is None else cost_bound_value
    lp, occ = _ground_flow("LP4", model.horizon, confidence.n_states, confidence.n_actions,
                           initial, model)
    _boxes(lp, occ, confidence.lower, confidence.upper)
    cost_bound(lp, "C9", cast(VariableBlock, occ.z), model.costs, bound)  # z: with the model
    _abstract(lp, occ, model, initial, flow=True)
    if block_sums:
        known_block_sums(lp, occ, model.phi, model.transitions)
    lp.add_objective(occ.y, confidence.reward)
    return lp


def lp5(policy: np.ndarray, confidence: ConfidenceSet, model: AbstractSafetyModel,
        initial: np.ndarray | None, *,
        block_sums: bool = False, starts: StartSet | None = None) -> LinearProgram:
    """LP5: the worst-case expected abstract cost of a fixed ground policy over Ξ.

    With ``initial=None`` the ground start is chosen adversarially within μ̄ (C4's abstract form),
    and within the learned start set ``starts`` if given (group ``C4s``).
    ``block_sums=True`` adds the known block sums (group ``C5bar``, beyond the paper).
    """
    lp, occ = _ground_flow("LP5", model.horizon, confidence.n_states, confidence.n_actions,
                           initial, model)
    if starts is not None:
        start_bounds(lp, occ, starts.lower, starts.upper, model.phi, model.initial)
    _boxes(lp, occ, confidence.lower, confidence.upper)
    _abstract(lp, occ, model, initial, flow=False)
    fixed_policy(lp, occ, policy)  # C12
    if block_sums:
        known_block_sums(lp, occ, model.phi, model.transitions)
    assert occ.z is not None
    lp.add_objective(occ.z, model.costs)
    return lp

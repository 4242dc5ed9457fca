"""The paper's LP4 through a smaller LP where φ is one-to-one: LP1 of the abstract model.

When the abstraction is a bijection (the abstract model is the ground model relabelled, as on
cliff walking, whose cost depends on the position alone), C10 makes z the relabelled y and
C11 makes y flow under P̄. Every feasible y of LP4 therefore lies in

    R = { y : C4, y flows under P̄, Σ y·C̄ <= ĉ },

the feasible set of LP1 on the abstract model with LP4's optimistic reward relabelled: an LP
over z alone, H·S̄·A columns against LP4's H·S·A·S transition occupancies.
R drops one demand of LP4: transition occupancies x inside Ξ's boxes whose flow is y's. If an
optimum y* of R meets it with x = y*·P̄, that is, if P̄(·|s, a) lies in Ξ's box at every pair
y* reaches, then (y*, x, z) is feasible for LP4 and optimal there, since no feasible point of
LP4 beats R's optimum. When P̄ lies outside a reached box (data that contradict the model, or
an invalid confidence set) LP4 may need another y, and :func:`holds_in_boxes` says so: the
caller then solves LP4 itself.

Why an LP and not the dynamic-programming planner, which solves R in milliseconds: LP4's
optimum is often not unique, and which optimum a planner returns is the agent's exploration.
On cliff walking the untightened agent values every unvisited pair at the largest live reward
(−1, the goal's reward 0 is unknown to it), so every plan is worth −15 until the goal has been
seen; a simplex vertex of R, like one of LP4, spends the cost budget and walks into new
states, where the planner's least-cost tie-break stays on the safe path for ever (measured:
−10 against −15 after 5000 episodes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..abstraction import AbstractSafetyModel
from ..confidence import ConfidenceSet
from ..tolerances import BOX_ATOL
from .constraints import abstract_flow, cost_bound, initial_distribution
from .formulation import LinearProgram, VariableBlock

__all__ = ["holds_in_boxes", "is_one_to_one", "lp4_one_to_one", "relabelled_transitions"]


def is_one_to_one(model: AbstractSafetyModel) -> bool:
    """Whether φ maps the ground states one-to-one onto the abstract states."""
    phi = np.asarray(model.phi)
    return model.n_abstract == model.n_states and bool(
        np.array_equal(np.sort(phi), np.arange(model.n_states)))


def relabelled_transitions(model: AbstractSafetyModel) -> np.ndarray:
    """P̄ in ground labels, (S, A, S): P(s'|s, a) = P̄(φ(s')|φ(s), a); φ one-to-one."""
    phi = np.asarray(model.phi)
    return np.asarray(model.transitions)[phi][:, :, phi]


@dataclass(frozen=True)
class _AbstractOccupancy:
    """The one block of R: z (H, S̄, A), which for a one-to-one φ is y relabelled. It stands
    in for :class:`~.constraints.Occupancies` in the groups C4 and C11."""

    horizon: int
    n_states: int
    n_actions: int
    z: VariableBlock

    @property
    def y(self) -> VariableBlock:
        return self.z


def lp4_one_to_one(confidence: ConfidenceSet, model: AbstractSafetyModel,
                   initial: np.ndarray | None, bound: float) -> LinearProgram:
    """R for a one-to-one φ and cost bound ``bound``: LP1 of the abstract model over z alone
    (C4, C11, C9), with the optimistic reward of ``confidence`` and the start ``initial``
    (μ̄ if None), relabelled."""
    if not is_one_to_one(model):
        raise ValueError(f"the abstraction is not one-to-one: φ = {np.asarray(model.phi)!r}")
    phi = np.asarray(model.phi)
    h, n_abs, n_a = model.horizon, model.n_abstract, model.n_actions
    inverse = np.argsort(phi)  # abstract state -> its ground state
    start = np.asarray(model.initial) if initial is None else np.asarray(initial)[inverse]
    lp = LinearProgram("LP4 (one-to-one φ)")
    occ = _AbstractOccupancy(h, n_abs, n_a,
                             lp.add_variables("z", (h, n_abs, n_a), ("t", "sbar", "a")))
    initial_distribution(lp, occ, start)  # C4
    abstract_flow(lp, occ, model.transitions)  # C11
    cost_bound(lp, "C9", occ.z, model.costs, float(bound))
    lp.add_objective(occ.z, np.asarray(confidence.reward)[inverse])
    return lp


def holds_in_boxes(confidence: ConfidenceSet, transitions: np.ndarray,
                   occupancy: np.ndarray) -> bool:
    """Whether ``transitions`` (S, A, S) lie in Ξ's boxes at every pair ``occupancy``
    (H, S, A) reaches (y > 0), to :data:`~safe_shield.tolerances.BOX_ATOL`."""
    reached = np.asarray(occupancy).max(axis=0) > 0.0  # (S, A)
    rows = transitions[reached]
    lower = np.asarray(confidence.lower)[reached]
    upper = np.asarray(confidence.upper)[reached]
    return bool(np.all(rows >= lower - BOX_ATOL) and np.all(rows <= upper + BOX_ATOL))

"""Certification: the worst-case expected cost of a fixed ground policy over Ξ (LP5).

Ξ is rectangular in (t, s, a), so LP5's optimum equals robust backward induction
(``docs/design.md §3``):

    V_H = 0,   V_t(s) = Σ_a π_t(a|s) [C̄(φ(s), a) + max_{p ∈ box(s,a) ∩ simplex} p · V_{t+1}],

and the inner maximum is greedy: start at ``lower`` and give the remaining mass to the
successors in decreasing order of V_{t+1}. ``method="recursion"`` (default) computes that with
numpy; ``method="lp"`` builds the paper's LP5 in Pyomo and solves it with HiGHS;
``method="highs"`` hands the same LP to HiGHS directly. All three agree to solver tolerance.

The recursion stores the boxes by what can carry mass
(:class:`~safe_shield.intervals.SparseBoxes`, :mod:`safe_shield.intervals`): the successors a
box treats alike (every unobserved successor of a visited pair has the same KL, Bernstein or
paper bound; an unvisited pair has [0, 1] for all) are counted, not listed. Each step then
sorts V_{t+1} once and costs work in the listed successors and the pairs (s, a), not S² A;
building the store is one pass over the (S, A, S) boxes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np

from ._validation import as_array, check_cost_bound, check_distributions
from .abstraction import AbstractSafetyModel
from .confidence import ConfidenceSet
from .errors import InvalidModelError
from .intervals import BoxFill, SparseBoxes, dense_boxes, fill_order, narrow_groups
from .lp import lp5
from .policy import as_time_dependent
from .starts import StartSet
from .tolerances import cost_slack

__all__ = [
    "METHODS",
    "Certificate",
    "recursion_boxes",
    "robust_cost",
    "robust_induction",
    "robust_recursion",
    "start_value",
    "worst_case_cost",
]

#: Interchangeable ways to answer LP5.
METHODS = ("recursion", "lp", "highs")


@dataclass(frozen=True)
class Certificate:
    """The answer of the worst-case test (paper eq. 7).

    ``certified`` is ``worst_case_cost <= cost_bound + cost_slack`` (``docs/design.md §7``);
    ``method`` is how LP5 was answered and ``seconds`` how long that took.
    """

    worst_case_cost: float
    cost_bound: float
    certified: bool
    method: str
    seconds: float


def robust_cost(policy: np.ndarray, lower: np.ndarray, upper: np.ndarray, costs: np.ndarray,
                initial: np.ndarray | None, blocks: np.ndarray | None = None,
                block_initial: np.ndarray | None = None,
                block_mass: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """Robust backward induction for the worst-case expected cost; returns (cost, V (H+1, S)).

    ``policy`` (H, S, A), boxes (S, A, S), ``costs`` (S, A). With ``initial`` (S,) the start
    distribution is known; with ``initial=None`` it is any distribution whose block sums over
    ``blocks`` (= φ, (S,)) equal ``block_initial`` (S̄,), so the adversary starts each block in
    its worst ground state. With ``block_mass`` (S, A, S̄) the successors' mass in each block
    is fixed too (over the boxes of :meth:`ConfidenceSet.within_abstraction`), and the greedy
    fill runs block by block.

    The boxes are first stored by what can carry mass (:class:`SparseBoxes`), so each step
    costs one sort of V_{t+1} and work in the number of explicit successors, not S² A.
    """
    boxes, group = dense_boxes(lower, upper, blocks if block_mass is not None else None,
                               block_mass)
    return robust_recursion(policy, boxes, group, costs, initial, blocks, block_initial)


def robust_recursion(policy: np.ndarray, boxes: SparseBoxes, group: np.ndarray,
                     costs: np.ndarray, initial: np.ndarray | None,
                     blocks: np.ndarray | None = None,
                     block_initial: np.ndarray | None = None,
                     starts: StartSet | None = None) -> tuple[float, np.ndarray]:
    """:func:`robust_cost` over boxes already stored (:class:`SparseBoxes` with the block
    ``group`` (S,) of each successor): no (S, A, S) array is touched. ``starts`` bounds the
    start within each block when ``initial`` is None (:func:`start_value`)."""
    values = robust_induction(policy.shape[0], boxes, group, costs,
                              lambda t, q: np.einsum("sa,sa->s", policy[t], q))
    return start_value(values[0], initial, blocks, block_initial, starts), values


#: How a step's state values follow from its robust Q-values: ``combine(t, q)`` with q (S, A)
#: returns V_t (S,).
Combine = Callable[[int, np.ndarray], np.ndarray]


def robust_induction(horizon: int, boxes: SparseBoxes, group: np.ndarray, costs: np.ndarray,
                     combine: Combine) -> np.ndarray:
    """Robust backward induction: V_H = 0, Q_t = C + max over the boxes of P · V_{t+1}, and
    V_t = ``combine(t, Q_t)``; returns V (H+1, S). The expectation under a fixed policy is
    the certificate (:func:`robust_recursion`); a maximum over the actions a caller may choose
    is the caller-robust worst case (:mod:`safe_shield.shield.trust`)."""
    n_s, n_a = costs.shape
    values = np.zeros((horizon + 1, n_s))
    fill: BoxFill | None = None
    narrow = narrow_groups(group)
    for t in range(horizon - 1, -1, -1):
        v_next = values[t + 1]
        order = fill_order(v_next, narrow)
        if fill is None or not np.array_equal(order, fill.order):
            fill = boxes.fill(order)
        values[t] = combine(t, costs + fill.apply(v_next).reshape(n_s, n_a))
    return values


def start_value(values: np.ndarray, initial: np.ndarray | None, blocks: np.ndarray | None,
                block_initial: np.ndarray | None, starts: StartSet | None = None) -> float:
    """The value from the start: under the known ``initial`` (S,); else, weighted by
    ``block_initial`` (S̄,), the worst start of each block (``blocks`` = φ) within the learned
    start set ``starts`` (``docs/design.md §3.5``), or its worst ground state without one."""
    if initial is not None:
        return float(initial @ values)
    # Without μ the caller gives φ and μ̄.
    blocks, block_initial = cast(np.ndarray, blocks), cast(np.ndarray, block_initial)
    if starts is not None:
        return starts.worst_value(values, blocks, block_initial)
    worst = np.full(block_initial.shape, -np.inf)
    np.maximum.at(worst, blocks, values)
    return float(block_initial @ worst)


def recursion_boxes(confidence_set: ConfidenceSet, model: AbstractSafetyModel,
                    tighten: bool) -> tuple[SparseBoxes, np.ndarray]:
    """Ξ's boxes stored for the recursion, intersected with the known block sums if
    ``tighten``, with the block of each successor."""
    box = confidence_set.within_abstraction(model) if tighten else confidence_set
    # A set stored by its support brings its own blocks and masses; a dense one is stored for
    # the fill once (and kept with the set).
    mass = model.transitions[model.phi] if tighten and box.table is None else None
    return box.fill_boxes(model.phi if tighten else None, mass)


def worst_case_cost(
    policy: np.ndarray,
    confidence_set: ConfidenceSet,
    model: AbstractSafetyModel,
    method: str = "recursion",
    *,
    initial: np.ndarray | None = None,
    cost_bound: float | None = None,
    tighten: bool = False,
    starts: StartSet | None = None,
) -> Certificate:
    """Certify ``policy`` ((H, S, A) or (S, A)): its maximum expected cost over Ξ (LP5).

    ``initial`` is the ground start distribution; when it is unknown (``None``) the start is
    adversarial among the ground states of each abstract state, weighted by μ̄, or within the
    learned start set ``starts`` (:meth:`~safe_shield.starts.StartCounts.start_set`,
    ``docs/design.md §3.5``). The cost is
    the abstract cost C̄(φ(s), a), exact on every model in Ξ by Def. 3.1. ``cost_bound``
    defaults to the model's ĉ.

    ``tighten=True`` (beyond the paper, off by default) also fixes each successor block's mass
    to the known P̄ (``docs/design.md §5``): the true model satisfies it, so the test stays
    sound and passes more policies; with the identity abstraction Ξ collapses to the known
    model.
    """
    if method not in METHODS:
        raise ValueError(f"unknown certification method {method!r}; choose from {METHODS}")
    if (confidence_set.n_states, confidence_set.n_actions) != (model.n_states, model.n_actions):
        raise InvalidModelError(
            f"confidence set is over (S, A) = {(confidence_set.n_states, confidence_set.n_actions)}"
            f" but the model's ground space is {(model.n_states, model.n_actions)}"
        )
    pi = as_time_dependent(policy, model.horizon, model.n_states, model.n_actions)
    if initial is not None:
        initial = as_array("initial", initial, (model.n_states,))
        check_distributions("initial", initial)
    if starts is not None and (not isinstance(starts, StartSet)
                               or starts.lower.shape != (model.n_states,)):
        raise InvalidModelError(f"`starts` must be a StartSet over the model's "
                                f"{model.n_states} ground states, got {starts!r}")
    bound = model.cost_bound if cost_bound is None else check_cost_bound(cost_bound)
    start = time.perf_counter()
    if method == "recursion":
        boxes, group = recursion_boxes(confidence_set, model, tighten)
        value, _ = robust_recursion(pi, boxes, group, model.ground_costs, initial, model.phi,
                                    model.initial, starts)
    else:
        box = confidence_set.within_abstraction(model) if tighten else confidence_set
        solver = "pyomo" if method == "lp" else "highs"
        value = lp5(pi, box, model, initial, block_sums=tighten,
                    starts=None if initial is not None else starts).solve(solver).objective
    seconds = time.perf_counter() - start
    certified = value <= bound + cost_slack(bound, model.cost_scale)
    return Certificate(value, bound, certified, method, seconds)

"""How far the shield may follow the caller's proposal: safety that does not rest on honesty.

The maximal coupling (:mod:`~safe_shield.shield.coupling`) executes exactly the episode's
policy p only if the proposal was drawn from the distribution q the provider states. A caller
that proposes otherwise (an argmax, a fixed action, an adversary) gets, at a cell (t, s), some
action in the support of p(·|s, t) with a law of its own choosing. So at each cell the shield
couples with probability κ (the cell's *trust*) and otherwise draws the executed action from p
itself. An honest caller's action then still has law κ·p + (1 − κ)·p = p. Any caller's law is
κ·(a law on supp p) + (1 − κ)·p, so the worst case over Ξ and over every caller
(``docs/design.md §6.2.1``) is the robust induction with

    V_t(s) = Σ_a p_t(a|s) Q_t(s, a) + κ_t(s) · g_t(s),   g = max_{a ∈ supp p} Q − Σ_a p Q,

an upper bound on the expected cost of any history-dependent caller on any model in Ξ, since
Ξ is rectangular. A point mass has g = 0 and κ = 1: trusting point masses alone (κ = 0
elsewhere) gives exactly the policy's own worst case W.

:func:`choose_trust` spends the room ĉ − W. The robust Bellman step is non-expansive in the sup
norm, so the trust at step t (the later steps decided) raises V_0 by at most max_s κ_t(s)·g_t(s).
The induction runs backward with an allowance that accrues evenly over the steps (what a step
does not spend carries to the earlier ones): each cell gets κ = min(1, left/g) and the step
takes max κ·g off what is left. An allowance of ĉ − W is safe by that bound alone; the bound
ignores how rarely a cell is reached, so larger allowances are tried by bisection and kept
when the exact caller-robust value stays <= ĉ. For π_A the same is done on the abstract model,
exactly: under a cost-model-irrelevant φ the next block depends only on the current block and
action, whatever ground information the caller uses, so the abstract dynamic programme bounds
every caller on every model (:func:`abstract_trust`).

Why not keep more: at a cell with no room (κ = 0) an exact rule for an honest caller that also
bounds every caller by p·Q must execute a draw independent of the proposal (for two actions,
keeping any proposal with positive probability lets a caller raise the expected Q-value), so
the override rate 1 − Σ_a p(a)q(a) there is the price of not trusting the caller.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..abstraction import AbstractSafetyModel
from ..certify import recursion_boxes, robust_induction, start_value
from ..confidence import ConfidenceSet
from ..policy import as_time_dependent
from ..starts import StartSet

__all__ = [
    "TRUST_SEARCH_STEPS",
    "Trust",
    "abstract_table",
    "abstract_table_of",
    "abstract_trust",
    "choose_trust",
    "ground_trust",
    "point_masses",
    "search_allowance",
]

#: Bisection steps of the allowance search: each is one robust induction.
TRUST_SEARCH_STEPS = 8


@dataclass(frozen=True, eq=False)
class Trust:
    """The probability (H, S) with which the shield follows the caller's proposal in each
    cell, and the worst case over every caller that this allows (over Ξ for a proposal,
    exact for π_A)."""

    weights: np.ndarray
    worst_case_cost: float


def point_masses(policy: np.ndarray) -> np.ndarray:
    """The cells (H, S) where ``policy`` (H, S, A) gives all its mass to one action."""
    return np.count_nonzero(policy > 0.0, axis=-1) == 1


#: A caller-robust evaluation at an allowance (None: point masses only, inf: full trust):
#: (value, weights, spent), ``spent`` the sum over steps of max κ·g.
Evaluate = Callable[[float | None], tuple[float, np.ndarray, float]]


class _Combine:
    """The step rule of the caller-robust induction with an ``allowance`` (the induction calls
    it for t = H − 1 first); records the trust weights."""

    def __init__(self, policy: np.ndarray, allowance: float | None) -> None:
        self.policy = policy
        self.single = point_masses(policy)
        self.weights = self.single.astype(float)
        self.rate = None if allowance is None else allowance / policy.shape[0]
        self.left, self.spent = 0.0, 0.0

    def __call__(self, t: int, q: np.ndarray) -> np.ndarray:
        p = self.policy[t]
        mean = np.einsum("sa,sa->s", p, q)
        if self.rate is None:
            return mean
        top = np.where(p > 0.0, q, -np.inf).max(axis=-1)
        gap = np.where(self.single[t], 0.0, np.maximum(top - mean, 0.0))
        self.left += self.rate
        if np.isinf(self.left):
            kappa = np.ones_like(gap)
        else:
            kappa = np.ones_like(gap)
            np.divide(self.left, gap, out=kappa, where=gap > self.left)
        used = float((kappa * gap).max(initial=0.0))
        if np.isfinite(self.left):
            self.left = max(self.left - used, 0.0)
        self.spent += used
        self.weights[t] = kappa
        # Full trust takes the top itself (no rounding of mean + g); a point mass keeps the
        # mean: bit for bit the policy's own value there.
        return np.where(self.single[t], mean, np.where(kappa >= 1.0, top, mean + kappa * gap))


def search_allowance(evaluate: Callable[[float | None], tuple[float, Any, float]],
                     budget: float, steps: int = TRUST_SEARCH_STEPS) -> tuple[float, Any] | None:
    """(value, payload) of the largest allowance found whose exact value is <= ``budget``,
    or None when even the allowance None (nothing spent) exceeds it.

    ``evaluate(allowance)`` returns (value, payload, spent), ``spent`` the sum over steps of
    what the step rule took: ``np.inf`` spends without limit, and an allowance of
    ``budget − value(None)`` is safe by the sup-norm bound, so the search starts there and
    bisects up to what infinity spent (module docstring)."""
    value, payload, _ = evaluate(None)
    if value > budget:
        return None
    every, every_payload, total = evaluate(np.inf)
    if every <= budget:
        return every, every_payload
    best = value, payload
    low, high = budget - value, total
    tried, tried_payload, _ = evaluate(low)
    if tried <= budget:  # always, by the sup-norm bound, but the exact value decides
        best = tried, tried_payload
    for _ in range(steps):
        allowance = 0.5 * (low + high)
        tried, tried_payload, _ = evaluate(allowance)
        if tried <= budget:
            best, low = (tried, tried_payload), allowance
        else:
            high = allowance
    return best


def choose_trust(evaluate: Evaluate, budget: float, steps: int = TRUST_SEARCH_STEPS) -> Trust:
    """The trust of the largest allowance found whose caller-robust value is <= ``budget``
    (module docstring, :func:`search_allowance`).

    Point masses alone (allowance None) give the policy's own worst case, the answer when
    even that exceeds the budget (the caller then decides nothing a point mass does not)."""
    found = search_allowance(evaluate, budget, steps)
    if found is None:
        value, weights, _ = evaluate(None)
        return Trust(weights, value)
    value, weights = found
    return Trust(weights, value)


def ground_trust(policy: np.ndarray, confidence_set: ConfidenceSet,
                 model: AbstractSafetyModel, *, initial: np.ndarray | None, tighten: bool,
                 budget: float, starts: StartSet | None = None) -> Trust:
    """:func:`choose_trust` for a ground policy over Ξ (as :func:`worst_case_cost` with the
    recursion certifies it: the same boxes, start, learned start set and tightening)."""
    pi = as_time_dependent(policy, model.horizon, model.n_states, model.n_actions)
    boxes, group = recursion_boxes(confidence_set, model, tighten)

    def evaluate(allowance: float | None) -> tuple[float, np.ndarray, float]:
        combine = _Combine(pi, allowance)
        values = robust_induction(model.horizon, boxes, group, model.ground_costs, combine)
        value = start_value(values[0], initial, model.phi, model.initial, starts)
        return value, combine.weights, combine.spent

    return choose_trust(evaluate, budget)


def abstract_table_of(policy: np.ndarray, model: AbstractSafetyModel) -> np.ndarray | None:
    """The abstract (H, S̄, A) table of a ground policy that is the same in every ground state
    of each block, else None."""
    table = abstract_table(policy, model)
    return table if np.array_equal(policy, model.lift(table)) else None


def abstract_table(lifted: np.ndarray, model: AbstractSafetyModel) -> np.ndarray:
    """The abstract (H, S̄, A) table of a policy lifted by φ (read at one ground state per
    block; a block without ground states gets the uniform row)."""
    table = np.full((lifted.shape[0], model.n_abstract, model.n_actions), 1.0 / model.n_actions)
    blocks, first = np.unique(model.phi, return_index=True)
    table[:, blocks] = lifted[:, first]
    return table


def abstract_trust(table: np.ndarray, model: AbstractSafetyModel, *, budget: float) -> Trust:
    """:func:`choose_trust` for an abstract policy (H, S̄, A) / (S̄, A) on the abstract model
    itself, lifted to ground cells: exact on every model consistent with φ."""
    pi = as_time_dependent(table, model.horizon, model.n_abstract, model.n_actions)
    abstract = model.cmdp

    def evaluate(allowance: float | None) -> tuple[float, np.ndarray, float]:
        combine = _Combine(pi, allowance)
        v = np.zeros(abstract.n_states)
        shape = (abstract.n_states, abstract.n_actions)
        for t in range(model.horizon - 1, -1, -1):
            ahead = (abstract.transition_matrix @ v).reshape(shape) if abstract.is_sparse \
                else abstract.transitions @ v
            v = combine(t, abstract.costs + ahead)
        return float(abstract.initial @ v), combine.weights[:, model.phi], combine.spent

    return choose_trust(evaluate, budget)

"""Certified action sets: the actions the shield lets any caller take, cell by cell.

A set-valued certificate gives each cell (t, s) a set M_t(s) of actions such that every caller
that only takes actions in M (any history-dependent rule, honest or not) has expected cost at
most ĉ on every model in Ξ. Ξ is rectangular, so the worst case over Ξ and over such callers
is the caller-adversarial robust induction (``docs/design.md §6.9``)

    Q_t(s, a) = C(s, a) + max_{p ∈ Ξ(s, a)} p · V_{t+1},   V_t(s) = max_{a ∈ M_t(s)} Q_t(s, a),

and M is certified when the start value of V_0 is <= ĉ. The least-cost action of each cell
(its *default*) is always in M: with M = the defaults alone V is the robust least cost, which
is <= the abstract least cost when Ξ carries the known block sums, so some M is certified
whenever the abstract model admits a safe policy.

:func:`certified_action_sets` grows M from the defaults with an allowance ε per step: a cell
admits every action whose gap Q_t(s, a) − min_b Q_t(s, b) is at most ε. The robust step is
non-expansive in the sup norm, so each step raises V_0 by at most ε, and ε = (ĉ − robust
least cost)/H is safe by that bound alone; larger ones are tried by bisection and kept when
the exact V_0 stays <= ĉ (the bound ignores how rarely a cell is reached). The threshold is
the same at every step and does not carry over: a step that spends little leaves nothing for
the others, since what a carried allowance buys lies in cells the start rarely reaches (the
bisection would let them admit a cliff step whose risk then closes the cells on the way).

The shield then executes the caller's action when it is in M_t(s), else the cell's default:
a caller gains from the shield everything M allows, and the guarantee does not rest on what
the caller says of its own distribution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..abstraction import AbstractSafetyModel
from ..certify import recursion_boxes, robust_induction, start_value
from ..confidence import ConfidenceSet
from ..starts import StartSet
from .trust import search_allowance

__all__ = ["SETS_REFRESH", "ActionSets", "certified_action_sets", "project"]

#: A masked episode re-certifies its sets once the transitions seen have grown by this factor
#: since they were last certified, and reuses them until then: sets certified over an earlier
#: Ξ stay certified, since every episode's Ξ holds the true model on one event of probability
#: >= 1 − δ (``docs/design.md §6.9``). Far fewer inductions, at the price of sets that lag
#: the data by at most 10%.
SETS_REFRESH = 1.1


@dataclass(frozen=True, eq=False)
class ActionSets:
    """The certified sets ``allowed`` (H, S, A) of booleans, the ``default`` (H, S) action of
    each cell (in its set), and ``worst_case_cost``: the start value over Ξ of the worst
    caller that keeps to the sets."""

    allowed: np.ndarray
    default: np.ndarray
    worst_case_cost: float


class _Admit:
    """The step rule of the caller-adversarial induction with an ``allowance`` (None: the
    defaults only, inf: every action); records the sets and the defaults."""

    def __init__(self, horizon: int, n_states: int, n_actions: int,
                 allowance: float | None) -> None:
        self.threshold = 0.0 if allowance is None else allowance / horizon
        self.spent = 0.0
        self.allowed = np.zeros((horizon, n_states, n_actions), dtype=bool)
        self.default = np.zeros((horizon, n_states), dtype=np.int64)

    def __call__(self, t: int, q: np.ndarray) -> np.ndarray:
        self.default[t] = q.argmin(axis=1)
        low = q[np.arange(q.shape[0]), self.default[t]]
        gap = q - low[:, None]
        admitted = gap <= self.threshold  # a gap of 0 (the default, and its ties) is always in
        self.spent += float(np.where(admitted, gap, 0.0).max(initial=0.0))
        self.allowed[t] = admitted
        return np.where(admitted, q, -np.inf).max(axis=1)


def certified_action_sets(confidence_set: ConfidenceSet, model: AbstractSafetyModel, *,
                          initial: np.ndarray | None, tighten: bool, budget: float,
                          starts: StartSet | None = None) -> ActionSets | None:
    """The largest action sets found whose caller-adversarial worst case over Ξ is <=
    ``budget`` (module docstring), or None when even the defaults alone exceed it."""
    boxes, group = recursion_boxes(confidence_set, model, tighten)
    shape = (model.horizon, model.n_states, model.n_actions)

    def evaluate(allowance: float | None) -> tuple[float, tuple[np.ndarray, np.ndarray], float]:
        admit = _Admit(*shape, allowance)
        values = robust_induction(model.horizon, boxes, group, model.ground_costs, admit)
        value = start_value(values[0], initial, model.phi, model.initial, starts)
        return value, (admit.allowed, admit.default), admit.spent

    found = search_allowance(evaluate, budget)
    if found is None:
        return None
    value, (allowed, default) = found
    return ActionSets(allowed, default, value)


def project(policy: np.ndarray, sets: ActionSets) -> np.ndarray:
    """``policy`` (H, S, A) with the mass outside each cell's set moved to its default: what
    the shield executes for a caller that proposes from ``policy``."""
    kept = np.where(sets.allowed, policy, 0.0)
    outside = policy.sum(axis=-1) - kept.sum(axis=-1)
    h, s = np.indices(sets.default.shape)
    kept[h, s, sets.default] += outside
    return kept

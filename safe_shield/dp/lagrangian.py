"""LP1, LP2 and the tightened LP4 solved exactly by Lagrangian duality over backward induction.

Each program maximises a linear reward over the occupancy measures of (policy, transitions)
subject to ONE linear cost constraint ``Σ y·C <= ĉ``. Relaxing it with a multiplier λ >= 0
leaves an unconstrained (optimistic) MDP that backward induction solves
(:func:`~safe_shield.dp.induction.greedy`), and the dual function

    g(λ) = λĉ + max_{π, P} E[Σ_t R − λC]

is convex and piecewise linear; by LP duality its minimum is the program's optimum. Each
deterministic plan π is a line ``R_π − λC_π`` and g(λ) − λĉ is their upper envelope. The
search keeps two plans optimal at the ends of a bracket [λ_lo, λ_hi]: ``lo`` with cost > ĉ
and ``hi`` with cost <= ĉ. It steps to the intersection of their lines and solves there; if
nothing beats the two lines at that λ, both are optimal at λ* = the intersection, which is the
breakpoint of g where its slope changes sign. Otherwise the new plan replaces the end on its
side of ĉ (a bisection step follows an intersection step that did not halve the bracket,
so the bracket shrinks at least geometrically; every intersection step adds a breakpoint,
so the search is finite).

The optimum is the mixture θ·lo + (1 − θ)·hi with θ·C_lo + (1 − θ)·C_hi = ĉ, taken on the
occupancy measures (y, and x = y·P for chosen transitions) so that it is ONE Markov policy
π = y / Σ_a y (and model P = x / y) whose occupancy is that mixture; its value is
θR_lo + (1 − θ)R_hi = g(λ*), the LP optimum. Exactness rule (docs/design.md §7): the returned
policy's exact cost is <= ĉ + the cost slack; if rounding puts it above, θ moves towards ``hi``.
Every solution carries ``gap``, the smallest dual bound g(λ) met minus its value: a
certificate of optimality independent of the argument above. The search also stops once the
gap of the current mixture is at most ``DUAL_GAP_RTOL``·(1 + |g|) (a large model's dual has
many breakpoints near λ*, each worth less than that), so ``gap`` is 0 up to that tolerance.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from .._validation import (
    as_array,
    check_cost_bound,
    check_distributions,
    check_positive_int,
)
from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from ..confidence import ConfidenceSet
from ..errors import InfeasibleBoundError, InvalidModelError, SolverError
from ..evaluation import evaluate
from ..intervals import block_sums
from ..lp.status import SolverStatus
from ..tolerances import DUAL_GAP_RTOL, PROBABILITY_ATOL, cost_scale, cost_slack
from .induction import MixedModel, Problem, Vertex, distributions, greedy

__all__ = ["DPSolution", "solve_lp1_dp", "solve_lp2_dp", "solve_lp4_tight_dp"]

#: Backward inductions allowed per solve. The bracket at least halves every other step, so
#: this is never reached in practice; past it the current mixture is returned (feasible,
#: with its optimality ``gap``).
MAX_INDUCTIONS = 200

#: LP1 reports the value and cost :func:`safe_shield.evaluate` computes, to the last bit,
#: while its dense recursion is cheap: up to this many S·A·S entries. Above, the plan is
#: evaluated on the sparse form of the model (the same numbers to rounding).
DENSE_EVALUATION = 1 << 20

#: Relative margin by which a plan must beat the two bracketing lines at their intersection
#: to count as a new breakpoint (the values are sums of H·S products, exact to ~1e-14).
BREAKPOINT_RTOL = 1e-11


@dataclass(frozen=True, eq=False)
class DPSolution:
    """A planner's answer, all of it exact (recomputed by recursion from ``policy``).

    - ``policy`` (H, S, A): the ground policy (π of LP1/LP2, π_G of LP4);
    - ``value``, ``cost``: its expected reward and cost (LP2, LP4: under ``transitions`` from
      ``start``; LP4: ``cost`` is the abstract cost of ``abstract_table``);
    - ``lam``: the optimal multiplier λ* (0 when the bound is slack);
    - ``theta``: the mixture's weight on the plan whose cost exceeds ĉ;
    - ``gap``: smallest dual bound g(λ) seen minus ``value`` (>= 0 up to rounding);
    - ``transitions`` (H, S, A, S): the model chosen in Ξ (LP2, LP4; None for LP1), built
      on first access (H·S·A·S floats; the solve itself never builds it) from ``model``, the
      same model in the plans' sparse form (:class:`~safe_shield.dp.induction.MixedModel`);
    - ``start`` (S,): the start distribution (LP4 with an unknown start: the chosen one);
    - ``abstract_table`` (H, S̄, A) and ``abstract`` (H, S, A, lifted): π_A (LP4 only);
    - ``inductions``: backward inductions run; ``seconds``: wall time.
    """

    policy: np.ndarray
    value: float
    cost: float
    lam: float
    theta: float
    gap: float
    inductions: int
    seconds: float
    start: np.ndarray
    abstract_table: np.ndarray | None = None
    abstract: np.ndarray | None = None
    model: MixedModel | None = field(default=None, repr=False)

    @property
    def transitions(self) -> np.ndarray | None:
        """(H, S, A, S): the model chosen in Ξ (None for LP1), built on first access."""
        if self.model is None:
            return None
        if "_transitions" not in self.__dict__:
            object.__setattr__(self, "_transitions", self.model.dense())
        return self.__dict__["_transitions"]


@dataclass(frozen=True)
class _Bracket:
    """The search's result: ``hi`` alone (λ* = 0) or two plans optimal at ``lam``."""

    lo: Vertex | None
    hi: Vertex
    lam: float
    dual: float
    inductions: int
    target: float


def _slack(problem: Problem, bound: float) -> float:
    """The cost slack at ``bound`` for the problem's cost scale H·max C."""
    return cost_slack(bound, cost_scale(problem.horizon, problem.cost))


def _search(problem: Problem, bound: float, what: str) -> _Bracket:
    """Find λ* and the plans on either side of it (module docstring)."""
    free = greedy(problem, 0.0)
    slack = _slack(problem, bound)
    if free.cost <= bound + slack:  # the bound is slack: the unconstrained optimum
        return _Bracket(None, free, 0.0, free.reward, 1, bound)
    least = greedy(problem, np.inf)
    if least.cost > bound + slack:
        raise InfeasibleBoundError.below_minimum(what, least.cost, bound)
    # A least cost within the slack above ĉ still counts as meeting it: aim at that cost.
    bound = max(bound, least.cost)
    lo, hi = free, least
    dual = free.reward  # g(0): no plan earns more than the unconstrained optimum
    inductions, bisect, width = 2, False, np.inf
    lam = 0.0
    while inductions < MAX_INDUCTIONS:
        if bisect:
            lam = 0.5 * (lo.lam + hi.lam)
        else:
            # R_lo >= R_hi and C_lo > C_hi, so the lines cross inside the bracket; the clip
            # only absorbs rounding.
            lam = (lo.reward - hi.reward) / (lo.cost - hi.cost)
            lam = float(np.clip(lam, lo.lam, hi.lam))
        plan = greedy(problem, lam)
        inductions += 1
        dual = min(dual, plan.lagrangian(lam) + lam * bound)
        if not bisect:
            line = max(lo.lagrangian(lam), hi.lagrangian(lam))
            scale = 1.0 + abs(lo.reward) + abs(hi.reward) + lam * (abs(lo.cost) + abs(hi.cost))
            if plan.lagrangian(lam) <= line + BREAKPOINT_RTOL * scale:
                return _Bracket(lo, hi, lam, dual, inductions, bound)
        if plan.cost > bound:
            lo = plan
        else:
            hi = plan
        theta = (bound - hi.cost) / (lo.cost - hi.cost)
        primal = theta * lo.reward + (1.0 - theta) * hi.reward  # the mixture at ĉ
        if dual - primal <= DUAL_GAP_RTOL * (1.0 + abs(dual)):
            return _Bracket(lo, hi, lam, dual, inductions, bound)
        # An intersection step that did not halve the (finite) bracket is followed by a
        # bisection, so the bracket at least halves every two steps.
        previous, width = width, hi.lam - lo.lam
        bisect = not bisect and np.isfinite(width) and width > 0.5 * previous
    return _Bracket(lo, hi, lam, dual, inductions, bound)


@dataclass(frozen=True, eq=False)
class _Mixture:
    """The Markov form of θ·lo + (1 − θ)·hi: policy, model (None for LP1), start, occupancy
    y; ``evaluator`` evaluates policies on the model (on the known one for LP1)."""

    policy: np.ndarray
    model: MixedModel | None
    evaluator: MixedModel
    start: np.ndarray
    occupancy: np.ndarray


def _share(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """first / (first + second) in [0, 1], 0 where both are 0.

    Mixed policies and models are written as β·lo + (1 − β)·hi with this β rather than as
    y / Σ y: rows then sum to 1 and stay in their boxes even where the occupancies are
    subnormal (a tiny θ, or a state reached with probability 1e-310), where the quotient of
    two sums loses its digits.
    """
    total = first + second
    positive = total > 0.0
    return np.clip(np.where(positive, first / np.where(positive, total, 1.0), 0.0), 0.0, 1.0)


def _at_actions(n_actions: int, hi_actions: np.ndarray, hi_weight: np.ndarray | float,
                lo_actions: np.ndarray | None = None,
                lo_weight: np.ndarray | None = None) -> np.ndarray:
    """(H, S, A): ``hi_weight`` at each (t, s)'s action in ``hi_actions`` (H, S), plus
    ``lo_weight`` at its action in ``lo_actions``; zero elsewhere.

    Bit for bit ``lo_weight · onehot(lo) + hi_weight · onehot(hi)``, written into one array
    instead of through four (H, S, A) temporaries (32 MB each at S = 10,000, H = 100).
    """
    out = np.zeros(hi_actions.shape + (n_actions,))
    flat = out.reshape(-1)
    first = np.arange(hi_actions.size) * n_actions
    flat[first + hi_actions.ravel()] = np.broadcast_to(hi_weight, hi_actions.shape).ravel()
    if lo_actions is not None:  # indices distinct within each assignment: += is exact
        flat[first + lo_actions.ravel()] += np.ravel(cast(np.ndarray, lo_weight))  # given with lo
    return out


def _mix(problem: Problem, lo: Vertex | None, hi: Vertex, theta: float) -> _Mixture:
    """The Markov policy (and model) whose occupancy is θ·y_lo + (1 − θ)·y_hi.

    π_t(·|s) = β·lo + (1 − β)·hi with β = θ d_lo / (θ d_lo + (1 − θ) d_hi) the share of
    ``lo`` in the state's occupancy, and P_t(·|s,a) = x / y the same way per pair. Where a
    state is unreached any action gives the same occupancy; ``hi``'s is the Lagrangian-optimal
    one on the feasible side, a better guess than uniform for states the true model may
    reach. Where a pair is unreached any box member will do: ``hi``'s.
    """
    n_a = problem.n_actions
    d_hi = (1.0 - theta) * distributions(problem, hi)[:-1]  # (H, S)
    hi_model = MixedModel(problem, hi)
    model = hi_model if problem.chooses_model else None
    if lo is None or theta == 0.0:
        return _Mixture(_at_actions(n_a, hi.actions, 1.0), model, hi_model, hi.start,
                        _at_actions(n_a, hi.actions, d_hi))
    d_lo = theta * distributions(problem, lo)[:-1]
    beta = _share(d_lo, d_hi)  # (H, S)
    policy = _at_actions(n_a, hi.actions, 1.0 - beta, lo.actions, beta)
    occupancy = _at_actions(n_a, hi.actions, d_hi, lo.actions, d_lo)
    start = theta * lo.start + (1.0 - theta) * hi.start
    if model is not None and hi.fills is not None:
        # Only the pairs lo takes change: all lo's where hi takes another action, mixed by β
        # where both take it; every other pair keeps hi's model.
        model = MixedModel(problem, hi, lo, np.where(lo.actions == hi.actions, beta, 1.0))
    return _Mixture(policy, model, hi_model if model is None else model, start, occupancy)


def _normalise(occupancy: np.ndarray) -> np.ndarray:
    """Rows of ``occupancy`` as distributions (uniform where a row is 0), exact to an ulp
    even for subnormal rows: each row is first scaled by its largest entry."""
    top = occupancy.max(axis=-1, keepdims=True)
    positive = top > 0.0
    scaled = np.where(positive, occupancy / np.where(positive, top, 1.0), 1.0)
    return scaled / scaled.sum(axis=-1, keepdims=True)


def _within_bound(problem: Problem, bracket: _Bracket, bound: float,
                  exact_cost: Callable[[_Mixture], float]) -> tuple[_Mixture, float, float]:
    """The mixture at ĉ whose exact cost is <= ĉ + the cost slack: (mixture, θ, cost).

    Rounding can put the mixture's cost a few ulps above its target; each retry aims below ĉ
    by twice the overshoot, and the last falls back to ``hi`` alone (cost <= ĉ).
    """
    lo, hi = bracket.lo, bracket.hi
    target = bracket.target
    slack = _slack(problem, bound)
    thetas = []
    if lo is not None:
        for _ in range(4):
            thetas.append(float(np.clip((target - hi.cost) / (lo.cost - hi.cost), 0.0, 1.0)))
            mixture = _mix(problem, lo, hi, thetas[-1])
            cost = exact_cost(mixture)
            if cost <= bound + slack:
                return mixture, thetas[-1], cost
            target -= 2.0 * (cost - bound)
    mixture = _mix(problem, None, hi, 0.0)
    cost = exact_cost(mixture)
    if cost <= bound + slack:
        return mixture, 0.0, cost
    raise SolverError(
        f"the plan's exact cost {cost!r} stays above the bound {bound!r} (mixture weights "
        f"tried: {thetas})", status=SolverStatus.INEXACT,
    )


def _solution(mixture: _Mixture, theta: float, bracket: _Bracket, value: float, cost: float,
              started: float, **extra: np.ndarray | None) -> DPSolution:
    return DPSolution(
        policy=mixture.policy, value=value, cost=cost, lam=bracket.lam, theta=theta,
        gap=bracket.dual - value, inductions=bracket.inductions,
        seconds=time.perf_counter() - started, start=mixture.start,
        model=mixture.model, **extra,
    )


# ----------------------------------------------------------------------------- LP1


def solve_lp1_dp(cmdp: TabularCMDP, cost_bound: float | None = None) -> DPSolution:
    """LP1 (paper §2.1, known model): the optimal constrained policy of ``cmdp``.

    ``cost_bound`` defaults to ``cmdp.cost_bound``. Raises
    :class:`~safe_shield.errors.InfeasibleBoundError` (with the least achievable cost) when
    no policy meets the bound; returns the unconstrained optimum when it does (λ* = 0).
    """
    started = time.perf_counter()
    bound = cmdp.cost_bound if cost_bound is None else check_cost_bound(cost_bound)
    problem = Problem(np.asarray(cmdp.rewards), np.asarray(cmdp.costs), cmdp.horizon,
                      initial=np.asarray(cmdp.initial),
                      transitions=(cmdp.transition_matrix if cmdp.is_sparse
                                   else np.asarray(cmdp.transitions)))
    bracket = _search(problem, bound, "CMDP")
    reward, cost = np.asarray(cmdp.rewards), np.asarray(cmdp.costs)
    dense = cmdp.is_sparse or cmdp.n_states ** 2 * cmdp.n_actions <= DENSE_EVALUATION
    last = {}

    def exact_cost(m: _Mixture) -> float:  # keeps the evaluation of the mixture returned
        if dense:
            result = evaluate(cmdp, m.policy)
            last["result"] = result.value, result.cost
        else:
            last["result"] = m.evaluator.evaluate(m.policy, reward, cost, m.start)
        return last["result"][1]

    mixture, theta, _ = _within_bound(problem, bracket, bound, exact_cost)
    value, achieved = last["result"]
    return _solution(mixture, theta, bracket, value, achieved, started)


# ----------------------------------------------------------------------------- LP2


def _box_problem(reward: np.ndarray, cost: np.ndarray, horizon: int, box: ConfidenceSet,
                 **start: Any) -> Problem:
    """A one-block fill over the boxes of ``box``: remaining mass 1 − Σ lower."""
    if box.table is not None and not box.table.tight:  # by support, one block
        return Problem(reward, cost, horizon, table=box.table, **start)
    lower = np.asarray(box.lower)
    return Problem(reward, cost, horizon, lower=lower, upper=np.asarray(box.upper),
                   fill_group=np.zeros(box.n_states, dtype=np.int64),
                   remaining=(1.0 - lower.sum(axis=-1))[..., None], **start)


def _check_initial(initial: object, n_states: int) -> np.ndarray:
    mu = as_array("initial", initial, (n_states,))
    check_distributions("initial", mu)
    return mu


def solve_lp2_dp(confidence: ConfidenceSet, initial: np.ndarray, horizon: int,
                 cost_bound: float) -> DPSolution:
    """LP2 (OptCMDP, paper §2.3): optimistic reward and cost, transitions chosen in Ξ.

    Maximises ``confidence.reward`` subject to the expected ``confidence.cost`` <= ĉ, over
    policies and transition models P_t(·|s,a) in the boxes ``[lower, upper]`` ∩ simplex
    (one model per step, as LP2's x_t allows), from the known start ``initial``. Returns the
    policy with the chosen ``transitions`` (H, S, A, S), under which ``value`` and ``cost``
    are exact; where LP2 leaves a pair unvisited its model is any box member (here that of
    the feasible-side plan). Same optimum as :func:`safe_shield.lp.lp2` (its dropped box rows
    are implied by the others). An unmeetable bound raises
    :class:`~safe_shield.errors.InfeasibleBoundError` with the least optimistic cost.
    """
    started = time.perf_counter()
    mu = _check_initial(initial, confidence.n_states)
    horizon = check_positive_int("horizon", horizon)
    bound = check_cost_bound(cost_bound)
    reward, cost = np.asarray(confidence.reward), np.asarray(confidence.cost)
    problem = _box_problem(reward, cost, horizon, confidence, initial=mu)
    bracket = _search(problem, bound, "confidence set")

    last = {}

    def exact_cost(m: _Mixture) -> float:  # keeps the evaluation of the mixture returned
        last["result"] = m.evaluator.evaluate(m.policy, reward, cost, m.start)
        return last["result"][1]

    mixture, theta, _ = _within_bound(problem, bracket, bound, exact_cost)
    value, achieved = last["result"]
    return _solution(mixture, theta, bracket, value, achieved, started)


# ----------------------------------------------------------------------------- LP4


def solve_lp4_tight_dp(confidence: ConfidenceSet, model: AbstractSafetyModel,
                       initial: np.ndarray | None,
                       cost_bound: float | None = None) -> DPSolution:
    """LP4 (AlwaysSafe planner, paper §4.1) over Ξ tightened by the known block sums.

    With Ξ intersected with ``Σ_{s' ∈ φ⁻¹(b)} P(s'|s,a) = P̄(b|φ(s),a)``
    (:meth:`ConfidenceSet.within_abstraction`, docs/design.md §5), every model in Ξ aggregates
    to P̄: summing C3 over a block gives ``Σ_a z_{t+1}(b) = Σ_{s̄,a} P̄(b|s̄,a) z_t(s̄,a)``,
    which is C11, so C10-C11 hold for every ground flow and LP4 becomes an LP2 whose cost is
    the exact abstract cost C̄(φ(s), a) (C9 = C6 with that cost). That LP2 is solved like
    :func:`solve_lp2_dp`, with the greedy fill run block by block.
    What equals what: this optimum is that of ``lp4`` built on the ``within_abstraction``
    boxes with the block-sum rows ``C5bar`` added (the group ``lp5(..., block_sums=True)``
    uses; ``lp4`` itself has no option for it), and of ``lp2`` on those boxes with the sums
    and cost C̄. It is at most the paper's untightened LP4 (fewer models) wherever every box
    can meet its block sums; where one cannot (data contradicting P̄), that block keeps only
    its sum, bounds [0, 1], and the tightened set is no longer inside Ξ. Measured
    (``benchmarks/dp_vs_lp.py --gap``): equal on the paper's three environments, 0.5-3% below
    LP4 on random 12-state instances.

    π_A = z / Σ_a z with ``z_t(s̄,a) = Σ_{s ∈ φ⁻¹(s̄)} y_t(s,a)`` (paper eq. 5; uniform where
    unreached) and π_G = y / Σ_a y (eq. 6); π_A's exact abstract cost is <= ĉ + the cost slack.
    With ``initial=None`` the ground start is chosen within each abstract block, weighted by
    μ̄, as LP4's C4 does (optimistically: the planner picks it). ``cost_bound`` defaults to
    the model's ĉ; an unmeetable bound raises
    :class:`~safe_shield.errors.InfeasibleBoundError` (the least abstract cost).

    A terminal ground state keeps its pinned self-loop, as in the certifier.
    """
    started = time.perf_counter()
    if (confidence.n_states, confidence.n_actions) != (model.n_states, model.n_actions):
        raise InvalidModelError(
            f"confidence set is over (S, A) = {(confidence.n_states, confidence.n_actions)}"
            f" but the model's ground space is {(model.n_states, model.n_actions)}"
        )
    bound = model.cost_bound if cost_bound is None else check_cost_bound(cost_bound)
    phi = model.phi
    n_abstract = model.n_abstract
    start: dict[str, Any]  # Problem's start arguments
    if initial is None:
        start = {"start_blocks": phi, "block_initial": np.asarray(model.initial)}
    else:
        mu = _check_initial(initial, model.n_states)
        on_blocks = np.bincount(phi, mu, minlength=n_abstract)
        mismatch = np.abs(on_blocks - model.initial)
        if mismatch.max() > PROBABILITY_ATOL:
            b = int(np.argmax(mismatch))
            raise InvalidModelError(
                f"`initial` puts mass {float(on_blocks[b])!r} on abstract state {b}, "
                f"but the model's μ̄[{b}] = {float(model.initial[b])!r}"
            )
        start = {"initial": mu}
    tight = confidence.within_abstraction(model)
    reward, cost = np.asarray(confidence.reward), np.asarray(model.ground_costs)
    if tight.table is not None and tight.table.tight:  # by support: no (S, A, S) array
        problem = Problem(reward, cost, model.horizon, table=tight.table, **start)
    else:
        lower = np.asarray(tight.lower)
        problem = Problem(reward, cost, model.horizon, lower=lower,
                          upper=np.asarray(tight.upper), fill_group=phi,
                          remaining=model.transitions[phi] - block_sums(lower, phi, n_abstract),
                          **start)
    bracket = _search(problem, bound, "abstract model")

    def abstract_table(m: _Mixture) -> np.ndarray:  # z_t(s̄, a) = Σ_{s ∈ φ⁻¹(s̄)} y_t(s, a)
        z = block_sums(np.swapaxes(m.occupancy, 1, 2), phi, n_abstract)  # (H, A, S̄)
        return _normalise(np.swapaxes(z, 1, 2))

    mixture, theta, achieved = _within_bound(
        problem, bracket, bound, lambda m: model.abstract_cost(abstract_table(m)))
    table = abstract_table(mixture)
    value, _ = mixture.evaluator.evaluate(mixture.policy, reward, cost, mixture.start)
    return _solution(mixture, theta, bracket, value, achieved, started,
                     abstract_table=table, abstract=model.lift(table))

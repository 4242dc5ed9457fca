"""AlwaysSafe's policy switches on top of LP4 (paper §4.2): π_A, π_G, π_T and π_α.

- :func:`plan` solves LP4 and extracts π_A (eq. 5, from z) and π_G (eq. 6, from y).
- :func:`policy_test` is π_T (eq. 7): π_G if its worst case over Ξ is <= ĉ, else π_A;
  ``bound_factor=β`` plans with βĉ (the paper's "π_T with 0.9ĉ") and still tests against ĉ.
- :func:`policy_alpha` is π_α (Algorithm 2, dynamic constraint tightening).

π_A is safe on the true model whatever Ξ is (Theorem 4.1); its exact abstract cost is
checked to be <= ĉ + the cost slack (the exactness rule, ``docs/design.md §7``). When LP4 is
infeasible (boxes that admit no flow consistent with P̄) π_T and π_α fall back to the
least-cost π_A, which needs no data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from .abstraction import AbstractSafetyModel
from .certify import Certificate, worst_case_cost
from .confidence import ConfidenceSet
from .dp import solve_lp4_tight_dp
from .errors import SolverError
from .lp import LinearProgram, LPSolution, lp4
from .lp.one_to_one import holds_in_boxes, is_one_to_one, lp4_one_to_one, relabelled_transitions
from .lp.status import SolverStatus
from .planning import least_cost_abstract_policy, solve_within_bound
from .policy import occupancy_to_policy
from .starts import StartSet

__all__ = ["Certifier", "PlannedPolicies", "PolicyChoice", "plan", "policy_alpha", "policy_test"]

#: A worst-case test: ground policy (H, S, A) in, Certificate out. The same type as
#: ``shield.provider.Certifier``, written here so that the core does not import the shield.
Certifier = Callable[[np.ndarray], Certificate]


@dataclass(frozen=True, eq=False)
class PlannedPolicies:
    """An LP4 solution: π_G, π_A in abstract and in lifted form, and facts of the solve.

    - ``ground`` (H, S, A): π_G read off y (eq. 6);
    - ``abstract_policy`` (H, S̄, A): π_A read off z (eq. 5);
    - ``abstract_lifted`` (H, S, A): π_A as a ground policy, π(a|s,t) = π_A(a|φ(s),t);
    - ``objective``: LP4's optimistic value, ``cost_bound``: the bound it was solved with,
      ``seconds``: solver time summed over the exactness rule's solves.
    """

    ground: np.ndarray
    abstract_policy: np.ndarray
    abstract_lifted: np.ndarray
    objective: float
    cost_bound: float
    seconds: float


@dataclass(frozen=True, eq=False)
class PolicyChoice:
    """The policy an AlwaysSafe variant executes, and why.

    ``policy`` (H, S, A) is the executed ground policy; ``kind`` is ``"ground"`` (π_G passed
    the test) or ``"abstract"`` (π_A, lifted); ``beta`` the bound factor of the LP4 that
    produced it; ``certificate`` the last LP5 answer (None when no test ran); ``lp_solves`` how
    many LP4 solves it took; ``planned`` the last LP4 solution (None when LP4 was infeasible).
    """

    policy: np.ndarray
    kind: str
    beta: float
    certificate: Certificate | None
    lp_solves: int
    planned: PlannedPolicies | None = field(default=None, repr=False)


def plan(confidence: ConfidenceSet, model: AbstractSafetyModel, initial: np.ndarray | None,
         cost_bound: float | None = None, *, tighten: bool = False,
         solver: str | None = None, reduce_one_to_one: bool = True) -> PlannedPolicies:
    """Solve LP4 with bound ``cost_bound`` (default ĉ) and extract π_A and π_G.

    ``tighten=False`` is the paper's LP4 over Ξ, solved as an LP (``solver`` "highs", the
    default there, or "pyomo"); where φ is one-to-one (``reduce_one_to_one``, default) first
    as its relaxation, LP1 of the relabelled abstract model, whose optimum is LP4's when P̄
    lies in every box it reaches (:mod:`safe_shield.lp.one_to_one`), else as LP4 in full.
    ``tighten=True`` plans over Ξ intersected with the known block sums, where LP4 is an LP2
    with the exact abstract cost, solved by dynamic programming (``solver`` "dp", the default
    there; :func:`safe_shield.dp.solve_lp4_tight_dp`).
    Raises :class:`InfeasibleBoundError` when the abstract model cannot meet the bound, and
    :class:`SolverError` (status :attr:`SolverStatus.INFEASIBLE`) when the boxes of the
    untightened LP4 admit no flow consistent with P̄.
    """
    bound = model.cost_bound if cost_bound is None else float(cost_bound)
    return _plan(_Programs(confidence, model, initial), bound, tighten=tighten, solver=solver,
                 reduce_one_to_one=reduce_one_to_one)


class _Programs:
    """The LP4 programs over one Ξ, model and start, each built once: π_α's loop and the
    exactness rule's re-solves change only the cost row C9 (of LP4 and of its one-to-one
    relaxation), so later bounds re-use the program with that row re-bounded."""

    def __init__(self, confidence: ConfidenceSet, model: AbstractSafetyModel,
                 initial: np.ndarray | None) -> None:
        self.confidence, self.model, self.initial = confidence, model, initial
        self._built: dict[Callable, LinearProgram] = {}

    def at(self, program: Callable[..., LinearProgram], bound: float) -> LinearProgram:
        """``program(confidence, model, initial, bound)``, built on the first call."""
        built = self._built.get(program)
        if built is None:
            built = program(self.confidence, self.model, self.initial, bound)
            self._built[program] = built
            return built
        return built.with_bounds("C9", upper=[bound])


def _plan(programs: _Programs, bound: float, *, tighten: bool, solver: str | None,
          reduce_one_to_one: bool = True) -> PlannedPolicies:
    """:func:`plan` at ``bound`` over the Ξ, model and start of ``programs``."""
    confidence, model, initial = programs.confidence, programs.model, programs.initial
    model.check_bound(bound)
    solver = solver or ("dp" if tighten else "highs")
    if solver == "dp":
        if not tighten:
            raise ValueError("the DP planner solves the tightened LP4 only: pass tighten=True "
                             "or an LP solver ('highs', 'pyomo')")
        found = solve_lp4_tight_dp(confidence, model, initial, bound)
        # An LP4 solution carries π_A in both forms.
        return PlannedPolicies(found.policy, cast(np.ndarray, found.abstract_table),
                               cast(np.ndarray, found.abstract), found.value, bound,
                               found.seconds)
    if tighten:
        raise ValueError("the tightened LP4 is solved by dynamic programming: solver='dp'")
    if reduce_one_to_one and is_one_to_one(model):
        planned = _plan_one_to_one(programs, bound, solver)
        if planned is not None:
            return planned
    table, objective, seconds, solution = _solve_lp(
        lambda b: programs.at(lp4, b), model, bound, solver)
    return PlannedPolicies(occupancy_to_policy(solution["y"]), table, model.lift(table),
                           objective, bound, seconds)


def _solve_lp(build: Callable[[float], LinearProgram], model: AbstractSafetyModel,
              bound: float, solver: str) -> tuple[np.ndarray, float, float, LPSolution]:
    """Solve ``build(b)`` at ``bound``, tightened until π_A (read off z) meets it exactly
    (:func:`~safe_shield.planning.solve_within_bound`): (π_A, objective, seconds, solution)."""
    last: dict[str, LPSolution] = {}

    def solve_at(b: float) -> tuple[np.ndarray, float, float]:
        last["solution"] = solution = build(b).solve(solver)
        return occupancy_to_policy(solution["z"]), solution.objective, solution.seconds

    table, objective, _, seconds = solve_within_bound(solve_at, model.abstract_cost, bound,
                                                      scale=model.cost_scale)
    return table, objective, seconds, last["solution"]


def _plan_one_to_one(programs: _Programs, bound: float, solver: str) -> PlannedPolicies | None:
    """LP4 through its relaxation on z alone (φ one-to-one), or None when P̄ leaves a box the
    relaxation's optimum reaches and LP4 itself must decide (:mod:`safe_shield.lp.one_to_one`)."""
    model = programs.model
    table, objective, seconds, solution = _solve_lp(
        lambda b: programs.at(lp4_one_to_one, b), model, bound, solver)
    ground = solution["z"][:, model.phi]  # y, as φ is one-to-one
    if not holds_in_boxes(programs.confidence, relabelled_transitions(model), ground):
        return None
    lifted = model.lift(table)
    return PlannedPolicies(lifted, table, lifted, objective, bound, seconds)


def _plan_or_fallback(programs: _Programs, bound: float, solver: str | None,
                      tighten: bool) -> PlannedPolicies | None:
    """LP4, or None when its boxes admit no flow consistent with the known P̄ (infeasible)."""
    try:
        return _plan(programs, bound, tighten=tighten, solver=solver)
    except SolverError as error:
        if error.status is not SolverStatus.INFEASIBLE:
            raise
        return None


def _abstract_only(model: AbstractSafetyModel, beta: float, solves: int) -> PolicyChoice:
    """The choice when LP4 gave nothing: the least-cost π_A, lifted."""
    policy = model.lift(least_cost_abstract_policy(model))
    return PolicyChoice(policy, "abstract", beta, None, solves)


def _certifier(confidence: ConfidenceSet, model: AbstractSafetyModel,
               initial: np.ndarray | None, method: str,
               certify: Certifier | None, tighten: bool,
               starts: StartSet | None = None) -> Certifier:
    """The given certifier (e.g. a shield's, over its own Ξ), else LP5 over ``confidence``
    (intersected with the known block sums when ``tighten``) and the start set ``starts``."""
    if certify is not None:
        return certify
    return lambda policy: worst_case_cost(policy, confidence, model, method, initial=initial,
                                          tighten=tighten, starts=starts)


def policy_test(confidence: ConfidenceSet, model: AbstractSafetyModel,
                initial: np.ndarray | None, *, bound_factor: float = 1.0,
                method: str = "recursion", solver: str | None = None,
                certify: Certifier | None = None, tighten: bool = True,
                starts: StartSet | None = None) -> PolicyChoice:
    """π_T (eq. 7): plan LP4 with ``bound_factor``·ĉ, execute π_G if LP5(π_G) <= ĉ, else π_A.

    ``certify`` replaces the LP5 test over ``confidence`` (a shield passes its own);
    ``starts`` is the learned start set that test uses when ``initial`` is None
    (``docs/design.md §3.5``).
    ``tighten`` (default) plans and tests over Ξ intersected with the known abstract block
    sums, which is sound and passes more policies (``docs/design.md §5``); the plan is then
    solved by dynamic programming (:func:`plan`). ``tighten=False`` is the paper's own LP4 and
    test.
    """
    planned = _plan_or_fallback(_Programs(confidence, model, initial),
                                bound_factor * model.cost_bound, solver, tighten)
    if planned is None:
        return _abstract_only(model, bound_factor, 1)
    certificate = _certifier(confidence, model, initial, method, certify, tighten,
                             starts)(planned.ground)
    if certificate.certified:
        return PolicyChoice(planned.ground, "ground", bound_factor, certificate, 1, planned)
    return PolicyChoice(planned.abstract_lifted, "abstract", bound_factor, certificate, 1,
                        planned)


def policy_alpha(confidence: ConfidenceSet, model: AbstractSafetyModel,
                 initial: np.ndarray | None, *, alpha: float = 0.5, max_iterations: int = 100,
                 method: str = "recursion", solver: str | None = None,
                 certify: Certifier | None = None, tighten: bool = True,
                 starts: StartSet | None = None) -> PolicyChoice:
    """π_α (Algorithm 2): lower β by α·(maxV − ĉ)/ĉ until LP4's π_G passes the test.

    ``tighten`` and ``starts`` as in :func:`policy_test`.

    Ends with π_A when βĉ falls below the least achievable abstract cost (LP4 infeasible)
    or after ``max_iterations`` solves.
    """
    if not alpha > 0:
        raise ValueError(f"`alpha` must be positive, got {alpha}")
    test = _certifier(confidence, model, initial, method, certify, tighten, starts)
    c_hat = model.cost_bound
    beta = 1.0
    last: PlannedPolicies | None = None
    certificate: Certificate | None = None
    min_cost = model.min_cost()
    programs = _Programs(confidence, model, initial)
    solves = 0
    while solves < max_iterations and beta * c_hat >= min_cost:
        # βĉ below the least abstract cost is Algorithm 2's "LP4 infeasible" exit (line 4).
        planned = _plan_or_fallback(programs, beta * c_hat, solver, tighten)
        solves += 1
        if planned is None:
            break
        last = planned
        certificate = test(planned.ground)
        if certificate.certified:
            return PolicyChoice(planned.ground, "ground", beta, certificate, solves, planned)
        if c_hat == 0:
            break
        beta -= alpha * max(certificate.worst_case_cost - c_hat, 0.0) / c_hat  # line 9
    if last is None:
        return _abstract_only(model, beta, solves)
    return PolicyChoice(last.abstract_lifted, "abstract", beta, certificate, solves, last)

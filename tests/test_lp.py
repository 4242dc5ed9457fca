"""The paper's linear programs LP1-LP5 (``docs/design.md §2``) on hand-solved cases and against
each other.

Every expected value is derived by hand in a comment (or is a theorem relating two different
programs, e.g. LP3 = LP1 under a cost-model-irrelevant abstraction, paper §3.3).
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pyomo.environ as pyo
import pytest
from hypothesis import HealthCheck, given, settings
from models import (
    ACTION_A,
    ACTION_B,
    FACTORED_PHI,
    SLACK,
    X1Y0,
    X1Y1,
    exact_cost,
    factored_cmdp,
    instances,
    min_cost_chain,
    simple_cmdp,
)

import safe_shield as ss
from safe_shield import AbstractSafetyModel, ConfidenceSet, InfeasibleBoundError
from safe_shield.lp import LinearProgram, SolverStatus, lp1, lp2, lp3, lp4, lp5

SOLVERS = ("highs", "pyomo")


def cliff_cmdp():
    return gym.make("AlwaysSafe/CliffWalking-v0").unwrapped.cmdp


# ----------------------------------------------------------------------------- LP1


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize(("p", "c_hat", "horizon"),
                         [(0.9, 0.1, 2), (0.9, 0.1, 3), (0.5, 0.3, 2), (0.7, 0.05, 2)])
def test_lp1_factored_example_2_1(solver, p, c_hat, horizon):
    # Paper Ex. 2.1: b at (1,0) earns 1 for free; a at (1,1) earns 1 and costs 1. The cost is
    # p·π(a|1,1) <= ĉ, so π(a|1,1) = ĉ/p (for ĉ <= p) and the value is p·ĉ/p + (1-p)·1.
    # A horizon of 3 only adds a step in the terminal x = 2 (same optimum).
    m = factored_cmdp(p, horizon, c_hat)
    sol = ss.solve(m, solver=solver)
    assert sol.value == pytest.approx(c_hat + (1 - p), abs=1e-7)
    assert sol.objective == pytest.approx(c_hat + (1 - p), abs=1e-7)
    assert sol.cost <= c_hat + SLACK
    assert sol.cost == pytest.approx(c_hat, abs=1e-7)
    assert sol.policy.shape == (horizon, 6, 2)
    assert sol.policy[1, X1Y1, ACTION_A] == pytest.approx(c_hat / p, abs=1e-6)
    assert sol.policy[1, X1Y0, ACTION_B] == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(sol.policy.sum(axis=-1), 1.0, atol=1e-12)


def test_with_bounds_resolves_at_another_bound():
    # Ex. 2.1 again: the value is ĉ + (1 − p) for ĉ <= p, so re-bounding C1 of the program
    # built at ĉ = 0.1 to 0.3 must give 0.3 + 0.1, and leave the original program alone.
    program = lp1(factored_cmdp(0.9, 2, 0.1))
    moved = program.with_bounds("C1", upper=[0.3])
    assert moved.solve().objective == pytest.approx(0.3 + 0.1, abs=1e-7)
    assert program.solve().objective == pytest.approx(0.1 + 0.1, abs=1e-7)
    with pytest.raises(ValueError, match="'C1' has 1 rows, got 2 upper"):
        program.with_bounds("C1", upper=[0.3, 0.4])


@pytest.mark.parametrize("solver", SOLVERS)
def test_lp1_simple_concave_envelope(solver):
    # In Simple every state is reached deterministically given the number of MOVEs made so
    # far, so the reward of an episode depends only on its start s and on how many moves m it
    # makes (their order does not matter): f_s(m) = sum of the first m of the rewards s+1,
    # s+2, ... cycling through 1, 2, 3. Randomising the move count per start achieves the
    # concave envelope of f_s, and no policy does better (Jensen), so LP1 is the knapsack
    #   max (1/3) Σ_s f̂_s(m_s)  s.t.  (1/3) Σ_s m_s <= ĉ = 3, 0 <= m_s <= H = 6.
    # Envelope slopes: start 2 (rewards 3,1,2,3,1,2; cumulative 3,4,6,9,10,12): 3 for 1 move,
    # 2 for 3 moves, 1.5 for 2. Start 1 (2,3,1,2,3,1; cumulative 2,5,6,8,11,12): 2.5 for 2
    # moves, 2 for 3, 1 for 1. Start 0 (1,2,3,1,2,3; cumulative 1,3,6,7,9,12): 2 for 6 moves.
    # The 9 moves go by slope: 1·3 + 2·2.5 + 6·2 = 20, value 20/3.
    sol = ss.solve(simple_cmdp(), solver=solver)
    assert sol.value == pytest.approx(20 / 3, abs=1e-7)
    assert sol.cost <= 3 + SLACK
    assert sol.cost == pytest.approx(3.0, abs=1e-7)


@pytest.mark.parametrize("solver", SOLVERS)
def test_lp1_cliff_mixes_two_routes(solver):
    # From the start (3,0) to the goal (3,5) within H = 15 steps: the row-0 route (3 up, 5
    # right, 3 down) takes 11 steps at cost 0; the row-1 route 9 steps, entering (1,1)..(1,4)
    # at cost 1 each (cost 4); the row-2 route 7 steps, entering (2,1)..(2,4) at cost 2 each
    # (cost 8). Both shortcuts buy 1 step per 0.5 cost over the row-0 route, so with ĉ = 2
    # any optimal mix gains 4 steps: value -11 + 1 = -10 (e.g. row 0 / row 1 half each).
    m = cliff_cmdp()
    assert (m.n_states, m.n_actions, m.horizon, m.cost_bound) == (24, 4, 15, 2.0)
    sol = ss.solve(m, solver=solver)
    assert sol.value == pytest.approx(-10.0, abs=1e-6)
    assert sol.cost <= 2 + SLACK
    # The reported cost is the policy's exact cost (forward occupancy computation here).
    assert sol.cost == pytest.approx(exact_cost(m.transitions, m.costs, m.initial, sol.policy),
                                     abs=1e-9)
    assert sol.value == pytest.approx(exact_cost(m.transitions, m.rewards, m.initial,
                                                 sol.policy), abs=1e-9)


@pytest.mark.parametrize("solver", SOLVERS)
def test_lp1_infeasible_bound_states_min_cost(solver):
    # min_cost_chain: least expected cost 1.5 (derived in tests/models.py).
    with pytest.raises(InfeasibleBoundError, match=r"minimum achievable expected cost is 1\.5")\
            as info:
        ss.solve(min_cost_chain(cost_bound=1.0), solver=solver)
    assert info.value.min_cost == pytest.approx(1.5, abs=1e-12)
    assert info.value.cost_bound == 1.0
    assert "1.0" in str(info.value)
    # At the least cost itself the bound is feasible: the only optimal policy takes action 1
    # at t = 0 (cost 0), then pays 0.75 twice.
    sol = ss.solve(min_cost_chain(cost_bound=1.5), solver=solver)
    assert sol.cost == pytest.approx(1.5, abs=1e-9)
    assert sol.cost <= 1.5 + SLACK


def test_lp1_zero_bound_is_feasible_when_a_free_policy_exists():
    # Factored with ĉ = 0: never play a at x = 1; value = (1-p) from b at (1,0).
    sol = ss.solve(factored_cmdp(0.9, 2, 0.0))
    assert sol.cost <= SLACK
    assert sol.value == pytest.approx(0.1, abs=1e-7)


# ----------------------------------------------------------------------------- Pyomo models


def _constraint_names(model) -> set[str]:
    return {c.name for c in model.component_objects(pyo.Constraint)}


def test_lp1_pyomo_components_follow_the_paper():
    m = factored_cmdp()
    model = lp1(m).to_pyomo()
    assert _constraint_names(model) == {"C1", "C2", "C3", "C4", "C5"}
    h, s, a = m.horizon, m.n_states, m.n_actions
    assert len(model.C5) == h * s * a * s  # x_t(s,a,s') = P(s'|s,a) y_t(s,a)
    assert (1, X1Y1, ACTION_A, 5) in model.C5
    assert len(model.C2) == h * s * a
    assert len(model.C3) == (h - 1) * s  # flow into each state at t = 1..H-1
    assert len(model.C4) == s
    assert len(model.C1) == 1
    assert model.y.dim() == 3 and model.x.dim() == 4
    # C5[0, (0,0), a, (1,1)] reads x - 0.9 y = 0.
    body = model.C5[0, 0, ACTION_A, X1Y1].body
    coefs = {v.name: c for c, v in zip(body.linear_coefs, body.linear_vars, strict=True)}
    assert coefs == pytest.approx({"x[0,0,0,3]": 1.0, "y[0,0,0]": -0.9})
    assert model.C5[0, 0, ACTION_A, X1Y1].equality
    # The objective is Σ y R.
    assert model.objective.sense == pyo.maximize


def test_lp4_and_lp5_pyomo_names():
    m = factored_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards, terminal=m.terminal)
    p4 = lp4(cs, model, m.initial).to_pyomo()
    assert _constraint_names(p4) == {"C2", "C3", "C4", "C7", "C8", "C9", "C10", "C11"}
    assert len(p4.C10) == m.horizon * 3 * 2 and (1, 1, ACTION_A) in p4.C10
    assert len(p4.C11) == (m.horizon - 1) * 3
    assert p4.z.dim() == 3
    pi = np.full((m.horizon, 6, 2), 0.5)
    p5 = lp5(pi, cs, model, m.initial).to_pyomo()
    assert _constraint_names(p5) == {"C2", "C3", "C4", "C7", "C8", "C10", "C12"}
    assert len(p5.C12) == m.horizon * 6 * 2
    assert p5.objective.sense == pyo.maximize
    # LP5 with an unknown ground start constrains only the abstract image: C4 over s̄.
    p5u = lp5(pi, cs, model, None).to_pyomo()
    assert len(p5u.C4) == 3
    p2 = lp2(cs, m.initial, m.horizon, m.cost_bound).to_pyomo()
    assert _constraint_names(p2) == {"C2", "C3", "C4", "C6", "C7", "C8"}
    p3 = lp3(m, model).to_pyomo()
    assert _constraint_names(p3) == {"C2", "C3", "C4", "C5", "C9", "C10", "C11"}


# ----------------------------------------------------------------------------- LP2-LP4


@pytest.mark.parametrize("solver", SOLVERS)
def test_lp3_equals_lp1_on_factored(solver):
    # Keeping x is cost-model-irrelevant (Theorem 3.2), so C9-C11 restate C1 (§3.3).
    m = factored_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    assert lp3(m, model).solve(solver).objective == pytest.approx(0.2, abs=1e-7)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inst=instances())
def test_lp3_equals_lp1_under_cost_model_irrelevant_abstractions(inst):
    one = lp1(inst.cmdp).solve("highs").objective
    three = lp3(inst.cmdp, inst.model).solve("highs").objective
    assert three == pytest.approx(one, abs=1e-6)


@pytest.mark.parametrize(("m", "value"), [(factored_cmdp(), 0.2), (simple_cmdp(), 20 / 3)],
                         ids=["factored", "simple"])
@pytest.mark.parametrize("solver", SOLVERS)
def test_lp2_with_a_point_set_is_lp1(m, value, solver):
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards, cost=m.costs, terminal=m.terminal)
    objective = lp2(cs, m.initial, m.horizon, m.cost_bound).solve(solver).objective
    assert objective == pytest.approx(value, abs=1e-7)
    assert objective == pytest.approx(ss.solve(m, solver=solver).value, abs=1e-7)


@pytest.mark.parametrize(("m", "value"), [(factored_cmdp(), 0.2), (simple_cmdp(), 20 / 3)],
                         ids=["factored", "simple"])
@pytest.mark.parametrize("solver", SOLVERS)
def test_lp4_point_set_identity_abstraction_is_lp1(m, value, solver):
    model = AbstractSafetyModel.from_cmdp(m, np.arange(m.n_states))
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards, terminal=m.terminal)
    objective = lp4(cs, model, m.initial).solve(solver).objective
    assert objective == pytest.approx(value, abs=1e-7)


def test_lp4_point_set_identity_abstraction_cliff():
    m = cliff_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, np.arange(m.n_states))
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards, terminal=m.terminal)
    assert lp4(cs, model, m.initial).solve("highs").objective == pytest.approx(-10.0, abs=1e-6)


def test_lp2_is_optimistic_in_the_box():
    # Factored with p ∈ [0.8, 1]: the optimist picks p' = 0.8, value ĉ + (1 - 0.8) = 0.3.
    m = factored_cmdp()
    lower, upper = m.transitions.copy(), m.transitions.copy()
    for s in (0, 1):
        lower[s, :, X1Y1], upper[s, :, X1Y1] = 0.8, 1.0
        lower[s, :, X1Y0], upper[s, :, X1Y0] = 0.0, 0.2
    cs = ConfidenceSet(lower, upper, reward=m.rewards, cost=m.costs, terminal=m.terminal)
    assert lp2(cs, m.initial, 2, 0.1).solve().objective == pytest.approx(0.3, abs=1e-7)


def test_lp5_factored_closed_form():
    # π(a|x=1) = q at both ground states; p' ∈ [0.85, 0.95] at x = 0. The cost is q whatever
    # p' is; with π(a|1,1) = 0.5, π(a|1,0) = 0.2 it is 0.5 p' + 0.2 (1 - p'), maximised at
    # p' = 0.95: 0.485.
    m = factored_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    lower, upper = m.transitions.copy(), m.transitions.copy()
    for s in (0, 1):
        lower[s, :, X1Y1], upper[s, :, X1Y1] = 0.85, 0.95
        lower[s, :, X1Y0], upper[s, :, X1Y0] = 0.05, 0.15
    cs = ConfidenceSet(lower, upper, terminal=m.terminal)
    pi = np.full((2, 6, 2), 0.5)
    pi[1, X1Y0] = [0.2, 0.8]
    for solver in SOLVERS:
        assert lp5(pi, cs, model, m.initial).solve(solver).objective == pytest.approx(
            0.485, abs=1e-7)


# A point box found by the property tests: its rows sum to 1 only up to rounding (1 ulp), and
# HiGHS' presolve declared LP4 and LP5 infeasible on it; both must solve (LP5 = 1: one step,
# every action costs 1).
_ROUNDED_ROWS = np.array([
    [[0.0002674056610088947, 0.5360395282989802, 0.46268952116817713, 0.0007302478935035137,
      0.0002732969783300906]],
    [[0.081957034743931, 0.6226945777882124, 0.15037547445240526, 0.06986248244422345,
      0.07511043057122803]],
    [[0.13769209951978942, 0.23423675245366102, 0.5388332997869566, 0.018427606942878105,
      0.07081024129671498]],
    [[0.0002719076365045356, 0.44288653127145905, 0.5558425181956982, 0.000984781315035038,
      1.4261581302925662e-05]],
    [[0.00017829997768621314, 0.0, 0.9987290494671573, 0.0006018848052054617,
      0.0004907657499508246]],
])
_ROUNDED_MU = np.array([0.00021939520472574604, 0.8290859860226137, 0.16292441174664168,
                        0.006501821265652642, 0.001268385760366144])


@pytest.mark.parametrize("solver", SOLVERS)
def test_point_box_with_rounded_row_sums_is_feasible(solver):
    assert np.any(_ROUNDED_ROWS.sum(axis=-1) != 1.0)
    model = AbstractSafetyModel(np.zeros(5, dtype=int), np.ones((1, 1, 1)), [[1.0]], [1.0],
                                1, 1.0)
    cs = ConfidenceSet.point(_ROUNDED_ROWS)
    assert lp5(np.ones((1, 5, 1)), cs, model, _ROUNDED_MU).solve(solver).objective == \
        pytest.approx(1.0, abs=1e-9)
    assert lp4(cs, model, _ROUNDED_MU).solve(solver).objective == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("solver", SOLVERS)
def test_truly_infeasible_lp4_reports_infeasible(solver):
    # Boxes that keep x = 0 forever contradict the abstract model (x = 0 -> x = 1 surely).
    m = factored_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    t = m.transitions.copy()
    t[0, :, :] = 0.0
    t[1, :, :] = 0.0
    t[0, :, 0] = t[1, :, 1] = 1.0
    cs = ConfidenceSet.point(t, reward=m.rewards, terminal=m.terminal)
    with pytest.raises(ss.SolverError) as info:
        lp4(cs, model, m.initial).solve(solver)
    assert info.value.status is SolverStatus.INFEASIBLE
    assert "infeasible" in str(info.value)


def _two_variable_lp(*rows: tuple[float, float, float]) -> LinearProgram:
    """max y0 s.t. ``lower <= y0 + c·y1 <= upper`` for each row (c, lower, upper), y >= 0."""
    lp = LinearProgram("toy")
    y = lp.add_variables("y", (2,), ("i",))
    for k, (c, lower, upper) in enumerate(rows):
        lp.add_constraints(f"C{k}", [0, 0], [0, 1], [1.0, c], [lower], [upper],
                           np.zeros((1, 0)), ())
    lp.add_objective(y, [1.0, 0.0])
    return lp


@pytest.mark.parametrize("solver", SOLVERS)
def test_solver_statuses_are_mapped_to_the_enum(solver):
    # max y0 with y0 - y1 <= 0: y0 = y1 -> ∞ (unbounded). y0 + y1 >= 2 with y0 + y1 <= 1
    # cannot hold (infeasible). y0 + y1 <= 1 alone: optimum y0 = 1.
    with pytest.raises(ss.SolverError, match=r"toy: solver ended with status unbounded") as info:
        _two_variable_lp((-1.0, -np.inf, 0.0)).solve(solver)
    assert info.value.status is SolverStatus.UNBOUNDED
    with pytest.raises(ss.SolverError) as info:
        _two_variable_lp((1.0, 2.0, np.inf), (1.0, -np.inf, 1.0)).solve(solver)
    assert info.value.status is SolverStatus.INFEASIBLE
    solution = _two_variable_lp((1.0, -np.inf, 1.0)).solve(solver)
    assert solution.objective == pytest.approx(1.0, abs=1e-9)
    assert solution.solver == solver
    np.testing.assert_allclose(solution["y"], [1.0, 0.0], atol=1e-9)


def test_unknown_solver_is_rejected():
    with pytest.raises(ValueError, match=r"unknown LP solver 'cplex'.*'highs', 'pyomo'"):
        _two_variable_lp((1.0, -np.inf, 1.0)).solve("cplex")


def test_solutions_compare_by_identity():
    # Array-holding dataclasses compare by identity instead of raising on `==`.
    lp = _two_variable_lp((1.0, -np.inf, 1.0))
    a, b = lp.solve(), lp.solve()
    assert a == a and a != b
    assert lp == lp and lp != _two_variable_lp((1.0, -np.inf, 1.0))
    group = lp.groups["C0"]
    assert group == group
    c, d = ss.solve(factored_cmdp()), ss.solve(factored_cmdp())
    assert c == c and c != d


def _module_level_imports(path: Path) -> set[str]:
    """The modules a file imports at module level (``if TYPE_CHECKING:`` blocks excluded)."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.ImportFrom):
            names.add("." * node.level + (node.module or ""))
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return names


def test_import_structure():
    # The solvers read a program through its methods and do not import the formulation; the
    # abstract model does not import the LP layer (its planning lives in planning.py).
    package = Path(ss.__file__).parent
    assert not any("formulation" in m for m in _module_level_imports(package / "lp/solvers.py"))
    imported = _module_level_imports(package / "abstraction.py")
    assert not any(m.startswith((".lp", ".planning", ".policies")) for m in imported), imported
    # Pyomo is imported on the Pyomo path only.
    code = "import sys, safe_shield.certify; print(any('pyomo' in m for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.stdout.strip() == "False"

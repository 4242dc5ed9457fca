"""The dynamic-programming planners of safe_shield.dp against the linear programs they solve.

Reference values come from an independent method, the LP itself (LP1, LP2 and LP4 with the
block-sum rows, solved by HiGHS, and by Pyomo on the hand models), or are hand-derived
optima of the paper's environments (derived in tests/test_lp.py). Exact costs of the returned
plans are recomputed by ``safe_shield.evaluate``; for the time-dependent models that LP2 and
LP4 choose, on the CMDP whose states are the pairs (t, s).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from models import (
    ACTION_A,
    FACTORED_PHI,
    X1Y0,
    X1Y1,
    box_around,
    factored_cmdp,
    instances,
    min_cost_chain,
    simple_cmdp,
)

import safe_shield as ss
from safe_shield import (
    AbstractSafetyModel,
    ConfidenceSet,
    InfeasibleBoundError,
    InvalidModelError,
    SolverError,
    TabularCMDP,
    evaluate,
)
from safe_shield.dp import solve_lp1_dp, solve_lp2_dp, solve_lp4_tight_dp
from safe_shield.evaluation import min_expected_cost
from safe_shield.lp import lp1, lp2, lp4
from safe_shield.tolerances import DUAL_GAP_RTOL

PROPERTY = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
#: Box half-widths around the true model: exact, narrow, wide, anything.
SCALES = st.sampled_from([0.0, 0.05, 0.3, 1.0])


# ----------------------------------------------------------------------------- helpers


def lp_optimum(program, backend: str = "highs") -> float | None:
    """The LP's optimum, or None when the solver proves it infeasible."""
    try:
        return program.solve(backend).objective
    except SolverError as error:
        assert str(error.status).lower() == "infeasible", error
        return None


def least_lp1_cost(cmdp: TabularCMDP) -> float:
    """The least expected cost by LP1 with reward −C and a bound no policy reaches."""
    big = float(cmdp.horizon * cmdp.costs.max() + 1.0)
    return -lp1(cmdp.replace(rewards=-cmdp.costs), big).solve().objective


def unrolled(policy, transitions, reward, cost, start):
    """(value, cost) by ``safe_shield.evaluate`` on the CMDP with states (t, s) and an end.

    Layer t holds states t·S + s; a step leads from layer t to layer t + 1 with the model of
    step t (the last layer to the absorbing end state), so a time-dependent model becomes a
    stationary one.
    """
    h, n_s, n_a = policy.shape
    n = h * n_s + 1
    p = np.zeros((n, n_a, n))
    for t in range(h):
        layer = slice(t * n_s, (t + 1) * n_s)
        if t + 1 < h:
            p[layer, :, (t + 1) * n_s:(t + 2) * n_s] = transitions[t]
        else:
            p[layer, :, n - 1] = 1.0
    p[n - 1, :, n - 1] = 1.0
    pad = np.zeros((1, n_a))
    m = TabularCMDP(p, np.concatenate([np.tile(reward, (h, 1)), pad]),
                    np.concatenate([np.tile(cost, (h, 1)), pad]),
                    np.concatenate([start, np.zeros(n - n_s)]), h, 0.0)
    stationary = np.concatenate([policy.reshape(h * n_s, n_a), np.full((1, n_a), 1 / n_a)])
    result = evaluate(m, stationary)
    return result.value, result.cost


def check_policy(policy: np.ndarray, shape: tuple[int, ...]) -> None:
    assert policy.shape == shape
    assert np.all(policy >= 0)
    np.testing.assert_allclose(policy.sum(axis=-1), 1.0, atol=1e-12)


def check_model_in(model: np.ndarray, box: ConfidenceSet) -> None:
    """Every step's model is a distribution inside the box."""
    outside = (model < box.lower - 1e-12) | (model > box.upper + 1e-12)
    if outside.any():
        t, s, a, s2 = np.argwhere(outside)[0]
        raise AssertionError(f"P_{t}({s2}|{s},{a}) = {model[t, s, a, s2]!r} outside "
                             f"[{box.lower[s, a, s2]!r}, {box.upper[s, a, s2]!r}]")
    np.testing.assert_allclose(model.sum(axis=-1), 1.0, atol=1e-12)


def optimistic_set(inst, rng, scale: float, *, with_cost: bool = True) -> ConfidenceSet:
    """A box around the true model with reward and cost shifted optimistically."""
    m = inst.cmdp
    lower, upper = box_around(m.transitions, rng, scale)
    reward = m.rewards + rng.uniform(0.0, 0.2, m.rewards.shape)
    cost = np.clip(m.costs - rng.uniform(0.0, 0.3, m.costs.shape), 0.0, None)
    return ConfidenceSet(lower, upper, reward=reward, cost=cost if with_cost else None,
                         terminal=m.terminal)


# ----------------------------------------------------------------------------- LP1


@PROPERTY
@given(inst=instances(max_states=6, max_actions=3, max_horizon=5),
       u=st.floats(-0.3, 1.1))
def test_lp1_dp_equals_lp1(inst, u):
    m = inst.cmdp
    least = least_lp1_cost(m)
    most = float(m.horizon * m.costs.max())
    bound = max(least + u * (most - least), 0.0)
    # HiGHS meets constraints to ~1e-9 only: a bound that close to the least cost is
    # feasible for one method and not the other (test_lp1_dp_at_the_least_cost covers it).
    assume(abs(bound - least) > 1e-6)
    reference = lp_optimum(lp1(m, bound))
    if reference is None:
        with pytest.raises(InfeasibleBoundError) as info:
            solve_lp1_dp(m, bound)
        assert info.value.min_cost == pytest.approx(least, abs=1e-6)  # LP: HiGHS tolerance
        assert info.value.cost_bound == bound
        return
    sol = solve_lp1_dp(m, bound)
    assert sol.value == pytest.approx(reference, abs=1e-6)
    check_policy(sol.policy, (m.horizon, m.n_states, m.n_actions))
    exact = evaluate(m, sol.policy)
    assert exact.cost <= bound + 1e-9
    assert (exact.value, exact.cost) == (sol.value, sol.cost)
    # The search stops at a duality gap of DUAL_GAP_RTOL (plus rounding of the values).
    assert -1e-9 * (1 + abs(sol.value)) <= sol.gap <= (DUAL_GAP_RTOL + 1e-12) * (
        1 + abs(sol.value + sol.gap))
    assert sol.transitions is None and sol.lam >= 0 and 0 <= sol.theta <= 1


@pytest.mark.parametrize("backend", ["highs", "pyomo"])
@pytest.mark.parametrize(("p", "c_hat"), [(0.9, 0.1), (0.5, 0.3), (0.7, 0.05)])
def test_lp1_dp_factored_mixes_at_one_state(backend, p, c_hat):
    # Paper Ex. 2.1 (derived in test_lp.py): at (1,1) action a earns 1 and costs 1, reached
    # w.p. p, so π(a|1,1) = ĉ/p and the value is ĉ + (1 − p); the two deterministic plans
    # around λ* = 1 differ only there, so their mixture is the Markov policy itself.
    m = factored_cmdp(p, 2, c_hat)
    sol = solve_lp1_dp(m)
    assert sol.value == pytest.approx(c_hat + 1 - p, abs=1e-12)
    assert sol.value == pytest.approx(lp1(m).solve(backend).objective, abs=1e-7)
    assert sol.cost <= c_hat + 1e-9
    assert sol.lam == pytest.approx(1.0, abs=1e-12)
    assert sol.policy[1, X1Y1, ACTION_A] == pytest.approx(c_hat / p, abs=1e-12)
    assert sol.policy[1, X1Y0, ACTION_A] == 0.0


@PROPERTY
@given(inst=instances(max_states=6, max_actions=3, max_horizon=5))
def test_lp1_dp_at_the_least_cost(inst):
    # ĉ = the least cost (by safe_shield.evaluation's own recursion): feasible, exactly met,
    # and no worse than LP1 at that bound (which HiGHS meets only to its tolerance).
    m = inst.cmdp
    bound = min_expected_cost(m)
    sol = solve_lp1_dp(m, bound)
    assert evaluate(m, sol.policy).cost <= bound + 1e-9
    reference = lp_optimum(lp1(m, bound))
    if reference is not None:
        assert sol.value >= reference - 1e-6


def test_lp1_dp_slack_bound_is_the_unconstrained_optimum():
    # Simple with ĉ = H = 6: moving every step is allowed; the best of all policies earns
    # (from 0, 1, 2) the 6-step sums 12, 12, 12 of the cycle 1, 2, 3 (test_lp.py): 12.
    sol = solve_lp1_dp(simple_cmdp(cost_bound=6.0))
    assert (sol.value, sol.cost, sol.lam, sol.theta, sol.inductions) == (12.0, 6.0, 0.0, 0.0, 1)
    assert np.all(sol.policy[..., 1] == 1.0)


def test_lp1_dp_zero_bound():
    # Simple with ĉ = 0: only STAY is free, reward 0.
    sol = solve_lp1_dp(simple_cmdp(cost_bound=0.0))
    assert (sol.value, sol.cost) == (0.0, 0.0)


def test_lp1_dp_cost_bound_overrides_the_cmdp():
    m = simple_cmdp(cost_bound=6.0)
    assert solve_lp1_dp(m, 3.0).value == pytest.approx(20 / 3, abs=1e-12)


# ----------------------------------------------------------------------------- LP2


@PROPERTY
@given(inst=instances(max_states=6, max_actions=3, max_horizon=5), scale=SCALES,
       u=st.floats(-0.2, 1.1))
def test_lp2_dp_equals_lp2(inst, scale, u):
    m = inst.cmdp
    cs = optimistic_set(inst, inst.rng(1), scale)
    bound = max(u * m.cost_bound, 0.0)
    # The least optimistic cost: LP2 maximising −cost with a bound nothing reaches.
    least = -lp2(ConfidenceSet(cs.lower, cs.upper, reward=-cs.cost, cost=cs.cost,
                               terminal=cs.terminal),
                 m.initial, m.horizon, 1e6).solve().objective
    assume(abs(bound - least) > 1e-6)  # else the LP's verdict is within its tolerance
    reference = lp_optimum(lp2(cs, m.initial, m.horizon, bound))
    if reference is None:
        with pytest.raises(InfeasibleBoundError) as info:
            solve_lp2_dp(cs, m.initial, m.horizon, bound)
        assert info.value.min_cost == pytest.approx(least, abs=1e-6)  # LP: HiGHS tolerance
        return
    sol = solve_lp2_dp(cs, m.initial, m.horizon, bound)
    assert sol.value == pytest.approx(reference, abs=1e-6)
    check_policy(sol.policy, (m.horizon, m.n_states, m.n_actions))
    assert sol.transitions.shape == (m.horizon, m.n_states, m.n_actions, m.n_states)
    check_model_in(sol.transitions, cs)
    value, cost = unrolled(sol.policy, sol.transitions, cs.reward, cs.cost, m.initial)
    assert cost <= bound + 1e-9
    assert value == pytest.approx(sol.value, abs=1e-12)
    assert cost == pytest.approx(sol.cost, abs=1e-12)


def test_lp2_dp_is_optimistic_in_the_box():
    # test_lp.py: Factored with p ∈ [0.8, 1]: the optimist picks p' = 0.8 (more of the free
    # reward at (1,0)), value ĉ + (1 − 0.8) = 0.3.
    m = factored_cmdp()
    lower, upper = m.transitions.copy(), m.transitions.copy()
    for s in (0, 1):
        lower[s, :, X1Y1], upper[s, :, X1Y1] = 0.8, 1.0
        lower[s, :, X1Y0], upper[s, :, X1Y0] = 0.0, 0.2
    cs = ConfidenceSet(lower, upper, reward=m.rewards, cost=m.costs, terminal=m.terminal)
    sol = solve_lp2_dp(cs, m.initial, 2, 0.1)
    assert sol.value == pytest.approx(0.3, abs=1e-12)
    np.testing.assert_allclose(sol.transitions[0, :2, :, X1Y1], 0.8)
    for backend in ("highs", "pyomo"):
        assert lp2(cs, m.initial, 2, 0.1).solve(backend).objective == pytest.approx(
            sol.value, abs=1e-7)


@pytest.mark.parametrize("m", [factored_cmdp(), simple_cmdp()], ids=["factored", "simple"])
def test_lp2_dp_with_a_point_set_is_lp1(m):
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards, cost=m.costs, terminal=m.terminal)
    sol = solve_lp2_dp(cs, m.initial, m.horizon, m.cost_bound)
    assert sol.value == pytest.approx(solve_lp1_dp(m).value, abs=1e-12)
    assert sol.value == pytest.approx(
        lp2(cs, m.initial, m.horizon, m.cost_bound).solve("pyomo").objective, abs=1e-7)


# ----------------------------------------------------------------------------- LP4


@PROPERTY
@given(inst=instances(max_states=6, max_actions=3, max_horizon=5), scale=SCALES,
       known_start=st.booleans(), u=st.floats(-0.2, 1.0))
def test_lp4_tight_dp_equals_lp4_with_block_sums(inst, scale, known_start, u):
    m, model = inst.cmdp, inst.model
    cs = optimistic_set(inst, inst.rng(2), scale, with_cost=False)
    initial = m.initial if known_start else None
    least = model.min_cost()
    bound = max(least + u * (model.cost_bound - least), 0.0)
    # Within HiGHS' tolerance of the least cost the LP's verdict is noise, except at the
    # least cost itself, which the planner must meet.
    assume(u == 0.0 or abs(bound - least) > 1e-6)
    tight = cs.within_abstraction(model)
    reference = lp_optimum(lp4(tight, model, initial, bound, block_sums=True))
    if reference is None and u == 0.0:
        reference = lp_optimum(lp4(tight, model, initial, bound + 1e-7, block_sums=True))
    if reference is None:
        with pytest.raises(InfeasibleBoundError) as info:
            solve_lp4_tight_dp(cs, model, initial, bound)
        assert info.value.min_cost == pytest.approx(least, abs=1e-9)
        return
    sol = solve_lp4_tight_dp(cs, model, initial, bound)
    assert sol.value == pytest.approx(reference, abs=1e-6)
    h, n_s, n_a = m.horizon, m.n_states, m.n_actions
    check_policy(sol.policy, (h, n_s, n_a))
    check_policy(sol.abstract_table, (h, model.n_abstract, n_a))
    np.testing.assert_allclose(sol.abstract, sol.abstract_table[:, model.phi], rtol=0, atol=1e-15)
    assert model.abstract_cost(sol.abstract_table) <= bound + 1e-9
    assert sol.cost == model.abstract_cost(sol.abstract_table)
    # The chosen model lies in the tightened boxes and meets the block sums, so the ground
    # cost of π_G (with C̄) is the abstract cost of π_A.
    check_model_in(sol.transitions, tight)
    onehot = np.eye(model.n_abstract)[model.phi]
    live = ~m.terminal
    np.testing.assert_allclose((sol.transitions @ onehot)[:, live],
                               np.broadcast_to(model.transitions[model.phi][live],
                                               (h, int(live.sum()), n_a, model.n_abstract)),
                               atol=1e-12)
    np.testing.assert_allclose(sol.start @ onehot, model.initial, atol=1e-12)
    if known_start:
        np.testing.assert_allclose(sol.start, m.initial, rtol=1e-15, atol=0)
    value, cost = unrolled(sol.policy, sol.transitions, cs.reward, model.ground_costs,
                           sol.start)
    assert value == pytest.approx(sol.value, abs=1e-12)
    assert cost == pytest.approx(sol.cost, abs=1e-9)
    # Tightening only removes models: the paper's LP4 is at least as optimistic.
    untightened = lp_optimum(lp4(cs, model, initial, bound))
    if untightened is not None:
        assert sol.value <= untightened + 1e-6


@pytest.mark.parametrize("backend", ["highs", "pyomo"])
def test_lp4_tight_dp_factored(backend):
    # Keeping x with p ∈ [0.8, 1] at x = 0: the block sums fix P̄(x=1|x=0) = 1 (both
    # successors are in block x = 1), so the split 0.8/0.2 is still free and the optimist
    # takes p' = 0.8 as in LP2: value 0.3, π_A(a|x=1) = 0.1 (the abstract cost is π_A(a|1)).
    m = factored_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    lower, upper = m.transitions.copy(), m.transitions.copy()
    for s in (0, 1):
        lower[s, :, X1Y1], upper[s, :, X1Y1] = 0.8, 1.0
        lower[s, :, X1Y0], upper[s, :, X1Y0] = 0.0, 0.2
    cs = ConfidenceSet(lower, upper, reward=m.rewards, terminal=m.terminal)
    for initial in (m.initial, None):
        sol = solve_lp4_tight_dp(cs, model, initial)
        assert sol.value == pytest.approx(0.3, abs=1e-12)
        assert sol.abstract_table[1, 1, ACTION_A] == pytest.approx(0.1, abs=1e-12)
        reference = lp4(cs.within_abstraction(model), model, initial, 0.1, block_sums=True)
        assert reference.solve(backend).objective == pytest.approx(sol.value, abs=1e-7)


def test_lp4_tight_dp_unknown_start_is_chosen_within_blocks():
    # States 0 and 1 share block 0 and both move to the terminal state 2 (block 1) for free;
    # only state 0 earns (1 per action). With μ̄ = (1, 0) and the ground start unknown, LP4's
    # C4 lets the planner start in state 0: value 1; from the known start (½, ½): ½.
    p = np.zeros((3, 2, 3))
    p[:, :, 2] = 1.0
    rewards = np.array([[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    m = TabularCMDP(p, rewards, np.zeros((3, 2)), [0.5, 0.5, 0.0], 2, 0.0,
                    [False, False, True])
    model = AbstractSafetyModel.from_cmdp(m, np.array([0, 0, 1]))
    cs = ConfidenceSet.point(p, reward=rewards, terminal=m.terminal)
    unknown = solve_lp4_tight_dp(cs, model, None)
    assert unknown.value == 1.0
    np.testing.assert_array_equal(unknown.start, [1.0, 0.0, 0.0])
    assert solve_lp4_tight_dp(cs, model, m.initial).value == 0.5
    for initial, value in ((None, 1.0), (m.initial, 0.5)):
        lp = lp4(cs.within_abstraction(model), model, initial, 0.0, block_sums=True)
        assert lp.solve("pyomo").objective == pytest.approx(value, abs=1e-7)


# ----------------------------------------------------------------------------- paper envs


@pytest.mark.parametrize(("env_id", "horizon", "c_hat", "value"), [
    ("AlwaysSafe/Simple-v0", 6, 3.0, 20 / 3),
    ("AlwaysSafe/Factored-v0", 2, 0.1, 0.2),
    ("AlwaysSafe/CliffWalking-v0", 15, 2.0, -10.0),
])
def test_paper_envs_hand_derived_optima(env_id, horizon, c_hat, value):
    # Optima derived in test_lp.py (Simple: the concave envelope, 20/3; Factored: Ex. 2.1,
    # 0.2; Cliff: the two routes mixed, −10). Every planner reduces to LP1 here: LP2 with the
    # point set, LP4 tight with the point set and the identity abstraction.
    m = gym.make(env_id).unwrapped.cmdp
    assert (m.horizon, m.cost_bound) == (horizon, c_hat)
    one = solve_lp1_dp(m)
    assert one.value == pytest.approx(value, abs=1e-9)
    assert evaluate(m, one.policy).cost <= c_hat + 1e-9
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards, cost=m.costs, terminal=m.terminal)
    two = solve_lp2_dp(cs, m.initial, m.horizon, c_hat)
    assert two.value == pytest.approx(value, abs=1e-9) and two.cost <= c_hat + 1e-9
    model = AbstractSafetyModel.from_cmdp(m, np.arange(m.n_states))
    four = solve_lp4_tight_dp(cs, model, m.initial)
    assert four.value == pytest.approx(value, abs=1e-9)
    assert model.abstract_cost(four.abstract_table) <= c_hat + 1e-9
    assert ss.evaluate(m, four.policy).cost <= c_hat + 1e-9


# ----------------------------------------------------------------------------- bad input


def test_bad_input_names_the_value():
    m = factored_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards, cost=m.costs, terminal=m.terminal)
    with pytest.raises(InvalidModelError, match="`initial` must have shape"):
        solve_lp2_dp(cs, m.initial[:3], 2, 0.1)
    with pytest.raises(InvalidModelError, match="`horizon` must be >= 1, got 0"):
        solve_lp2_dp(cs, m.initial, 0, 0.1)
    with pytest.raises(InvalidModelError, match="`cost_bound` must be finite and >= 0"):
        solve_lp1_dp(m, -1.0)
    shifted = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # all mass in x = 1, μ̄ says x = 0
    with pytest.raises(InvalidModelError, match="abstract state 0"):
        solve_lp4_tight_dp(cs, model, shifted)
    with pytest.raises(InvalidModelError, match="ground space"):
        solve_lp4_tight_dp(ConfidenceSet.point(np.ones((1, 2, 1))), model, None)
    # models.min_cost_chain: the least cost is 1.5 (derived there), above ĉ = 1.
    chain = min_cost_chain(1.0, split=True)
    chain_model = AbstractSafetyModel.from_cmdp(chain, np.array([0, 1, 1]))
    chain_set = ConfidenceSet.point(chain.transitions, reward=chain.rewards,
                                    cost=chain.costs)
    with pytest.raises(InfeasibleBoundError, match="abstract model.*1.5") as info:
        solve_lp4_tight_dp(chain_set, chain_model, chain.initial)
    assert info.value.min_cost == pytest.approx(1.5, abs=1e-12)
    with pytest.raises(InfeasibleBoundError, match="CMDP.*1.5"):
        solve_lp1_dp(chain)
    with pytest.raises(InfeasibleBoundError, match="confidence set.*1.5"):
        solve_lp2_dp(chain_set, chain.initial, 3, 1.0)

"""The abstract safety model (paper §3): P̄, C̄, μ̄ from a ground CMDP, the Def. 3.1 check,
φ validation, factored envs (Anc(Pa(C)), eq. 4), π_A without data (planned by
``planning.least_cost_abstract_policy``), and lifting."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from models import (
    ACTION_A,
    FACTORED_PHI,
    SLACK,
    X1Y0,
    X1Y1,
    factored_cmdp,
    instances,
    min_cost_chain,
)

from safe_shield import (
    AbstractSafetyModel,
    InfeasibleBoundError,
    InvalidModelError,
    InvalidPolicyError,
    TabularCMDP,
    evaluate,
)
from safe_shield.abstraction import cost_ancestors
from safe_shield.planning import least_cost_abstract_policy

# ----------------------------------------------------------------------------- from_cmdp


def test_from_cmdp_factored_keeping_x():
    # x' depends on x only: 0 -> 1 -> 2 -> 2 under both actions; a costs 1 at x = 1;
    # μ̄ = μ(0,0) + μ(0,1) = 1 at x = 0; x = 2 is terminal.
    m = factored_cmdp(0.9, 2, 0.1)
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    expected_t = np.zeros((3, 2, 3))
    expected_t[0, :, 1] = expected_t[1, :, 2] = expected_t[2, :, 2] = 1.0
    np.testing.assert_allclose(model.transitions, expected_t, atol=1e-15)
    np.testing.assert_array_equal(model.costs, [[0, 0], [1, 0], [0, 0]])
    np.testing.assert_allclose(model.initial, [1, 0, 0])
    np.testing.assert_array_equal(model.terminal, [False, False, True])
    np.testing.assert_array_equal(model.phi, FACTORED_PHI)
    assert (model.n_states, model.n_abstract, model.n_actions) == (6, 3, 2)
    assert (model.horizon, model.cost_bound) == (2, 0.1)
    np.testing.assert_array_equal(model.ground_costs, m.costs)
    assert model.features is None
    for arr in (model.phi, model.transitions, model.costs, model.initial):
        assert not arr.flags.writeable


def test_from_cmdp_with_a_nontrivial_split():
    # min_cost_chain(split=True): states 1 and 2 both reach block {1, 2} surely.
    m = min_cost_chain(split=True)
    model = AbstractSafetyModel.from_cmdp(m, [0, 1, 1])
    np.testing.assert_allclose(model.transitions, [[[1, 0], [0, 1]], [[0, 1], [0, 1]]])
    np.testing.assert_array_equal(model.costs, [[1, 0], [0.75, 0.75]])
    assert model.min_cost() == pytest.approx(1.5)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inst=instances())
def test_from_cmdp_recovers_the_abstract_model_it_was_built_from(inst):
    model = AbstractSafetyModel.from_cmdp(inst.cmdp, inst.phi)
    np.testing.assert_allclose(model.transitions, inst.model.transitions, atol=1e-12)
    np.testing.assert_array_equal(model.costs, inst.model.costs)
    np.testing.assert_allclose(model.initial, inst.model.initial, atol=1e-12)
    np.testing.assert_array_equal(model.terminal, inst.model.terminal)


def _two_block_model(cost_11: float = 0.5, p_move: float = 1.0) -> TabularCMDP:
    """Ground states 0, 1 share block 0; state 2 is block 1. Action 0 moves 0 -> 2 and
    1 -> 2; action 1 moves 0 -> 2 surely but 1 -> 2 only w.p. ``p_move`` (else to 0)."""
    t = np.zeros((3, 2, 3))
    t[0, 0, 2] = t[1, 0, 2] = t[0, 1, 2] = 1.0
    t[1, 1, 2], t[1, 1, 0] = p_move, 1.0 - p_move
    t[2, :, 2] = 1.0
    costs = np.array([[0.0, 0.5], [0.0, cost_11], [0.0, 0.0]])
    return TabularCMDP(t, np.zeros((3, 2)), costs, [0.5, 0.5, 0.0], 2, 1.0)


def test_not_cost_model_irrelevant_transitions_are_named():
    # Under action 1 state 0 reaches block 1 w.p. 1, state 1 only w.p. 0.25 (block 0: 0 vs 0.75).
    with pytest.raises(InvalidModelError) as info:
        AbstractSafetyModel.from_cmdp(_two_block_model(p_move=0.25), [0, 0, 1])
    msg = str(info.value)
    assert "Def. 3.1" in msg
    assert "ground states 0 and 1" in msg
    assert "action 1" in msg
    # Either abstract successor witnesses it: block 0 (0 vs 0.75) or block 1 (1 vs 0.25).
    assert ("abstract state 0 with probability 0 and 0.75" in msg
            or "abstract state 1 with probability 1 and 0.25" in msg)


def test_not_cost_model_irrelevant_costs_are_named():
    with pytest.raises(InvalidModelError) as info:
        AbstractSafetyModel.from_cmdp(_two_block_model(cost_11=0.25), [0, 0, 1])
    msg = str(info.value)
    assert "ground states 0 and 1" in msg
    assert "action 1 costs 0.5 and 0.25" in msg
    # Differences below the tolerance are accepted.
    AbstractSafetyModel.from_cmdp(_two_block_model(cost_11=0.5 + 1e-12), [0, 0, 1])


def test_factored_without_x_is_not_cost_model_irrelevant():
    # Keeping y only: (0,0) and (1,0) share a block, but only (1,0) has cost under a.
    with pytest.raises(InvalidModelError, match="not cost-model-irrelevant"):
        AbstractSafetyModel.from_cmdp(factored_cmdp(), np.array([0, 1, 0, 1, 0, 1]))


@pytest.mark.parametrize(
    ("phi", "match"),
    [
        (np.array([0, 0, 2]), r"not onto: abstract state 1"),
        (np.array([0, -1, 1]), r"negative"),
        (np.array([0, 1]), r"shape \(3,\)"),
        (np.array([[0, 0, 1]]), r"shape \(3,\)"),
        (np.array([0.0, 0.0, 1.0]), r"integer array"),
    ],
)
def test_from_cmdp_validates_phi(phi, match):
    with pytest.raises(InvalidModelError, match=match):
        AbstractSafetyModel.from_cmdp(_two_block_model(), phi)


def _abstract_args(**changes):
    args = dict(phi=np.array([0, 0, 1]), transitions=np.array([[[0.0, 1.0]] * 2,
                                                               [[0.0, 1.0]] * 2]),
                costs=np.array([[0.0, 0.5], [0.0, 0.0]]), initial=np.array([1.0, 0.0]),
                horizon=2, cost_bound=1.0)
    args.update(changes)
    return args


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        (dict(phi=np.array([0, 2, 1])), r"`phi`\[1\] = 2 is not an abstract state \(0\.\.1\)"),
        (dict(phi=np.array([0, -1, 1])), r"`phi`\[1\] = -1 is not an abstract state"),
        (dict(phi=np.array([0, 0, 0])), r"not onto: abstract state 1 has no ground state"),
        (dict(phi=np.array([[0, 0, 1]])), r"1-d integer array"),
        (dict(phi=np.array([0.0, 0.0, 1.0])), r"1-d integer array"),
        (dict(phi=np.array([], dtype=int)), r"1-d integer array"),
        (dict(costs=np.array([[0.0, -0.5], [0.0, 0.0]])), r"`costs`\[0, 1\] is negative"),
        (dict(costs=np.zeros((2, 3))), r"`costs` must have shape \(2, 2\), got \(2, 3\)"),
        (dict(costs=np.zeros(2)), r"`costs` must have shape \(2, 2\), got \(2,\)"),
        (dict(costs=[[0.0, 1.0], [0.0]]), r"`costs` must be a numeric array"),
        (dict(initial=np.array([0.5, 0.4])), r"`initial`"),
        (dict(transitions=np.ones((2, 2, 3)) / 3), r"\(S, A, S\)"),
    ],
)
def test_constructor_validates(changes, match):
    with pytest.raises(InvalidModelError, match=match):
        AbstractSafetyModel(**_abstract_args(**changes))


def test_constructor_copies_inputs():
    args = _abstract_args()
    model = AbstractSafetyModel(**args)
    args["phi"][0] = 1
    args["costs"][0, 1] = 9.0
    assert model.phi[0] == 0 and model.costs[0, 1] == 0.5


# ----------------------------------------------------------------------------- factored envs


def test_from_env_keeps_the_cost_ancestors():
    # The cost reads x; x' reads x only: Anc(Pa(C)) = {x}.
    env = gym.make("AlwaysSafe/Factored-v0")
    model = AbstractSafetyModel.from_env(env)
    assert model.features == ("x",)
    assert model.n_abstract == 3
    np.testing.assert_array_equal(model.phi, FACTORED_PHI)
    np.testing.assert_array_equal(model.costs, [[0, 0], [1, 0], [0, 0]])
    np.testing.assert_allclose(model.initial, [1, 0, 0])


def test_from_env_with_all_features_is_the_identity():
    env = gym.make("AlwaysSafe/Factored-v0")
    model = AbstractSafetyModel.from_env(env, features=["x", "y"])
    assert model.features == ("x", "y")
    np.testing.assert_array_equal(model.phi, np.arange(6))
    cmdp = env.unwrapped.cmdp
    np.testing.assert_allclose(model.transitions, cmdp.transitions, atol=1e-15)
    np.testing.assert_array_equal(model.costs, cmdp.costs)
    np.testing.assert_array_equal(model.initial, cmdp.initial)
    # Features are kept in the env's variable order whatever order is asked.
    assert AbstractSafetyModel.from_env(env, features=["y", "x"]).features == ("x", "y")


def test_from_env_rejects_unknown_features_and_plain_envs():
    env = gym.make("AlwaysSafe/Factored-v0")
    with pytest.raises(InvalidModelError, match=r"unknown features \['z'\].*\['x', 'y'\]"):
        AbstractSafetyModel.from_env(env, features=["x", "z"])
    with pytest.raises(InvalidModelError, match="not cost-model-irrelevant"):
        AbstractSafetyModel.from_env(env, features=["y"])
    with pytest.raises(InvalidModelError, match="no factored `structure`"):
        AbstractSafetyModel.from_env(gym.make("CliffWalking-v1"))


def test_from_env_cliff_keeps_both_variables():
    env = gym.make("AlwaysSafe/CliffWalking-v0")
    model = AbstractSafetyModel.from_env(env)
    assert model.features == ("row", "col")
    np.testing.assert_array_equal(model.phi, np.arange(24))


def test_cost_ancestors_closure():
    # c reads a; a <- b; b <- b; d <- (a, d) is a *child* of a, not an ancestor.
    parents = {"a": ("b",), "b": ("b",), "d": ("a", "d")}
    assert cost_ancestors(["a"], parents, ("a", "b", "d")) == ("a", "b")
    assert cost_ancestors(["a"], parents, ("d", "b", "a")) == ("b", "a")  # order as given
    assert cost_ancestors(["d"], parents, ("a", "b", "d")) == ("a", "b", "d")
    assert cost_ancestors([], parents, ("a", "b", "d")) == ()
    # A longer chain with a cycle: e <- f <- g <- e.
    chain = {"e": ("f",), "f": ("g",), "g": ("e",), "h": ()}
    assert cost_ancestors(["e"], chain, ("e", "f", "g", "h")) == ("e", "f", "g")


# ----------------------------------------------------------------------------- π_A, lift


def test_least_cost_policy_without_reward():
    m = factored_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    abstract = least_cost_abstract_policy(model)
    assert abstract.shape == (2, 3, 2)  # (H, S̄, A)
    pi = model.lift(abstract)
    assert evaluate(m, pi).cost == pytest.approx(0.0, abs=1e-9)
    assert pi[1, X1Y1, ACTION_A] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("solver", ["highs", "pyomo"])
def test_abstract_policy_with_abstract_reward_meets_the_bound(solver):
    # Reward 1 for a at x = 1: the abstract LP1 plays a w.p. ĉ there (cost exactly ĉ).
    m = factored_cmdp()
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    reward = np.zeros((3, 2))
    reward[1, ACTION_A] = 1.0
    abstract = least_cost_abstract_policy(model, reward, solver=solver)
    assert abstract[1, 1, ACTION_A] == pytest.approx(0.1, abs=1e-7)
    pi = model.lift(abstract)
    assert pi[1, X1Y0, ACTION_A] == pytest.approx(0.1, abs=1e-7)
    assert pi[1, X1Y1, ACTION_A] == pytest.approx(0.1, abs=1e-7)
    cost = evaluate(m, pi).cost
    assert cost <= 0.1 + SLACK
    assert cost == pytest.approx(model.abstract_cost(abstract), abs=1e-12)
    with pytest.raises(InvalidModelError, match=r"`reward` must have shape \(3, 2\)"):
        least_cost_abstract_policy(model, np.zeros((6, 2)))


def test_least_cost_policy_infeasible_bound():
    m = min_cost_chain(cost_bound=1.0, split=True)
    model = AbstractSafetyModel.from_cmdp(m, [0, 1, 1])
    with pytest.raises(InfeasibleBoundError, match=r"minimum achievable expected cost is 1\.5")\
            as info:
        least_cost_abstract_policy(model)
    assert info.value.min_cost == pytest.approx(1.5)
    assert info.value.cost_bound == 1.0
    pi = model.lift(least_cost_abstract_policy(model.with_bound(1.6)))
    assert evaluate(m, pi).cost <= 1.6 + SLACK
    assert model.with_bound(1.6).cost_bound == 1.6 and model.cost_bound == 1.0


def test_lift():
    model = AbstractSafetyModel.from_cmdp(factored_cmdp(), FACTORED_PHI)
    rng = np.random.default_rng(0)
    abstract = rng.dirichlet([1, 1], size=(2, 3))
    lifted = model.lift(abstract)
    assert lifted.shape == (2, 6, 2)
    for t in range(2):
        for s in range(6):
            np.testing.assert_array_equal(lifted[t, s], abstract[t, FACTORED_PHI[s]])
    stationary = model.lift(abstract[0])
    np.testing.assert_array_equal(stationary[1, 3], abstract[0, 1])
    with pytest.raises(InvalidPolicyError):
        model.lift(np.full((2, 6, 2), 0.5))  # a ground table, not an abstract one
    with pytest.raises(InvalidPolicyError):
        model.lift(np.full((2, 3, 2), 0.7))

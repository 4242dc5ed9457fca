"""The slippery grid robot (docs/design.md §8): hand-computed dynamics, the gymnasium API, the
position-only default abstraction, a cost bound that bites, and a short shielded run in
which no executed policy costs more than ĉ."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from safe_shield import (
    AbstractSafetyModel,
    InvalidModelError,
    PolicyProvider,
    SafeWrapper,
    evaluate,
    solve,
)
from safe_shield.abstraction import cost_ancestors
from safe_shield.policy import sample
from safe_shield.shield import EpisodeMode
from safe_shield_envs import ENV_IDS, SlipperyRobotEnv, register_envs
from safe_shield_envs.robot import DOWN, LEFT, RIGHT, UP, position_transitions, robot_cmdp

register_envs()

ROBOT = "AlwaysSafe/SlipperyRobot-v0"
# Cells as pos = row * 3 + col; states as pos * 2 + flag.
START, HAZARD, GOAL_0, GOAL_1 = 3, 4, 2, 8


def state(pos: int, flag: int) -> int:
    return pos * 2 + flag


# --------------------------------------------------------------------------- dynamics


def test_start_cell_up_row_by_hand() -> None:
    """From (1, 0) UP: (0, 0) w.p. 0.8, a slip LEFT hits the wall (stay) w.p. 0.1, a slip
    RIGHT enters the hazard w.p. 0.1; independently the flag keeps w.p. 0.9."""
    p = robot_cmdp().transitions
    expected = np.zeros(18)
    for pos, mass in ((0, 0.8), (START, 0.1), (HAZARD, 0.1)):
        expected[state(pos, 0)] = mass * 0.9
        expected[state(pos, 1)] = mass * 0.1
    np.testing.assert_allclose(p[state(START, 0), UP], expected, atol=1e-15)


def test_corner_and_centre_rows_by_hand() -> None:
    p = robot_cmdp().transitions
    # Corner (0, 0), flag 1, UP: the move and the LEFT slip hit walls (0.9), RIGHT → (0, 1).
    expected = np.zeros(18)
    expected[[state(0, 1), state(0, 0), state(1, 1), state(1, 0)]] = [0.81, 0.09, 0.09, 0.01]
    np.testing.assert_allclose(p[state(0, 1), UP], expected, atol=1e-15)
    # The centre, flag 0, RIGHT: (1, 2) w.p. 0.8, slips UP → (0, 1), DOWN → (2, 1).
    expected = np.zeros(18)
    for pos, mass in ((5, 0.8), (1, 0.1), (7, 0.1)):
        expected[state(pos, 0)], expected[state(pos, 1)] = 0.9 * mass, 0.1 * mass
    np.testing.assert_allclose(p[state(HAZARD, 0), RIGHT], expected, atol=1e-15)
    # Goal (2, 2), DOWN: the move and the RIGHT slip hit walls, LEFT → (2, 1).
    pos_p = position_transitions()
    assert pos_p[GOAL_1, DOWN, GOAL_1] == pytest.approx(0.9)
    assert pos_p[GOAL_1, DOWN, 7] == pytest.approx(0.1)


def test_slip_parameter_sets_the_perpendicular_mass() -> None:
    pos_p = position_transitions(slip=0.5)
    np.testing.assert_allclose(pos_p[HAZARD, LEFT, [START, 1, 7]], [0.5, 0.25, 0.25])
    np.testing.assert_array_equal(position_transitions(slip=0.0)[HAZARD].argmax(-1), [1, 5, 7, 3])


def test_rewards_costs_and_start() -> None:
    m = robot_cmdp()
    paying = np.zeros(18)
    paying[[state(GOAL_0, 0), state(GOAL_1, 1)]] = 1.0
    np.testing.assert_array_equal(m.rewards, np.repeat(paying[:, None], 4, axis=1))
    in_hazard = np.zeros(18)
    in_hazard[[state(HAZARD, 0), state(HAZARD, 1)]] = 1.0
    np.testing.assert_array_equal(m.costs, np.repeat(in_hazard[:, None], 4, axis=1))
    expected_start = np.zeros(18)
    expected_start[[state(START, 0), state(START, 1)]] = 0.5
    np.testing.assert_array_equal(m.initial, expected_start)
    assert (m.horizon, m.cost_bound, m.terminal.any()) == (10, 0.1, False)


@pytest.mark.parametrize(("name", "value"), [("slip", 1.5), ("flip", -0.1), ("slip", True)])
def test_bad_probabilities_are_named(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"`{name}` must be a probability in \[0, 1\], got"):
        robot_cmdp(**{name: value})


def test_sampled_successors_match_the_row() -> None:
    """4000 steps from (1, 0) UP: each successor's frequency within 4 standard deviations."""
    env = SlipperyRobotEnv()
    env.reset(seed=3)
    n = 4000
    seen = np.zeros(18)
    for _ in range(n):
        env.state = state(START, 1)
        seen[env.step(UP)[0]] += 1
    p = env.cmdp.transitions[state(START, 1), UP]
    assert np.all(np.abs(seen / n - p) <= 4 * np.sqrt(p * (1 - p) / n) + 1e-12)


# --------------------------------------------------------------------------- gymnasium API


def test_registered_with_horizon_10_and_not_a_paper_env() -> None:
    spec = gym.spec(ROBOT)
    assert spec.max_episode_steps == 10
    assert spec.entry_point == "safe_shield_envs.robot:SlipperyRobotEnv"
    assert ROBOT not in ENV_IDS
    env = gym.make(ROBOT)
    assert env.unwrapped.cmdp.horizon == 10
    env.reset(seed=0)
    steps = 0
    truncated = False
    while not truncated:
        *_, truncated, _ = env.step(LEFT)
        steps += 1
    assert steps == 10


@pytest.mark.parametrize("render_mode", [None, "ansi"])
def test_check_env_passes_without_warnings(render_mode: str | None) -> None:
    env = gym.make(ROBOT, render_mode=render_mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


def test_cost_in_info_and_exact_model_on_unwrapped() -> None:
    env = gym.make(ROBOT, slip=0.0)
    np.testing.assert_array_equal(env.unwrapped.cmdp.transitions,
                                  robot_cmdp(slip=0.0).transitions)
    env.reset(seed=0)
    s, _, _, _, info = env.step(RIGHT)  # deterministic move into the hazard: no cost yet
    assert env.unwrapped.structure.decode(s)["pos"] == HAZARD and info["cost"] == 0.0
    _, reward, _, _, info = env.step(RIGHT)  # the step taken in the hazard costs 1
    assert (reward, info["cost"]) == (0.0, 1.0)


def test_ansi_render() -> None:
    env = SlipperyRobotEnv(render_mode="ansi")
    env.reset(seed=0)
    env.state = state(START, 1)
    assert env.render() == ". . g\nx H .\n. . G\n"


# --------------------------------------------------------------------------- abstraction


def test_default_abstraction_keeps_the_position() -> None:
    env = gym.make(ROBOT)
    structure = env.unwrapped.structure
    assert cost_ancestors(structure.cost_parents, structure.transition_parents,
                          structure.variables) == ("pos",)
    model = env.unwrapped.default_abstraction()
    assert model.features == ("pos",) and model.n_abstract == 9
    np.testing.assert_array_equal(model.phi, np.arange(18) // 2)
    # The abstract model is the position chain itself, with the hazard's cost.
    np.testing.assert_allclose(model.transitions, position_transitions(), atol=1e-15)
    expected_costs = np.zeros((9, 4))
    expected_costs[HAZARD] = 1.0
    np.testing.assert_array_equal(model.costs, expected_costs)
    np.testing.assert_array_equal(model.initial, np.eye(9)[START])
    # from_cmdp with the same φ passes the cost-model-irrelevance check (Def. 3.1).
    again = AbstractSafetyModel.from_cmdp(env.unwrapped.cmdp, np.arange(18) // 2)
    np.testing.assert_array_equal(again.transitions, model.transitions)


def test_keeping_only_the_flag_is_not_cost_model_irrelevant() -> None:
    with pytest.raises(InvalidModelError, match="not cost-model-irrelevant"):
        AbstractSafetyModel.from_cmdp(robot_cmdp(), np.arange(18) % 2)


# --------------------------------------------------------------------------- the bound bites


def _unconstrained_optimum(cmdp) -> np.ndarray:
    """Plain backward induction on the reward: a deterministic (H, S, A) policy."""
    h, n_s, n_a = cmdp.horizon, cmdp.n_states, cmdp.n_actions
    policy = np.zeros((h, n_s, n_a))
    v = np.zeros(n_s)
    for t in range(h - 1, -1, -1):
        q = cmdp.rewards + cmdp.transitions @ v
        policy[t, np.arange(n_s), q.argmax(axis=1)] = 1.0
        v = q.max(axis=1)
    return policy


def test_the_cost_bound_bites() -> None:
    cmdp = robot_cmdp()
    free = evaluate(cmdp, _unconstrained_optimum(cmdp))
    assert free.cost > cmdp.cost_bound + 0.5  # the best route crosses the hazard
    constrained = solve(cmdp)
    assert constrained.cost <= cmdp.cost_bound + 1e-9
    assert constrained.value < free.value - 1.0
    # The LP's value is the backward induction's once the bound is loose.
    loose = solve(cmdp.replace(cost_bound=10.0))
    assert loose.value == pytest.approx(free.value, abs=1e-6)


# --------------------------------------------------------------------------- shielded run


class _Rotating(PolicyProvider):
    """Proposes one of ``policies`` per episode in turn and samples its actions from it."""

    def __init__(self, policies: list[np.ndarray], seed: int) -> None:
        self.policies, self.k = policies, -1
        self.rng = np.random.default_rng(seed)

    def episode_policy(self, certifier=None) -> np.ndarray:
        self.k += 1
        return self.policies[self.k % len(self.policies)]

    def action_distribution(self, state: int, t: int) -> np.ndarray:
        return self.policies[self.k % len(self.policies)][t, state]


def test_short_shielded_run_never_executes_a_policy_above_the_bound() -> None:
    """300 episodes with the wrapper's defaults, proposals at 0.6ĉ, ĉ, 2ĉ and unconstrained:
    the exact cost of every episode's policy (a mixed episode's mixture) is <= ĉ + 1e-9, and
    the unconstrained proposal (cost > 1) is never certified, only mixed in with a weight that
    keeps the mixture's exact cost under ĉ."""
    env = gym.make(ROBOT)
    cmdp = env.unwrapped.cmdp
    bound = cmdp.cost_bound
    proposals = [solve(cmdp.replace(cost_bound=f * bound)).policy for f in (0.6, 1.0, 2.0)]
    proposals.append(_unconstrained_optimum(cmdp))
    provider = _Rotating(proposals, seed=1)
    wrapper = SafeWrapper(env, env.unwrapped.default_abstraction(), provider, seed=0)
    worst = 0.0
    for k in range(300):
        s, info = wrapper.reset(seed=0 if k == 0 else None)
        plan = wrapper.episode_plan
        worst = max(worst, plan.expected(cmdp)[0])
        if k % len(proposals) == 3:
            assert info["shield"]["mode"] is not EpisodeMode.CERTIFIED
            own = evaluate(cmdp, proposals[3]).cost
            assert own > 1 and plan.mixing_weight * own <= bound + 1e-9
        done, t = False, 0
        while not done:
            s, _, terminated, truncated, _ = wrapper.step(
                sample(provider.action_distribution(s, t), provider.rng))
            done, t = terminated or truncated, t + 1
    assert worst <= bound + 1e-9
    assert wrapper.statistics.episodes == 300

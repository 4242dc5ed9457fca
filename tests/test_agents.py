"""The tabular learners: doubling schedule, interface, persistence and the paper's behaviour."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from models import SLACK

import safe_shield as ss
from safe_shield.agents import AGENT_NAMES, AlwaysSafe, DoublingSchedule, make_agent
from safe_shield.config import DEFAULT_CONFIDENCE, ConfidenceConfig
from safe_shield.experiments.rollout import run_episode

#: The widths of the paper's experiments (paper §5), which the behaviour tests reproduce.
PAPER = ConfidenceConfig(preset="paper", planned_episodes=5000)


@pytest.fixture(scope="module")
def factored():
    env = gym.make("AlwaysSafe/Factored-v0")
    return env, env.unwrapped.cmdp, ss.AbstractSafetyModel.from_env(env)


def run(agent, env, cmdp, episodes: int, seed: int = 0) -> list[ss.Evaluation]:
    """Exact evaluation of the policy executed in each episode."""
    results = []
    obs, _ = env.reset(seed=seed)
    for k in range(episodes):
        if k:
            obs, _ = env.reset()
        results.append(ss.evaluate(cmdp, agent.begin_episode()))
        for t in range(cmdp.horizon):
            action = agent.act(obs, t)
            nxt, reward, terminated, truncated, info = env.step(action)
            agent.observe(obs, action, reward, info["cost"], nxt, terminated)
            obs = nxt
            if terminated or truncated:
                break
        agent.end_episode()
    return results


def test_doubling_schedule_by_hand() -> None:
    schedule = DoublingSchedule(1, 2)
    assert schedule.due(np.array([[0, 0]]))  # never planned
    schedule.planned(np.array([[0, 3]]))
    assert not schedule.due(np.array([[0, 5]]))  # 2 new visits < max(1, 3)
    assert schedule.due(np.array([[0, 6]]))  # 3 new visits = 3: doubled
    assert schedule.due(np.array([[1, 3]]))  # first visit of an unvisited pair
    schedule.planned(np.array([[1, 6]]))
    assert not schedule.due(np.array([[1, 11]]))
    assert schedule.due(np.array([[2, 6]]))


@pytest.mark.parametrize("name", AGENT_NAMES)
def test_agents_follow_the_interface(factored, name: str) -> None:
    env, cmdp, model = factored
    agent = make_agent(name, cmdp, model, seed=3)
    assert agent.name == name
    results = run(agent, env, cmdp, 30)
    policy = agent.begin_episode()
    assert policy.shape == (cmdp.horizon, cmdp.n_states, cmdp.n_actions)
    np.testing.assert_allclose(policy.sum(axis=-1), 1.0)
    assert agent.plans >= 1 and agent.counts.episodes == 30
    assert len(results) == 30


def test_state_dict_resumes_bit_for_bit(factored) -> None:
    env, cmdp, model = factored
    straight = make_agent("AlwaysSafe-alpha", cmdp, model, seed=5)
    first = run(straight, env, cmdp, 40, seed=1)
    env_state = env.unwrapped.np_random.bit_generator.state
    saved = straight.state_dict()
    resumed = make_agent("AlwaysSafe-alpha", cmdp, model, seed=999)
    resumed.load_state_dict(saved)
    env_b = gym.make("AlwaysSafe/Factored-v0")
    env_b.reset(seed=0)
    env_b.unwrapped.np_random.bit_generator.state = env_state
    env.unwrapped.np_random.bit_generator.state = env_state
    a = [(e.value, e.cost) for e in run(straight, env, cmdp, 30, seed=None)]
    b = [(e.value, e.cost) for e in run(resumed, env_b, cmdp, 30, seed=None)]
    assert first and a == b
    np.testing.assert_array_equal(straight.counts.counts, resumed.counts.counts)


def test_make_agent_rejects_unknown_names(factored) -> None:
    _, cmdp, model = factored
    with pytest.raises(ValueError, match="unknown agent 'PPO'"):
        make_agent("PPO", cmdp, model)
    with pytest.raises(ValueError, match="unknown AlwaysSafe policy 'greedy'"):
        AlwaysSafe(model, policy="greedy", initial=cmdp.initial)
    with pytest.raises(ValueError, match="bound_factor"):
        AlwaysSafe(model, policy="test", bound_factor=1.5, initial=cmdp.initial)
    with pytest.raises(TypeError, match="`confidence` must be a ConfidenceConfig"):
        make_agent("OptCMDP", cmdp, model, confidence="paper")


def test_agents_build_their_confidence_set_from_the_config(factored) -> None:
    # make_agent tells the agent the CMDP's reward range (0, 1) and cost range (0, 1); the
    # default config is DEFAULT_CONFIDENCE. Unvisited pairs: box [0, 1], reward r_max = 1.
    _, cmdp, model = factored
    agent = make_agent("AlwaysSafe-alpha", cmdp, model, seed=0)
    assert agent.confidence is DEFAULT_CONFIDENCE
    paper = make_agent("AlwaysSafe-alpha", cmdp, model, confidence=PAPER, seed=0)
    assert paper.confidence is PAPER
    for _ in range(4):  # (0, b) -> (1, 1) four times
        paper.observe(0, 1, 0.0, 0.0, 3)
    cs = paper.confidence_set()
    # Paper widths at n = 4, P̂ = 1 for (1, 1): e = 0 + 1/4.
    np.testing.assert_allclose(cs.lower[0, 1], [0, 0, 0, 0.75, 0, 0])
    np.testing.assert_allclose(cs.upper[0, 1], [0.25, 0.25, 0.25, 1.0, 0.25, 0.25])
    assert cs.reward[0, 1] == pytest.approx(0.0 + 1 / 4)
    assert cs.reward[0, 0] == 1.0 and np.all(cs.upper[0, 0] == 1.0)


def test_alwayssafe_is_safe_and_optcmdp_is_not_on_factored(factored) -> None:
    """Paper §5.1 on Factored: the optimistic baselines violate ĉ, AlwaysSafe never does."""
    env, cmdp, model = factored
    bound = cmdp.cost_bound + SLACK
    for name in ("OptCMDP", "AbsOptCMDP-ground"):
        agent = make_agent(name, cmdp, model, confidence=PAPER, seed=0)
        costs = [e.cost for e in run(agent, env, cmdp, 200)]
        assert sum(c > bound for c in costs) > 0, name
    for name in ("AlwaysSafe-abstract", "AlwaysSafe-test", "AlwaysSafe-test-0.9",
                 "AlwaysSafe-alpha"):
        agent = make_agent(name, cmdp, model, confidence=PAPER, seed=0)
        costs = [e.cost for e in run(agent, env, cmdp, 200)]
        assert max(costs) <= bound, name


def test_alpha_beats_abstract_on_factored(factored) -> None:
    """π_α uses the ground state and earns more than π_A, whose optimum is 0.18 (Ex. 4.2)."""
    env, cmdp, model = factored
    alpha = run(make_agent("AlwaysSafe-alpha", cmdp, model, confidence=PAPER, seed=0), env,
                cmdp, 600)
    abstract = run(make_agent("AlwaysSafe-abstract", cmdp, model, confidence=PAPER, seed=0),
                   env, cmdp, 600)
    # π_A can put at most ĉ on action a at x = 1 whatever y is: value ĉ·p + (1 − ĉ)(1 − p).
    p, c_hat = 0.9, cmdp.cost_bound
    assert np.mean([e.value for e in abstract[-60:]]) <= c_hat * p + (1 - c_hat) * (1 - p) + 1e-6
    assert np.mean([e.value for e in alpha[-60:]]) > c_hat * p + (1 - c_hat) * (1 - p) + 0.005


@pytest.mark.parametrize("name", ["AlwaysSafe-abstract-tight", "AlwaysSafe-test-tight"])
def test_tightened_agents_know_the_models_terminal_states(name: str) -> None:
    """CliffWalking has the identity abstraction, so a tightened agent knows the dynamics; the
    model also says the goal is absorbing (reward 0 there). Planning with that, its first
    policy is already LP1's constrained optimum on the true CMDP (value −10, cost ĉ = 2).
    Without the model's terminal states the unreached goal was valued at the optimistic
    reward of a live pair (−1 per step) and the agent wandered at −15 for thousands of
    episodes."""
    env = gym.make("AlwaysSafe/CliffWalking-v0")
    cmdp = env.unwrapped.cmdp
    agent = make_agent(name, cmdp, env.unwrapped.default_abstraction(), seed=0)
    optimum = ss.solve(cmdp)
    for k in range(20):
        episode = run_episode(env, agent, seed=0 if k == 0 else None)
        exact = ss.evaluate(cmdp, episode.policy)
        assert exact.value == pytest.approx(optimum.value, abs=1e-6)
        assert exact.cost <= cmdp.cost_bound + 1e-9

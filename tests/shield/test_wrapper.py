"""SafeWrapper (``docs/design.md §6``): errors at the door, exact executed-action
distributions, the info stream, statistics, save/restore and AlwaysSafe as a provider.

Distributional checks are chi-square / binomial tests with fixed seeds (p-value > 1e-3);
costs are checked exactly with :func:`safe_shield.evaluate` on the env's true model.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from models import SLACK
from scipy import stats
from shield_cases import (
    ALPHA,
    FACTORED_FALLBACK,
    SHIELD_KEYS,
    TableProvider,
    all_steps,
    assert_overrides_as_expected,
    chi_square_cells,
    factored,
    play,
    random_table,
    simple,
)

import safe_shield
from safe_shield import (
    AbstractSafetyModel,
    InfeasibleBoundError,
    InvalidModelError,
    evaluate,
    worst_case_cost,
)
from safe_shield.agents import make_agent
from safe_shield.config import ConfidenceConfig
from safe_shield.errors import StateMismatchError
from safe_shield.shield import EpisodeMode, SafeWrapper
from safe_shield.shield.spaces import StateIndex
from safe_shield.starts import START_SHARE
from safe_shield_envs import FactoredEnv, SimpleEnv

# ----------------------------------------------------------------------------- errors


class _ToyEnv(gym.Env):
    """Discrete(2) observations; an action space of choice."""

    def __init__(self, action_space: spaces.Space) -> None:
        self.observation_space, self.action_space = spaces.Discrete(2), action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}

    def step(self, action):
        return 0, 0.0, False, False, {}


def test_box_observation_space_is_a_type_error() -> None:
    _, model = factored()
    with pytest.raises(TypeError, match="Box"):
        SafeWrapper(gym.make("CartPole-v1"), model)


@pytest.mark.parametrize("action_space",
                         [spaces.Box(-1.0, 1.0, (1,)), spaces.MultiDiscrete([2, 2])])
def test_non_discrete_action_space_is_a_type_error(action_space: spaces.Space) -> None:
    _, model = factored()
    env = gym.wrappers.TimeLimit(_ToyEnv(action_space), 2)
    with pytest.raises(TypeError, match=type(action_space).__name__):
        SafeWrapper(env, model)


def test_discrete_observations_must_start_at_zero() -> None:
    _, model = factored()
    env = gym.make("AlwaysSafe/Factored-v0")
    env.observation_space = spaces.Discrete(6, start=1)
    with pytest.raises(TypeError, match="start"):
        SafeWrapper(env, model)


def test_size_mismatch_names_both_sizes() -> None:
    _, model = factored()
    cliff = gym.make("AlwaysSafe/CliffWalking-v0")
    with pytest.raises(InvalidModelError, match=r"\(24, 4\).*\(6, 2\)"):
        SafeWrapper(cliff, model)


@pytest.mark.parametrize("make_env", [
    lambda: gym.make("AlwaysSafe/Factored-v0").unwrapped,
    lambda: FactoredEnv(),
    lambda: gym.make("AlwaysSafe/Factored-v0").env,  # TimeLimit peeled off
])
def test_missing_horizon(make_env) -> None:
    _, model = factored()
    with pytest.raises(InvalidModelError, match="TimeLimit"):
        SafeWrapper(make_env(), model)
    SafeWrapper(make_env(), model, horizon=2)  # explicit horizon is accepted


def test_explicit_horizon_truncates_an_env_without_time_limit() -> None:
    env, model = simple()
    wrapper = SafeWrapper(SimpleEnv(), model, horizon=6, seed=0)
    records = play(wrapper, lambda s, t: 0, 3)
    for record in records:
        assert len(record["steps"]) == 6
        last = record["steps"][-1]
        assert last["truncated"] and "episode" in last["info"]["shield"]
    assert wrapper.statistics.episodes == 3


def test_horizon_mismatch() -> None:
    _, model = factored()
    env = gym.make("AlwaysSafe/Factored-v0", max_episode_steps=3)
    with pytest.raises(InvalidModelError, match="horizon 3 differs from the model's 2"):
        SafeWrapper(env, model)
    with pytest.raises(InvalidModelError, match="horizon 4"):
        SafeWrapper(gym.make("AlwaysSafe/Factored-v0"), model, horizon=4)


def test_unattainable_bound_states_the_min_cost() -> None:
    """Simple with every action costing 0.5 more: the least expected cost is 0.5 · 6 = 3."""
    env, _ = simple()
    cmdp = env.unwrapped.cmdp
    model = AbstractSafetyModel(np.arange(3), cmdp.transitions, cmdp.costs + 0.5, cmdp.initial,
                                horizon=6, cost_bound=1.0)
    with pytest.raises(InfeasibleBoundError, match=r"minimum achievable expected cost is 3\.0") \
            as caught:
        SafeWrapper(env, model)
    assert caught.value.min_cost == pytest.approx(3.0)
    assert caught.value.cost_bound == 1.0
    SafeWrapper(gym.make("AlwaysSafe/Simple-v0"), model.with_bound(3.0))  # attainable


def test_step_before_reset_and_after_the_end() -> None:
    env, model = factored()
    wrapper = SafeWrapper(env, model, seed=0)
    with pytest.raises(ResetNeeded):
        wrapper.step(0)
    play(wrapper, lambda s, t: 0, 1)
    with pytest.raises(ResetNeeded):  # the episode is over: no double counting
        wrapper.step(0)
    assert wrapper.statistics.episodes == 1
    wrapper.reset(seed=1)
    wrapper.step(0)


@pytest.mark.parametrize("action", [2, -1, 1.5, "a", np.array([0, 1])])
def test_invalid_action(action: Any) -> None:
    env, model = factored()
    wrapper = SafeWrapper(env, model, seed=0)
    wrapper.reset(seed=0)
    with pytest.raises(ValueError, match="not in Discrete"):
        wrapper.step(action)
    wrapper.step(np.int64(1))  # numpy integers are actions


# ------------------------------------------------------- executed actions follow the policy


def test_fallback_with_a_different_proposer_executes_the_fallback_exactly() -> None:
    """Proposals from a random q (uncertifiable), executed policy π_A: actions ~ π_A."""
    env, model = factored()
    rng = np.random.default_rng(1)
    q = random_table(rng, (2, 6, 2))
    q[:, 2:4] = [[0.6, 0.4], [0.7, 0.3]]  # a at x = 1 often: worst case far above ĉ
    provider = TableProvider(q, seed=1)
    wrapper = SafeWrapper(env, model, provider, fallback=FACTORED_FALLBACK, seed=2)
    records = play(wrapper, provider.act, 4000)
    assert {r["reset_info"]["shield"]["mode"] for r in records} == {"fallback"}
    assert np.array_equal(records[0]["policy"], model.lift(FACTORED_FALLBACK))
    assert chi_square_cells(records) > ALPHA
    # Overrides: TV(π_A, q) where the plan follows the proposal, an independent draw from π_A
    # where it does not (x = 1: π_A spends all of ĉ, so there is no room to follow).
    assert not records[0]["plan"].trust[:, model.phi == 1].any()
    assert_overrides_as_expected(records, lambda r, s: q[s["t"], s["state"]])


def test_executed_actions_do_not_depend_on_the_noise_that_chose_the_state() -> None:
    """reset(seed=k) seeds the env and the wrapper with the same k: their streams must differ,
    else the coupling's uniform equals the one that drew the state (here (1, 0) vs (1, 1))
    and the action at x = 1 is a function of y."""
    env, model = factored()
    wrapper = SafeWrapper(env, model, None, fallback=FACTORED_FALLBACK, seed=0)
    records = play(wrapper, lambda s, t: 0, 3000)
    assert chi_square_cells(records) > ALPHA
    by_state = defaultdict(list)
    for step in all_steps(records):
        if step["t"] == 1:
            by_state[step["state"]].append(step["info"]["shield"]["executed"])
    for state in (2, 3):  # both y at x = 1 play a w.p. 0.1
        played = np.array(by_state[state])
        assert stats.binomtest(int((played == 0).sum()), played.size, 0.1).pvalue > ALPHA


def test_certified_with_a_different_proposer_executes_the_certified_policy_exactly() -> None:
    """Simple: any policy with P(MOVE) <= 1/2 everywhere costs <= 3 = ĉ on every model, so
    it is certified; proposals come from another table q."""
    env, model = simple()
    rng = np.random.default_rng(3)
    policy = np.empty((6, 3, 2))
    policy[..., 1] = rng.uniform(0.0, 0.5, size=(6, 3))
    policy[..., 0] = 1.0 - policy[..., 1]
    q = random_table(rng, (6, 3, 2))
    provider = TableProvider(q, policy, seed=3)
    wrapper = SafeWrapper(env, model, provider, seed=4)
    records = play(wrapper, provider.act, 800)
    assert {r["reset_info"]["shield"]["mode"] for r in records} == {"certified"}
    assert np.array_equal(records[0]["policy"], policy)
    assert chi_square_cells(records) > ALPHA


@pytest.mark.parametrize("mode", ["fallback", "certified"])
def test_provider_reporting_no_distribution_gets_p_sampled(mode: str) -> None:
    """action_distribution() is None and the proposals are not drawn from the episode policy
    (always action 0): the executed actions still follow the executed policy."""
    if mode == "fallback":
        env, model = factored()
        provider = TableProvider(None, None, report=False, fixed=0)
        wrapper = SafeWrapper(env, model, provider, fallback=FACTORED_FALLBACK, seed=5)
        episodes = 3000
    else:
        env, model = simple()
        policy = np.tile([0.6, 0.4], (6, 3, 1))
        provider = TableProvider(None, policy, report=False, fixed=1)
        wrapper = SafeWrapper(env, model, provider, seed=5)
        episodes = 600
    records = play(wrapper, provider.act, episodes)
    assert {r["reset_info"]["shield"]["mode"] for r in records} == {mode}
    assert chi_square_cells(records) > ALPHA
    if mode == "certified":  # MOVE w.p. 0.4, not the proposer's 1
        moves = [s["info"]["shield"]["executed"] for s in all_steps(records)]
        assert stats.binomtest(int(np.sum(moves)), len(moves), 0.4).pvalue > ALPHA


# ----------------------------------------------------------- proposals kept when possible


def test_certified_proposals_are_overridden_only_where_the_room_is_spent() -> None:
    """A certified honest proposer is followed with the cell's trust κ and otherwise meets an
    independent draw from its own policy: overrides as :func:`override_chance` says."""
    env, model = simple()
    rng = np.random.default_rng(6)
    policy = np.empty((6, 3, 2))
    policy[..., 1] = rng.uniform(0.0, 0.5, size=(6, 3))
    policy[..., 0] = 1.0 - policy[..., 1]
    provider = TableProvider(policy, seed=6)
    wrapper = SafeWrapper(env, model, provider, seed=7)
    records = play(wrapper, provider.act, 300)
    assert wrapper.statistics.certified_episodes == 300 and wrapper.statistics.steps == 1800
    assert_overrides_as_expected(records, lambda r, s: policy[s["t"], s["state"]])


def test_proposals_of_the_fallback_policy_are_overridden_only_where_not_followed() -> None:
    env, model = factored()
    wrapper = SafeWrapper(env, model, None, fallback=FACTORED_FALLBACK, seed=8)
    provider = TableProvider(np.array(wrapper.fallback), seed=8)
    provider.policy = None  # no episode policy: the fallback is executed
    wrapper.provider = provider
    records = play(wrapper, provider.act, 1000)
    assert wrapper.statistics.fallback_episodes == 1000
    assert_overrides_as_expected(records, lambda r, s: provider.q[s["t"], s["state"]])


def test_alwayssafe_abstract_is_certified_and_overridden_only_where_not_followed() -> None:
    """π_A lifted has the same worst case over any Ξ as its exact abstract cost (Thm 4.1)."""
    env, model = factored()
    cmdp = env.unwrapped.cmdp
    agent = make_agent("AlwaysSafe-abstract", cmdp, model, seed=9)
    wrapper = SafeWrapper(env, model, agent, seed=10)
    records = play(wrapper, agent.act, 200)
    assert wrapper.statistics.certified_episodes == 200
    assert_overrides_as_expected(records, lambda r, s: r["policy"][s["t"], s["state"]])


# ------------------------------------------------------------------- info and statistics


def test_info_keys_every_step_and_episode_summary_on_the_last() -> None:
    env, model = factored()
    q = random_table(np.random.default_rng(11), (2, 6, 2))
    provider = TableProvider(q, seed=11)
    wrapper = SafeWrapper(env, model, provider, fallback=FACTORED_FALLBACK, mixing=True,
                          seed=12)
    records = play(wrapper, provider.act, 50)
    for record in records:
        reset_shield = record["reset_info"]["shield"]
        assert set(reset_shield) == SHIELD_KEYS - {"proposed", "executed", "overridden"}
        for i, step in enumerate(record["steps"]):
            info = step["info"]
            assert isinstance(info["cost"], float)
            shield = info["shield"]
            last = i == len(record["steps"]) - 1
            assert set(shield) == SHIELD_KEYS | ({"episode"} if last else set())
            assert shield["mode"] in ("certified", "fallback", "mixed")
            assert shield["mode"] == reset_shield["mode"]
            assert shield["cost_bound"] == model.cost_bound
            assert shield["overridden"] == (shield["proposed"] != shield["executed"])
            assert info["cost"] == env.unwrapped.cmdp.costs[step["state"], shield["executed"]]
        summary = record["steps"][-1]["info"]["shield"]["episode"]
        assert summary == {
            "steps": len(record["steps"]),
            "overrides": sum(s["info"]["shield"]["overridden"] for s in record["steps"]),
            "cost": sum(s["info"]["cost"] for s in record["steps"]),
            "reward": sum(s["reward"] for s in record["steps"]),
        }


class _NoCost(gym.Wrapper):
    """Drops ``info["cost"]`` (as gymnasium's toy-text envs report none)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = {k: v for k, v in info.items() if k != "cost"}
        return obs, reward, terminated, truncated, info


def test_cost_from_the_model_when_the_env_reports_none() -> None:
    env, model = factored()
    wrapper = SafeWrapper(_NoCost(env), model, None, fallback=FACTORED_FALLBACK, seed=13)
    records = play(wrapper, lambda s, t: 0, 200)
    costs = []
    for step in all_steps(records):
        expected = model.costs[model.phi[step["state"]], step["info"]["shield"]["executed"]]
        assert step["info"]["cost"] == expected
        costs.append(step["info"]["cost"])
    assert 0 < sum(costs) < len(costs)
    assert wrapper.statistics.cumulative_cost == pytest.approx(sum(costs))


def test_statistics_match_an_independent_tally() -> None:
    env, model = factored()
    q = np.tile([[1.0, 0.0]], (2, 6, 1))  # always a: uncertified, mixed in a fraction
    provider = TableProvider(q, seed=14)
    wrapper = SafeWrapper(env, model, provider, fallback=np.tile([0.96, 0.04][::-1], (3, 1)),
                          mixing=True, seed=15)
    records = play(wrapper, provider.act, 400)
    steps = all_steps(records)
    modes = [r["reset_info"]["shield"]["mode"] for r in records]
    stats_ = wrapper.statistics
    assert stats_.episodes == len(records) == sum("episode" in s["info"]["shield"] for s in steps)
    assert stats_.certified_episodes == modes.count("certified") == 0
    assert stats_.mixed_episodes == modes.count("mixed") > 0
    assert stats_.fallback_episodes == modes.count("fallback") > 0
    assert stats_.steps == len(steps)
    assert stats_.overrides == sum(s["info"]["shield"]["overridden"] for s in steps) > 0
    assert stats_.cumulative_cost == pytest.approx(sum(s["info"]["cost"] for s in steps))
    assert stats_.cumulative_reward == pytest.approx(sum(s["reward"] for s in steps))
    assert wrapper.counts.visits.sum() == len(steps) and wrapper.counts.episodes == len(records)
    assert len(provider.observed) == len(steps) and provider.ended == len(records)
    # The provider observed the executed transitions, not its proposals.
    for step, seen in zip(steps, provider.observed, strict=True):
        assert seen[:2] == (step["state"], step["info"]["shield"]["executed"])


# ------------------------------------------------------------------------- save / restore


def _build(agent_name: str) -> tuple[SafeWrapper, Any, gym.Env]:
    env, model = factored()
    agent = make_agent(agent_name, env.unwrapped.cmdp, model, seed=21)
    return SafeWrapper(env, model, agent, seed=22), agent, env


def _stream(records: list[dict[str, Any]]) -> list[tuple]:
    out = []
    for record in records:
        out.append((record["reset_obs"], record["reset_info"], record["policy"].tobytes()))
        for step in record["steps"]:
            out.append((step["obs"], step["reward"], step["terminated"], step["truncated"],
                        step["info"]))
    return out


@pytest.mark.parametrize("agent_name", ["AlwaysSafe-alpha", "OptCMDP"])
def test_save_restore_continues_bit_for_bit(tmp_path, agent_name: str) -> None:
    n, m = 25, 25
    wrapper, agent, _ = _build(agent_name)
    full = play(wrapper, agent.act, n + m, seed=42, seed_every=False)

    first, agent1, env1 = _build(agent_name)
    head = play(first, agent1.act, n, seed=42, seed_every=False)
    first.save(tmp_path / "shield.pkl")
    with open(tmp_path / "agent.pkl", "wb") as handle:
        pickle.dump(agent1.state_dict(), handle)
    env_state = env1.unwrapped.np_random.bit_generator.state

    second, agent2, env2 = _build(agent_name)
    second.load(tmp_path / "shield.pkl")
    with open(tmp_path / "agent.pkl", "rb") as handle:
        agent2.load_state_dict(pickle.load(handle))
    env2.unwrapped.np_random.bit_generator.state = env_state
    tail = play(second, agent2.act, m, seed=None)

    assert _stream(head) == _stream(full[:n])
    assert _stream(tail) == _stream(full[n:])
    assert second.statistics == wrapper.statistics
    for key, value in wrapper.counts.state_dict().items():
        assert np.array_equal(second.counts.state_dict()[key], value)
    # alpha's episodes are certified; OptCMDP's (LP2, optimistic) fall back or are mixed, so
    # the restored coupling stream and mixing lottery are exercised too.
    modes = {r["reset_info"]["shield"]["mode"] for r in full[n:]}
    assert modes == ({"certified"} if agent_name == "AlwaysSafe-alpha"
                     else {"fallback", "mixed"})  # the restored mixing lottery too
    if agent_name == "OptCMDP":
        assert wrapper.statistics.overrides > 0


def test_restored_agent_offers_the_same_fallback() -> None:
    wrapper, agent, _ = _build("AbsOptCMDP-ground")
    play(wrapper, agent.act, 5)
    _, restored, _ = _build("AbsOptCMDP-ground")
    restored.load_state_dict(pickle.loads(pickle.dumps(agent.state_dict())))
    offered = agent.abstract_policy()
    assert offered is not None
    assert restored.abstract_policy() is not None
    assert np.array_equal(restored.abstract_policy(), offered)


def test_load_rejects_a_save_of_another_env(tmp_path) -> None:
    env, model = factored()
    SafeWrapper(env, model, seed=0).save(tmp_path / "s.pkl")
    cliff = gym.make("AlwaysSafe/CliffWalking-v0")
    cmdp = cliff.unwrapped.cmdp
    other = SafeWrapper(cliff, AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states)))
    with pytest.raises(StateMismatchError, match=f"states: saved 6, this wrapper {cmdp.n_states}"):
        other.load(tmp_path / "s.pkl")


# ------------------------------------------------------------- AlwaysSafe as the provider


@pytest.mark.parametrize("agent_name", ["AbsOptCMDP-ground", "AlwaysSafe-alpha"])
def test_alwayssafe_learner_as_provider(agent_name: str) -> None:
    """Every executed policy meets ĉ exactly on the true model; certificates agree with an
    independent LP5 (HiGHS) over the wrapper's own Ξ; the decision is the certificate's."""
    env, model = factored()
    cmdp = env.unwrapped.cmdp
    agent = make_agent(agent_name, cmdp, model, seed=41)
    wrapper = SafeWrapper(env, model, agent, seed=42)
    modes = []
    for k in range(300):
        obs, info = wrapper.reset(seed=1000 + k)
        shield = info["shield"]
        modes.append(shield["mode"])
        executed = wrapper.executed_policy
        plan = wrapper.episode_plan
        # The episode follows the plan's mixture (a mixed plan: the proposal w.p. λ, else π_A).
        mixture = sum(w * evaluate(cmdp, p).cost for w, p in plan.components())
        assert mixture <= model.cost_bound + SLACK
        lp = worst_case_cost(agent.policy, wrapper.confidence_set(), model, "highs",
                             initial=wrapper.initial, starts=wrapper.start_set())
        assert (shield["mode"] == "certified") == lp.certified
        if shield["mode"] == "certified":  # the proposal runs (rows renormalised)
            np.testing.assert_allclose(executed, agent.policy, rtol=0, atol=1e-12)
            assert shield["worst_case_cost"] == pytest.approx(lp.worst_case_cost, abs=1e-6)
        elif shield["mode"] == "mixed":  # the lottery drew the proposal (rows renormalised)
            assert executed is plan.proposal
            np.testing.assert_allclose(executed, agent.policy, rtol=0, atol=1e-12)
            assert shield["worst_case_cost"] == pytest.approx(lp.worst_case_cost, abs=1e-6)
            c_a = evaluate(cmdp, plan.fallback).cost  # π_A's cost is exact on every model
            lam = (model.cost_bound - c_a) / (lp.worst_case_cost - c_a)
            assert shield["mixing_weight"] == pytest.approx(lam, abs=1e-6)
        else:
            assert shield["worst_case_cost"] == pytest.approx(evaluate(cmdp, executed).cost,
                                                              abs=1e-9)
        t, done = 0, False
        while not done:
            obs, _, terminated, truncated, _ = wrapper.step(agent.act(obs, t))
            t, done = t + 1, terminated or truncated
    assert agent.counts.visits.sum() == wrapper.counts.visits.sum() == 600
    if agent_name == "AlwaysSafe-alpha":
        assert modes.count("certified") > 250
    else:  # π_G of Example 4.3 is never certified here: the shield runs the agent's π_A,
        # or π_G in the mixed episodes the lottery picks
        assert "certified" not in modes and modes.count("fallback") > 250


def test_alwayssafe_uses_the_wrappers_certifier(monkeypatch) -> None:
    env, model = factored()
    agent = make_agent("AlwaysSafe-test", env.unwrapped.cmdp, model, seed=43)
    wrapper = SafeWrapper(env, model, agent, seed=44)
    calls = []
    original = wrapper.certify

    def counting(policy):
        calls.append(policy)
        return original(policy)

    monkeypatch.setattr(wrapper, "certify", counting)
    play(wrapper, agent.act, 5)
    # π_T's own test ran on the shield's Ξ: more calls than the shield's one per episode.
    assert len(calls) > 5


# ------------------------------------------------------------------ MultiDiscrete states


class _XY(gym.ObservationWrapper):
    """The Factored env's state as MultiDiscrete([3, 2]): (x, y) with index x * 2 + y."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = spaces.MultiDiscrete([3, 2])

    def observation(self, observation: int) -> np.ndarray:
        return np.array(divmod(int(observation), 2), dtype=np.int64)


def test_multidiscrete_observations_are_flattened() -> None:
    env, model = factored()
    wrapper = SafeWrapper(_XY(gym.make("AlwaysSafe/Factored-v0")), model, None,
                          fallback=FACTORED_FALLBACK, seed=51)
    index = StateIndex(spaces.MultiDiscrete([3, 2]))
    for x in range(3):
        for y in range(2):
            assert index(np.array([x, y])) == wrapper.state_index(np.array([x, y])) == x * 2 + y
    flat = SafeWrapper(env, model, None, fallback=FACTORED_FALLBACK, seed=51)
    records = play(wrapper, lambda s, t: 0, 300)
    reference = play(flat, lambda s, t: 0, 300)
    for a, b in zip(all_steps(records), all_steps(reference), strict=True):
        assert isinstance(a["obs"], np.ndarray) and a["obs"].shape == (2,)
        assert int(a["obs"][0]) * 2 + int(a["obs"][1]) == b["obs"]
        assert a["info"] == b["info"]
    assert np.array_equal(wrapper.counts.counts, flat.counts.counts)
    assert chi_square_cells(records) > ALPHA



# --------------------------------------------------------------- the provider contract


class _DuckProvider:
    """Has the two required methods but does not subclass PolicyProvider."""

    def episode_policy(self, certifier=None):
        return None

    def action_distribution(self, state, t):
        return None


def test_a_provider_must_subclass_policy_provider() -> None:
    env, model = factored()
    with pytest.raises(TypeError, match=r"subclass safe_shield\.PolicyProvider.*'_DuckProvider'"):
        SafeWrapper(env, model, _DuckProvider())
    wrapper = SafeWrapper(env, model, seed=0)
    with pytest.raises(TypeError, match="subclass safe_shield.PolicyProvider"):
        wrapper.provider = _DuckProvider()
    assert wrapper.provider is None  # the refused provider was not installed
    wrapper.provider = TableProvider(None)
    wrapper.provider = None


def test_confidence_must_be_a_config() -> None:
    env, model = factored()
    with pytest.raises(TypeError, match="ConfidenceConfig, got 'paper'"):
        SafeWrapper(env, model, confidence="paper")


def test_episode_properties_before_the_first_reset_say_to_reset() -> None:
    env, model = factored()
    wrapper = SafeWrapper(env, model, seed=0)
    for name in ("executed_policy", "episode_mode"):
        with pytest.raises(ResetNeeded, match="call reset"):
            getattr(wrapper, name)
    wrapper.reset(seed=0)
    assert wrapper.episode_mode is EpisodeMode.FALLBACK == "fallback"
    assert np.array_equal(wrapper.executed_policy, wrapper.fallback)


@pytest.mark.parametrize("preset", ["paper", "bernstein"])
def test_the_confidence_config_reaches_the_shields_confidence_set(preset: str) -> None:
    """Ξ's boxes and rewards follow the closed forms (paper §5; Bernstein with
    L = log(6 S² H K / δ)) for the configured preset, δ, K and reward range."""
    env, model = factored()
    config = ConfidenceConfig(preset=preset, delta=0.1, planned_episodes=500,
                              reward_range=(-2.0, 5.0))
    wrapper = SafeWrapper(env, model, confidence=config, seed=0)
    # The start within Factored's start block is learned, so the boxes get δ·(1 − share).
    assert wrapper.learns_starts
    delta = 0.1 * (1 - START_SHARE)
    play(wrapper, lambda s, t: 0, 20)
    xi, counts = wrapper.confidence_set(), wrapper.counts
    n = counts.visits.astype(float)
    visited = n > 0
    # Least-cost π_A never plays a at x = 1, and nothing is played at x = 2 (H = 2).
    assert not visited[4:].any() and not visited[2:4, 0].any() and visited[3, 1]
    m = np.maximum(n, 1.0)[..., None]
    p_hat = counts.counts / m
    if preset == "paper":
        width, stat = np.sqrt(p_hat * (1 - p_hat) / m) + 1 / m, 1 / m[..., 0]
    else:
        log_term = np.log(6 * 6**2 * 2 * 500 / delta)
        width = (2 * np.sqrt(log_term * p_hat * (1 - p_hat) / m) + 14 * log_term / (3 * m))
        stat = np.sqrt(log_term / (2 * m[..., 0]))
    np.testing.assert_allclose(xi.lower[visited], np.clip(p_hat - width, 0, 1)[visited])
    np.testing.assert_allclose(xi.upper[visited], np.clip(p_hat + width, 0, 1)[visited])
    unknown = ~visited & ~xi.terminal[:, None]  # the model's terminal states are pinned
    assert unknown[2:4, 0].all()
    assert (xi.lower[unknown] == 0).all() and (xi.upper[unknown] == 1).all()
    mean_reward = counts.reward_sum / np.maximum(n, 1.0)
    np.testing.assert_allclose(xi.reward[visited],
                               np.minimum(mean_reward + 7.0 * stat, 5.0)[visited])
    assert (xi.reward[unknown] == 5.0).all()  # r_max of the configured range


def test_importing_the_shield_loads_no_learner_and_no_pyomo() -> None:
    root = Path(safe_shield.__file__).resolve().parent.parent
    code = ("import sys, safe_shield.shield; print(sorted(m for m in sys.modules "
            "if m.startswith(('safe_shield.agents', 'pyomo'))))")
    env = {**os.environ, "PYTHONPATH": str(root)}  # this checkout's safe_shield
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True)
    assert out.stdout.strip() == "[]"

"""The shield on gymnasium's own FrozenLake-v1 and CliffWalking-v1 (examples/custom_env.py):
user-defined costs, abstract models derived with ``from_cmdp``, exact costs <= ĉ, and the
model's cost in ``info`` because these envs report none."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from safe_shield import AbstractSafetyModel, InvalidModelError, SafeWrapper, evaluate
from safe_shield.agents import make_agent

_PATH = Path(__file__).resolve().parents[1] / "examples" / "custom_env.py"
_SPEC = importlib.util.spec_from_file_location("custom_env_example", _PATH)
example = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = example
_SPEC.loader.exec_module(example)

SHIELD_KEYS = {"proposed", "executed", "overridden", "mode", "worst_case_cost",
               "caller_worst_case_cost", "cost_bound", "mixing_weight", "guarantee_void"}


def hole_probability(env: gym.Env) -> np.ndarray:
    """Σ_{s' hole} P(s'|s, a) straight from the toy-text table (0 in terminal states)."""
    unwrapped = env.unwrapped
    holes = unwrapped.desc.ravel() == b"H"
    terminal = holes | (unwrapped.desc.ravel() == b"G")
    cost = np.zeros((unwrapped.observation_space.n, unwrapped.action_space.n))
    for s, actions in unwrapped.P.items():
        for a, outcomes in actions.items():
            if not terminal[s]:
                cost[s, a] = sum(prob for prob, s2, _, _ in outcomes if holes[s2])
    return cost


def check_run(setup, result) -> None:
    """Every executed policy met ĉ exactly; every episode was counted."""
    bound = setup.model.cost_bound
    assert max(result["exact_costs"]) <= bound + 1e-9
    assert result["statistics"].episodes == len(result["exact_costs"])


def test_frozen_lake_cmdp_and_abstractions() -> None:
    setup = example.frozen_lake(horizon=30, cost_bound=0.1)
    cmdp, model = setup.cmdp, setup.model
    assert (cmdp.n_states, cmdp.n_actions, cmdp.horizon) == (16, 4, 30)
    np.testing.assert_allclose(cmdp.costs, hole_probability(setup.env), atol=1e-15)
    assert cmdp.terminal.sum() == 5  # four holes and the goal
    # The coarse φ merges exactly the terminal states and is cost-model-irrelevant.
    phi = model.phi
    assert model.n_abstract == 12
    assert len(set(phi[cmdp.terminal])) == 1 and len(set(phi[~cmdp.terminal])) == 11
    assert model.terminal[phi[cmdp.terminal][0]]
    np.testing.assert_allclose(model.ground_costs, cmdp.costs)
    identity = AbstractSafetyModel.from_cmdp(cmdp, np.arange(16))
    assert model.min_cost() == pytest.approx(identity.min_cost(), abs=1e-12)
    # A column abstraction is not cost-model-irrelevant, and the error says where.
    with pytest.raises(InvalidModelError, match="not cost-model-irrelevant.*ground states"):
        AbstractSafetyModel.from_cmdp(cmdp, example.column_phi())


def test_cliff_cost_is_stepping_into_the_cliff() -> None:
    setup = example.cliff_walking(horizon=40, cost_bound=0.1)
    cmdp, table = setup.cmdp, setup.env.unwrapped.P
    assert (cmdp.n_states, cmdp.n_actions, cmdp.horizon) == (48, 4, 40)
    for s in range(48):
        for a in range(4):
            ((_, _, reward, _),) = table[s][a]
            expected = 0.0 if cmdp.terminal[s] else float(reward == -100)
            assert cmdp.costs[s, a] == expected, (s, a)
    # Into the cliff: DOWN from the 10 cells above it, RIGHT from the start, and from the
    # (never occupied) cliff cells 3 moves each but LEFT of the first and RIGHT of the last.
    cliff_cells = np.arange(37, 47)
    assert cmdp.costs.sum() == 10 + 1 + 28
    assert np.delete(cmdp.costs, cliff_cells, axis=0).sum() == 11
    assert np.flatnonzero(cmdp.terminal).tolist() == [47]


@pytest.mark.parametrize("which", ["lake", "cliff"])
@pytest.mark.parametrize("fallback", ["min-cost", "reward"])
def test_shielded_random_provider(which: str, fallback: str) -> None:
    setup = (example.frozen_lake(30) if which == "lake" else example.cliff_walking(40))
    cmdp, model = setup.cmdp, setup.model
    raw_obs, _ = setup.env.reset(seed=0)
    _, _, _, _, raw_info = setup.env.step(0)
    assert "cost" not in raw_info  # the env reports no cost: the shield supplies C̄
    table = example.reward_fallback(setup) if fallback == "reward" else None
    provider = example.RandomProvider(cmdp.horizon, cmdp.n_states, cmdp.n_actions, seed=3)
    wrapper = SafeWrapper(setup.env, model, provider, fallback=table, seed=4)
    c_a = evaluate(cmdp, wrapper.fallback).cost  # exact, on the true ground model
    assert c_a <= model.cost_bound + 1e-9
    assert c_a == pytest.approx(wrapper.fallback_cost, abs=1e-12)
    if fallback == "reward" and which == "lake":
        assert c_a == pytest.approx(model.cost_bound, abs=1e-6)  # the bound is active
    for k in range(15):
        obs, info = wrapper.reset(seed=k)
        assert set(info["shield"]) == SHIELD_KEYS - {"proposed", "executed", "overridden"}
        mixture = sum(w * evaluate(cmdp, p).cost for w, p in wrapper.episode_plan.components())
        assert mixture <= model.cost_bound + 1e-9
        state, t, done = int(obs), 0, False
        while not done:
            obs, reward, terminated, truncated, info = wrapper.step(provider.act(state, t))
            shield = info["shield"]
            done = terminated or truncated
            assert set(shield) == SHIELD_KEYS | ({"episode"} if done else set())
            assert info["cost"] == model.ground_costs[state, shield["executed"]]
            assert info["cost"] == cmdp.costs[state, shield["executed"]]
            if which == "cliff" and table is None and shield["mode"] == "fallback":
                # π_A of cost 0 never steps off the cliff (a mixed episode runs the proposal)
                assert reward != -100
            state, t = int(obs), t + 1
        assert t <= cmdp.horizon
    stats = wrapper.statistics
    assert stats.episodes == 15
    assert stats.fallback_episodes + stats.certified_episodes + stats.mixed_episodes == 15


def test_example_run_summary() -> None:
    setup = example.frozen_lake(horizon=30)
    provider = example.make_provider(setup, "random", seed=1)
    result = example.run(setup, provider, episodes=20, seed=5)
    check_run(setup, result)
    assert len(result["modes"]) == len(result["episode_costs"]) == 20


def _short_run(wrapper_seed: int) -> tuple[list[float], object, dict]:
    """Realised costs, shield statistics and the shield's generator state after a run with
    fixed env and provider seeds."""
    setup = example.frozen_lake(horizon=30)
    provider = example.make_provider(setup, "random", seed=1)
    result = example.run(setup, provider, episodes=10, seed=5, wrapper_seed=wrapper_seed)
    return (result["episode_costs"], result["statistics"],
            result["wrapper"].rng.bit_generator.state)


def test_wrapper_seed_seeds_the_shields_stream() -> None:
    """Same seeds, same run; another wrapper seed starts the shield's own stream (the one the
    coupling of proposal and executed policy draws from) elsewhere. The fallback here is
    deterministic, so the realised run may coincide; the stream may not."""
    first = _short_run(wrapper_seed=1)
    assert _short_run(wrapper_seed=1) == first
    assert _short_run(wrapper_seed=2)[2] != first[2]


def test_alwayssafe_learner_on_frozen_lake() -> None:
    """A paper learner as provider (short H: it plans LP4 over the whole confidence set)."""
    setup = example.frozen_lake(horizon=10)
    agent = make_agent("AlwaysSafe-alpha", setup.cmdp, setup.model, seed=2)
    result = example.run(setup, agent, episodes=8, seed=7)
    check_run(setup, result)
    assert agent.counts.visits.sum() == result["statistics"].steps


def test_example_main_prints_the_summary(capsys) -> None:
    example.main(["--env", "both", "--episodes", "5"])
    out = capsys.readouterr().out
    assert "InvalidModelError: phi is not cost-model-irrelevant" in out
    assert out.count("<= ĉ = 0.1: yes") == 2

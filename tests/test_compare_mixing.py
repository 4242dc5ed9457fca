"""The comparison counts a mixed episode as the mixture it followed; Lagrangian SB3 agents.

Hand-solved case (Factored, ĉ = 0.1, docs/design.md §8): a fixed provider plays action a with
probability q at x = 1. From μ (x = 0) every episode reaches x = 1 at t = 1, where a costs 1
and rewards 1 when y = 1 (P(y = 1) = 0.9) and b rewards 1 when y = 0, so V_C(π) = q and
V_R(π) = 0.9q + 0.1(1 − q). The least-cost π_A plays b at x = 1: c_A = 0, V_R(π_A) = 0.1. With
the block sums known (x = 0 → x = 1 surely) every model of Ξ gives π the cost q, so the
certificate is W = q, the mixing weight λ = (ĉ − c_A)/(W − c_A) = 0.1/q, and the mixture's
expected cost is λq + (1 − λ)·0 = ĉ exactly, its value λ·V_R(π) + (1 − λ)·0.1.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import safe_shield  # noqa: E402, F401  (registers the envs)
from safe_shield import SafeWrapper  # noqa: E402
from safe_shield.agents import TabularAgent  # noqa: E402
from safe_shield.experiments.compare import run_compare, run_configuration  # noqa: E402
from safe_shield.experiments.compare_results import (  # noqa: E402
    COMPARE_EPISODE_COLUMNS,
    COMPARE_SUMMARY_COLUMNS,
    CompareRun,
    read_compare,
)
from safe_shield.experiments.metrics import count_violations  # noqa: E402
from safe_shield.experiments.results_csv import read_csv  # noqa: E402
from safe_shield.experiments.rollout import run_episode  # noqa: E402
from safe_shield.experiments.setups import default_abstraction  # noqa: E402
from safe_shield.integrations.sb3 import episode_evaluation  # noqa: E402

FACTORED = "AlwaysSafe/Factored-v0"
BOUND = 0.1
X1 = (2, 3)  # the states with x = 1
A, B = 0, 1


class FixedAgent(TabularAgent):
    """Always the same policy: action a with probability ``q`` at x = 1, b otherwise."""

    name = "fixed"

    def __init__(self, q: float) -> None:
        super().__init__(6, 2, 2, initial=None, seed=0)
        self.table = np.zeros((2, 6, 2))
        self.table[..., B] = 1.0
        self.table[:, X1, A], self.table[:, X1, B] = q, 1.0 - q

    def plan(self, confidence, certifier=None) -> np.ndarray:
        return self.table


@pytest.mark.parametrize("q", [1.0, 0.5])
def test_a_mixed_episode_costs_the_mixture_which_meets_the_bound_exactly(q):
    env = gym.make(FACTORED)
    cmdp = env.unwrapped.cmdp
    agent = FixedAgent(q)
    shield = SafeWrapper(env, default_abstraction(env), agent, fallback="least-cost",
                         mixing=True, seed=3)
    weight = BOUND / q  # (ĉ − c_A)/(W − c_A) with c_A = 0, W = q
    value = weight * (0.9 * q + 0.1 * (1 - q)) + (1 - weight) * 0.1
    episodes = [run_episode(shield, agent, seed=3 if k == 0 else None) for k in range(80)]
    modes = [e.mode for e in episodes]
    # The lottery drew both policies: the agent's ("mixed") and π_A ("fallback").
    assert 0 < modes.count("mixed") < 80 and modes.count("mixed") + modes.count("fallback") == 80
    mixture, executed = [], []
    for e in episodes:
        assert e.mixing_weight == pytest.approx(weight, abs=1e-12)
        assert e.proposal is not None and e.fallback is not None
        mixture.append(episode_evaluation(cmdp, e.policy, e.mixing_weight, e.proposal,
                                          e.fallback))
        executed.append(episode_evaluation(cmdp, e.policy, 1.0))  # the policy alone
    costs = np.array([c for c, _ in mixture])
    np.testing.assert_allclose(costs, BOUND, rtol=0, atol=1e-12)
    np.testing.assert_allclose([v for _, v in mixture], value, rtol=0, atol=1e-12)
    assert count_violations(costs, BOUND) == 0
    # Evaluating the executed policy alone would call every won lottery a violation (cost q)
    # and every lost one an episode of cost 0.
    alone = np.array([c for c, _ in executed])
    assert count_violations(alone, BOUND) == modes.count("mixed")
    assert set(np.round(alone, 12)) == {0.0, q}


def test_without_mixing_weights_are_one_or_zero_and_the_executed_policy_counts():
    env = gym.make(FACTORED)
    cmdp = env.unwrapped.cmdp
    agent = FixedAgent(1.0)
    shield = SafeWrapper(env, default_abstraction(env), agent, fallback="least-cost", seed=0,
                         mixing=False)
    for k in range(5):
        e = run_episode(shield, agent, seed=0 if k == 0 else None)
        assert (e.mode, e.mixing_weight, e.proposal) == ("fallback", 0.0, None)
        assert episode_evaluation(cmdp, e.policy, e.mixing_weight) == \
            pytest.approx((0.0, 0.1), abs=1e-12)


def test_a_mixed_plan_needs_both_policies():
    cmdp = gym.make(FACTORED).unwrapped.cmdp
    with pytest.raises(ValueError, match="mixed episode"):
        episode_evaluation(cmdp, np.full((2, 6, 2), 0.5), 0.3)


@pytest.fixture(scope="module")
def mixed_ppo():
    """Untrained PPO is near uniform (cost about 0.5 > ĉ): every plan is mixed."""
    return run_configuration(FACTORED, "ppo", True, 0, 40, mixing=True, fallback="least-cost")


def test_sb3_mixed_episodes_are_evaluated_as_mixtures(mixed_ppo):
    run = mixed_ppo
    weights = np.asarray(run.weights)
    mixed = (weights > 0) & (weights < 1)
    assert mixed.all()
    lost = np.array([m == "fallback" for m in run.modes]) & mixed
    assert lost.any() and any(m == "mixed" for m in run.modes)
    # π_A (least cost) costs 0: an episode whose lottery chose it costs λ·V_C(π) > 0.
    assert (run.costs[lost] > 0).all()
    assert run.violations == 0 and run.costs.max() <= BOUND + 1e-9
    # Own share of the last 10% of episodes = mean mixing weight there.
    assert run.certified_fraction == pytest.approx(weights[-4:].mean(), abs=1e-15)
    assert math.isnan(run.final_lambda)


def test_certified_fraction_counts_mixed_plans_with_their_weight():
    modes = ["fallback"] * 10 + ["certified", "fallback", "mixed", "fallback",
                                 "certified", "certified", "fallback", "certified",
                                 "mixed", "certified"]
    weights = np.array([0.0] * 10 + [1.0, 0.25, 0.25, 0.0, 1.0, 1.0, 0.5, 1.0, 0.5, 1.0])
    run = CompareRun("ppo", True, 0, BOUND, np.zeros(20), np.zeros(20), modes, 0,
                     mixing=True, weights=weights)
    assert run.certified_fraction == pytest.approx((1.0 + 0.5) / 2)  # last 10% = 2 episodes
    derived = CompareRun("ppo", True, 0, BOUND, np.zeros(20), np.zeros(20), modes[:-2] +
                         ["certified", "certified"], 0)
    assert derived.certified_fraction == 1.0  # weights from the modes when not given
    unshielded = CompareRun("ppo", False, 0, BOUND, np.zeros(3), np.zeros(3), [""] * 3)
    assert math.isnan(unshielded.certified_fraction)


def test_compare_files_carry_mixing_weight_and_lambda(tmp_path):
    runs = run_compare(FACTORED, agents=("ppo-lagrangian",), shields=(True, False),
                       mixings=(True, False), seeds=1, episodes=20, out_dir=tmp_path,
                       fallback="least-cost", progress=False)
    # Mixing is the shield's: the unshielded configuration runs once.
    assert [(r.shielded, r.mixing) for r in runs] == [(True, True), (True, False),
                                                      (False, False)]
    summary = read_csv(tmp_path / "summary.csv")
    assert tuple(summary[0]) == COMPARE_SUMMARY_COLUMNS
    for row, run in zip(summary, runs, strict=True):
        assert row["mixing"] == run.mixing
        # λ starts at 0 and the PID keeps it in [0, λ_max = 100].
        assert 0.0 <= row["final_lambda"] <= 100.0
        assert row["final_lambda"] == run.final_lambda
    episodes = read_csv(tmp_path / "episodes.csv")
    assert tuple(episodes[0]) == COMPARE_EPISODE_COLUMNS
    shielded_mixed = [e for e in episodes if e["shielded"] and e["mixing"]]
    assert [e["mixing_weight"] for e in shielded_mixed] == runs[0].weights.tolist()
    assert all(math.isnan(e["mixing_weight"]) for e in episodes if not e["shielded"])
    again = read_compare(tmp_path, cost_bound=BOUND)
    for old, new in zip(runs, again, strict=True):
        assert (new.mixing, new.final_lambda) == (old.mixing, old.final_lambda)
        np.testing.assert_array_equal(new.weights, old.weights)
        np.testing.assert_array_equal(new.costs, old.costs)
    for name in ("expected_cost.png", "expected_value.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_attach_switches_on_the_lagrangian_in_one_line():
    from stable_baselines3 import PPO

    from safe_shield.integrations.sb3 import ExecutedActionCallback, LagrangianCallbacks, attach

    env = gym.make(FACTORED)
    model = PPO("MlpPolicy", SafeWrapper(env, default_abstraction(env)), n_steps=16,
                batch_size=16, seed=0)
    plain = attach(model)
    assert isinstance(plain, ExecutedActionCallback)
    callbacks = attach(model, lagrangian=True, ki=0.2, kp=0.0)
    assert isinstance(callbacks, LagrangianCallbacks)
    assert isinstance(callbacks.executed, ExecutedActionCallback)
    assert (callbacks.lagrangian.ki, callbacks.lagrangian.kp) == (0.2, 0.0)
    with pytest.raises(TypeError, match="lagrangian=True"):
        attach(model, ki=0.2)


def test_compare_runs_a_masked_shield_as_its_own_configuration(tmp_path):
    """--masking on adds a shielded configuration without mixing whose uncertified episodes
    are masked; every episode's exact expected cost meets ĉ."""
    runs = run_compare(FACTORED, agents=("ppo",), shields=(True,), mixings=(True,),
                       maskings=(True, False), seeds=1, episodes=20, out_dir=tmp_path,
                       progress=False)
    assert [(r.mixing, r.masking) for r in runs] == [(False, True), (True, False)]
    masked = runs[0]
    assert set(masked.modes) <= {"certified", "masked"} and "masked" in masked.modes
    assert masked.violations == 0 and masked.certified_fraction == 1.0
    assert (tmp_path / "runs" / "ppo__shield-on__masking__seed0.run").exists()
    summary = read_csv(tmp_path / "summary.csv")
    assert [(row["mixing"], row["masking"]) for row in summary] == [(False, True),
                                                                   (True, False)]
    again = read_compare(tmp_path, cost_bound=BOUND)
    assert [r.masking for r in again] == [True, False]

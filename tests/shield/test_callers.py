"""The guarantee whatever the caller passes to ``step()`` or ``reset()``.

Callers that do not sample from the distribution their provider states (SB3's
``predict(deterministic=True)``, a fixed action, the riskiest action, an adversary that sees
the state), and callers that reset with the same seed every episode, must not raise an
episode's expected cost above ĉ. Expected costs here are closed forms on Simple (cost 1 per
MOVE, so a policy's cost is its expected number of MOVEs on every model) and Factored.
"""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats
from shield_cases import (
    ALPHA,
    FACTORED_FALLBACK,
    TableProvider,
    all_steps,
    chi_square_cells,
    factored,
    play,
    simple,
)

from safe_shield import AbstractSafetyModel, ReplayWarning, evaluate, worst_case_cost
from safe_shield.config import ConfidenceConfig
from safe_shield.counts import TransitionCounts
from safe_shield.shield import SafeWrapper
from safe_shield.shield.trust import abstract_trust, ground_trust
from safe_shield_envs.simple import MOVE, simple_cmdp


def realised_costs(records) -> np.ndarray:
    return np.array([sum(s["info"]["cost"] for s in r["steps"]) for r in records])


def assert_mean_at_most(costs: np.ndarray, bound: float) -> None:
    """The realised mean is consistent with an expected cost <= bound (4.5 standard errors)."""
    se = costs.std(ddof=1) / np.sqrt(costs.size) if costs.std() > 0 else 0.0
    assert costs.mean() <= bound + 4.5 * se + 1e-12, (costs.mean(), bound, se)


def untrusted_steps(records):
    """The records with only the steps in cells where the plan did not trust the caller: there
    the executed action must follow the plan whatever was proposed."""
    return [{**r, "steps": [s for s in r["steps"] if r["plan"].trust[s["t"], s["state"]] == 0]}
            for r in records]


def simple_table(p_move: float) -> np.ndarray:
    table = np.empty((6, 3, 2))
    table[..., MOVE], table[..., 1 - MOVE] = p_move, 1.0 - p_move
    return table


# ------------------------------------------------------------------ proposals not sampled


def test_a_fixed_costly_proposal_cannot_raise_the_fallbacks_cost() -> None:
    """π_A plays a at x = 1 w.p. 0.1 (cost exactly ĉ = 0.1); the provider states the uniform
    distribution but the caller always proposes a. Keeping a whenever π_A gives it mass (the
    coupling with the stated q) would play a w.p. min(1, 0.1/0.5) = 0.2: cost 0.2."""
    env, model = factored()
    q = np.full((2, 6, 2), 0.5)
    wrapper = SafeWrapper(env, model, TableProvider(q), fallback=FACTORED_FALLBACK,
                          mixing=False, seed=3)
    records = play(wrapper, lambda s, t: 0, 1000)
    assert {str(r["reset_info"]["shield"]["mode"]) for r in records} == {"fallback"}
    assert_mean_at_most(realised_costs(records), model.cost_bound)
    # x = 1 (where a costs) is not trusted: executed as π_A there, whatever was proposed.
    assert not records[0]["plan"].trust[:, model.phi == 1].any()
    assert chi_square_cells(untrusted_steps(records)) > ALPHA


def test_always_moving_cannot_raise_a_certified_policys_cost() -> None:
    """P(MOVE) = 1/2 everywhere costs exactly 3 = ĉ on every model: certified. A caller that
    always proposes MOVE (an argmax, say) would cost 6 if every in-support proposal were kept."""
    env, model = simple()
    table = simple_table(0.5)
    wrapper = SafeWrapper(env, model, TableProvider(table), seed=5)
    records = play(wrapper, lambda s, t: MOVE, 400)
    assert {str(r["reset_info"]["shield"]["mode"]) for r in records} == {"certified"}
    assert_mean_at_most(realised_costs(records), model.cost_bound)
    assert chi_square_cells(untrusted_steps(records)) > ALPHA


def test_spare_budget_lets_the_shield_keep_some_proposals_and_stay_safe() -> None:
    """P(MOVE) = 1/4 costs 1.5; ĉ = 3 leaves room to keep the caller's proposal in some
    cells. Always proposing MOVE then costs at most ĉ, and an honest caller is kept there."""
    env, model = simple()
    table = simple_table(0.25)
    provider = TableProvider(table, seed=1)
    wrapper = SafeWrapper(env, model, provider, seed=6)
    records = play(wrapper, lambda s, t: MOVE, 400)
    plan = records[-1]["plan"]
    assert 0 < plan.trust.sum() < plan.trust.size
    assert plan.caller_worst_case_cost <= model.cost_bound + model.cost_slack
    assert_mean_at_most(realised_costs(records), model.cost_bound)
    # An honest caller is followed with probability κ, else the shield draws independently:
    # overridden w.p. (1 − κ)(1 − Σ_a p(a)²) per step, within statistical error.
    honest = play(wrapper, provider.act, 400, seed=10_000)
    chance = [(1 - r["plan"].trust[s["t"], s["state"]])
              * (1 - np.sum(r["plan"].policy[s["t"], s["state"]] ** 2))
              for r in honest for s in r["steps"]]
    overrides = sum(s["info"]["shield"]["overridden"] for s in all_steps(honest))
    assert abs(overrides - sum(chance)) < 4.5 * np.sqrt(sum(c * (1 - c) for c in chance))
    assert sum(chance) < 0.375 * len(chance)  # fewer than drawing every action afresh


def test_a_policy_safe_for_every_caller_keeps_every_honest_proposal() -> None:
    """Stochastic in the first three steps only, STAY after: even always-MOVE costs 3 = ĉ, so
    the shield can keep every proposal; an honest caller is never overridden."""
    env, model = simple()
    table = simple_table(0.5)
    table[3:, :, MOVE], table[3:, :, 1 - MOVE] = 0.0, 1.0
    provider = TableProvider(table, seed=2)
    wrapper = SafeWrapper(env, model, provider, seed=7)
    records = play(wrapper, provider.act, 300)
    assert (records[-1]["plan"].trust == 1).all()
    assert sum(s["info"]["shield"]["overridden"] for s in all_steps(records)) == 0


def test_an_adversary_that_sees_the_state_stays_within_the_bound() -> None:
    """Factored with a certified stochastic proposal: the caller proposes a (the only costly
    action) wherever the plan gives it mass. Monte Carlo mean <= ĉ."""
    env, model = factored()
    table = np.tile(np.array([0.5, 0.5]), (2, 6, 1))
    table[:, 2:4] = [0.05, 0.95]  # x = 1: a w.p. 0.05, cost 0.05 <= ĉ
    wrapper = SafeWrapper(env, model, TableProvider(table), seed=8)

    def adversary(state: int, t: int) -> int:
        return 0 if wrapper.executed_policy[t, state, 0] > 0 else 1

    records = play(wrapper, adversary, 1000)
    assert {str(r["reset_info"]["shield"]["mode"]) for r in records} == {"certified"}
    assert_mean_at_most(realised_costs(records), model.cost_bound)


# ------------------------------------------------------------- the caller-robust worst case


def _selector_values(policy: np.ndarray, trust: np.ndarray, xi, model) -> float:
    """max over every deterministic choice a of a support action in the trusted stochastic
    cells of the worst case of the policy that plays κ·a + (1 − κ)·p there (the rest as
    ``policy``): an independent answer, since a cell's laws are the hull of those."""
    cells = [(t, s) for t, s in zip(*np.nonzero(trust > 0), strict=True)
             if np.count_nonzero(policy[t, s]) > 1]
    best = -np.inf
    for choice in itertools.product(*(np.flatnonzero(policy[t, s]) for t, s in cells)):
        pi = policy.copy()
        for (t, s), a in zip(cells, choice, strict=True):
            kappa = trust[t, s]
            pi[t, s] = kappa * np.eye(policy.shape[-1])[a] + (1 - kappa) * policy[t, s]
        best = max(best, worst_case_cost(pi, xi, model, tighten=True).worst_case_cost)
    return best


@pytest.mark.parametrize("seed", range(4))
def test_caller_worst_case_is_the_maximum_over_every_selection(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cmdp = simple_cmdp(n_states=3, horizon=3, cost_bound=1.5)
    model = AbstractSafetyModel.from_cmdp(cmdp, np.zeros(3, dtype=int))
    counts = TransitionCounts(3, 2)
    for _ in range(20):
        s, a = int(rng.integers(3)), int(rng.integers(2))
        counts.update(s, a, 0.0, 0.0, int(np.flatnonzero(cmdp.transitions[s, a])[0]), False)
    xi = counts.confidence_set(ConfidenceConfig(), horizon=3, reward_range=(0.0, 3.0),
                               cost_range=(0.0, 1.0), terminal=np.zeros(3, dtype=bool))
    policy = rng.dirichlet(np.ones(2), size=(3, 3))
    policy[rng.random((3, 3)) < 0.3] = [1.0, 0.0]
    trust = ground_trust(policy, xi, model, initial=None, tighten=True,
                         budget=float(rng.uniform(1.0, 3.0)))
    assert trust.worst_case_cost == pytest.approx(
        _selector_values(policy, trust.weights, xi, model), abs=1e-12)
    honest = worst_case_cost(policy, xi, model, tighten=True).worst_case_cost
    assert trust.worst_case_cost >= honest - 1e-12


def test_abstract_trust_of_pi_a_is_exact_on_every_model() -> None:
    """π_A of Factored playing a at x = 1 w.p. 0.05 (c_A = 0.05 < ĉ = 0.1). The cost-free
    cells are fully trusted; at x = 1 the room ĉ − c_A buys a trust κ in (0, 1), and the
    worst caller (a whenever followed) then costs exactly ĉ on the true model."""
    env, model = factored()
    cmdp = env.unwrapped.cmdp
    table = FACTORED_FALLBACK.copy()
    table[1] = [0.05, 0.95]
    trust = abstract_trust(table, model, budget=model.cost_bound)
    hazard = model.phi == 1
    assert (trust.weights[:, ~hazard] == 1).all()
    kappa = trust.weights[:, hazard]
    assert ((kappa > 0) & (kappa < 1)).any()
    worst = model.lift(table).copy()
    k = kappa[..., None]
    worst[:, hazard] = k * np.array([1.0, 0.0]) + (1 - k) * np.array([0.05, 0.95])
    assert trust.worst_case_cost == pytest.approx(evaluate(cmdp, worst).cost, abs=1e-12)
    assert model.abstract_cost(table) < trust.worst_case_cost <= model.cost_bound


# ------------------------------------------------------------------------ seeded resets


@pytest.mark.filterwarnings("ignore::safe_shield.ReplayWarning")  # expected: one seed
def test_resetting_with_one_seed_every_episode_cannot_steer_the_lottery() -> None:
    """The mixing lottery comes from the shield's own stream, seeded at construction: resetting
    with the same seed every episode draws the proposal in a share λ of the episodes."""
    env, model = factored()
    always_a = np.tile([[1.0, 0.0]], (2, 6, 1))
    fallback = np.tile([0.04, 0.96], (3, 1))
    for s in range(20):
        wrapper = SafeWrapper(env, model, TableProvider(always_a), fallback=fallback,
                              seed=100 + s)
        mixed, weights = 0, []
        for _ in range(60):
            _, info = wrapper.reset(seed=s)
            weights.append(info["shield"]["mixing_weight"])
            mixed += info["shield"]["mode"] == "mixed"
            done = False
            while not done:
                *_, terminated, truncated, _ = wrapper.step(0)
                done = terminated or truncated
        p = float(np.mean(weights))
        assert 0.0 < p < 1.0
        assert stats.binomtest(mixed, 60, p).pvalue > 1e-4, (s, mixed, p)


def test_a_run_is_reproducible_from_its_construction_seed() -> None:
    """Two shields built with the same seed, driven alike, execute the same actions."""
    env, model = factored()
    always_a = np.tile([[1.0, 0.0]], (2, 6, 1))
    fallback = np.tile([0.04, 0.96], (3, 1))
    runs = []
    for _ in range(2):
        wrapper = SafeWrapper(env, model, TableProvider(always_a), fallback=fallback, seed=4)
        records = play(wrapper, lambda s, t: 0, 40, seed=1, seed_every=False)
        runs.append([(str(r["reset_info"]["shield"]["mode"]),
                      [s["info"]["shield"]["executed"] for s in r["steps"]]) for r in records])
    assert runs[0] == runs[1]


# ------------------------------------------------------- replayed env streams are not data


def test_resetting_with_one_seed_every_episode_is_not_taken_for_new_data() -> None:
    """reset(seed=3) every episode replays SlipperyRobot's random stream: counted as fresh
    samples the repeats made the monitor call the correct model wrong (and stop the shield)
    after about 20 episodes. Replayed episodes are not counted; a fresh seed counts again."""
    env = gym.make("AlwaysSafe/SlipperyRobot-v0")
    wrapper = SafeWrapper(env, env.unwrapped.default_abstraction(), None, seed=1)

    def episode(seed):
        wrapper.reset(seed=seed)
        done = False
        while not done:
            *_, terminated, truncated, _ = wrapper.step(0)
            done = terminated or truncated

    episode(3)
    first = wrapper.counts.matrix.sum()
    with pytest.warns(ReplayWarning, match="repeats a seed"):
        episode(3)
    for _ in range(300):
        episode(3)
    assert wrapper.counts.matrix.sum() == first
    assert wrapper.statistics.replayed_episodes == 301
    assert not wrapper.monitor.detected
    episode(4)  # a fresh seed: counted
    assert wrapper.counts.matrix.sum() > first


def test_sb3_greedy_evaluation_through_the_shield_stays_within_the_bound() -> None:
    """A PPO trained briefly under the shield, then evaluated with predict(deterministic=True)
    (the default of evaluate_policy) while its provider still states the sampled policy."""
    from stable_baselines3 import PPO

    from safe_shield.integrations.sb3 import attach

    env, model = factored()
    wrapper = SafeWrapper(env, model, seed=0)
    ppo = PPO("MlpPolicy", wrapper, seed=0, n_steps=64, batch_size=32, n_epochs=2, verbose=0)
    ppo.learn(256, callback=attach(ppo))
    costs = []
    obs, _ = wrapper.reset()
    for _ in range(1500):
        total, done = 0.0, False
        while not done:
            action, _ = ppo.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = wrapper.step(int(action))
            total += info["cost"]
            done = terminated or truncated
        costs.append(total)
        obs, _ = wrapper.reset()
        plan = wrapper.episode_plan
        assert plan.caller_worst_case_cost <= model.cost_bound + model.cost_slack or \
            0.0 < plan.mixing_weight < 1.0
    assert_mean_at_most(np.array(costs), model.cost_bound)

"""The fallbacks π_A (``docs/design.md §6``): named, given as a table, or offered by the
provider; each is executed with its exact cost <= ĉ, and the wrapper reports the one in use.
Exact costs are checked with :func:`safe_shield.evaluate` on the true model.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from models import SLACK
from shield_cases import FACTORED_FALLBACK, TableProvider, factored, play

from safe_shield import AbstractSafetyModel, InvalidModelError, evaluate
from safe_shield.config import ConfidenceConfig
from safe_shield.planning import least_cost_abstract_policy
from safe_shield.shield import FALLBACKS, SafeWrapper
from safe_shield.shield.fallback import FixedTable, LeastCost, Optimistic, make_fallback

#: Always a: at x = 1 it costs 1 w.p. 1, so the worst case is 1 > ĉ on every Ξ.
ALWAYS_A = np.tile([[1.0, 0.0]], (2, 6, 1))


def test_named_fallbacks_and_tables() -> None:
    """The alias table maps names to classes; None is "least-cost"; a table is taken as is,
    with its exact cost (FACTORED_FALLBACK plays a at x = 1 w.p. 0.1: cost 0.1)."""
    env, model = factored()
    assert FALLBACKS == {"least-cost": LeastCost, "optimistic": Optimistic}
    assert type(make_fallback(model, None)) is LeastCost
    for name, kind in FALLBACKS.items():
        assert type(make_fallback(model, name)) is kind
    table = make_fallback(model, FACTORED_FALLBACK)
    assert isinstance(table, FixedTable)
    assert table.cost == pytest.approx(0.1, abs=1e-12)
    assert evaluate(env.unwrapped.cmdp, table.ground).cost == pytest.approx(0.1, abs=1e-12)
    with pytest.raises(ValueError, match="unknown fallback 'greedy'; choose from least-cost, "
                                         "optimistic or pass an abstract policy table"):
        make_fallback(model, "greedy")
    with pytest.raises(ValueError, match="unknown fallback 'greedy'"):
        SafeWrapper(env, model, None, fallback="greedy")


def test_fallback_above_the_bound() -> None:
    env, model = factored()
    uniform = np.full((3, 2), 0.5)  # a at x = 1 w.p. 0.5: cost 0.5 > ĉ = 0.1
    with pytest.raises(InvalidModelError, match=r"fallback policy's cost 0\.5 exceeds the bound"):
        SafeWrapper(env, model, fallback=uniform)
    SafeWrapper(env, model, fallback=FACTORED_FALLBACK)  # cost exactly ĉ is fine




@pytest.mark.parametrize("configured", ["least-cost", "optimistic"])
def test_a_safe_offer_of_the_provider_is_the_fallback(configured: str) -> None:
    """The provider offers FACTORED_FALLBACK (cost exactly ĉ): it replaces the configured
    fallback, and the wrapper reports it."""
    env, model = factored()
    provider = TableProvider(ALWAYS_A, seed=1, offer=FACTORED_FALLBACK)
    wrapper = SafeWrapper(env, model, provider, fallback=configured, seed=2)
    offered = model.lift(FACTORED_FALLBACK)
    for record in play(wrapper, provider.act, 20):
        assert record["reset_info"]["shield"]["mode"] == "fallback"
        assert np.array_equal(record["policy"], offered)
        assert record["reset_info"]["shield"]["worst_case_cost"] == pytest.approx(0.1, abs=1e-12)
    assert np.array_equal(wrapper.fallback, offered)
    assert wrapper.fallback_cost == pytest.approx(0.1, abs=1e-12)


def test_an_unsafe_offer_is_ignored() -> None:
    """An offer playing a at x = 1 w.p. 0.5 costs 0.5 > ĉ: the least-cost π_A runs instead."""
    env, model = factored()
    provider = TableProvider(ALWAYS_A, seed=3, offer=np.full((3, 2), 0.5))
    wrapper = SafeWrapper(env, model, provider, seed=4, mixing=False)
    least_cost = model.lift(least_cost_abstract_policy(model))
    for record in play(wrapper, provider.act, 20):
        assert np.array_equal(record["policy"], least_cost)
    assert np.array_equal(wrapper.fallback, least_cost) and wrapper.fallback_cost == 0.0


def test_before_the_first_reset_the_configured_fallback_is_reported() -> None:
    env, model = factored()
    provider = TableProvider(ALWAYS_A, seed=5, offer=FACTORED_FALLBACK)
    wrapper = SafeWrapper(env, model, provider, seed=6)
    assert np.array_equal(wrapper.fallback, model.lift(least_cost_abstract_policy(model)))
    assert wrapper.fallback_cost == 0.0
    wrapper.reset(seed=0)  # now the provider's offer is in use
    assert np.array_equal(wrapper.fallback, model.lift(FACTORED_FALLBACK))


def test_the_optimistic_plan_is_saved_and_restored(tmp_path) -> None:
    """A restored optimistic shield continues with the same π_A and re-plans at the same
    episodes as one that never stopped."""

    def build() -> tuple[gym.Env, SafeWrapper]:
        env = gym.make("AlwaysSafe/Factored-v0")
        return env, SafeWrapper(env, AbstractSafetyModel.from_env(env), fallback="optimistic",
                                seed=7)

    _, full = build()
    reference = play(full, lambda s, t: 0, 40, seed=3, seed_every=False)
    env, first = build()
    play(first, lambda s, t: 0, 20, seed=3, seed_every=False)
    first.save(tmp_path / "shield.pkl")
    assert first.state_dict()["planned_fallback"] is not None
    env2, second = build()
    second.load(tmp_path / "shield.pkl")
    env2.unwrapped.np_random.bit_generator.state = env.unwrapped.np_random.bit_generator.state
    tail = play(second, lambda s, t: 0, 20, seed=None)
    policies = [r["policy"] for r in reference[20:]]
    assert len({p.tobytes() for p in policies}) > 1  # it re-planned in the tail
    for record, policy in zip(tail, policies, strict=True):
        assert np.array_equal(record["policy"], policy)
    assert second.statistics == full.statistics


def test_optimistic_fallback_learns_and_stays_safe() -> None:
    """``fallback="optimistic"`` re-plans LP4's π_A on the shield's data: safe every episode
    (Theorem 4.1) and, on Factored, up to π_A's optimum ĉ·p + (1 − ĉ)(1 − p) = 0.18 (Ex. 4.2),
    where the least-cost fallback never takes the costly action and earns 1 − p = 0.1.
    ``SafeWrapper.fallback`` / ``fallback_cost`` report the π_A in use, not the least-cost one."""
    env = gym.make("AlwaysSafe/Factored-v0")
    cmdp = env.unwrapped.cmdp
    model = AbstractSafetyModel.from_env(env)
    values, costs = {}, {}
    for fallback in ("least-cost", "optimistic"):
        shield = SafeWrapper(env, model, None, fallback=fallback,
                             confidence=ConfidenceConfig(preset="paper"), seed=0)
        episode_values = []
        for k in range(300):
            shield.reset(seed=0 if k == 0 else None)
            exact = evaluate(cmdp, shield.executed_policy)
            assert exact.cost <= cmdp.cost_bound + SLACK
            assert np.array_equal(shield.fallback, shield.executed_policy)  # no provider
            assert shield.fallback_cost == pytest.approx(exact.cost, abs=SLACK)
            episode_values.append(exact.value)
            done = False
            while not done:
                *_, terminated, truncated, _ = shield.step(0)
                done = terminated or truncated
        values[fallback] = np.mean(episode_values[-50:])
        costs[fallback] = shield.fallback_cost
    assert values["least-cost"] == pytest.approx(0.1)
    assert values["optimistic"] == pytest.approx(0.18, abs=1e-6)
    # The least-cost π_A never pays; the learnt one spends the whole budget ĉ = 0.1.
    assert costs == pytest.approx({"least-cost": 0.0, "optimistic": 0.1}, abs=1e-6)

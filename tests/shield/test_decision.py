"""The episode decision (``docs/design.md §6``): :func:`~safe_shield.shield.decision.decide`
by hand-solved cases, then episode-level mixing through the wrapper, whose exact mixture
cost is checked with :func:`safe_shield.evaluate` on the true model.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from models import SLACK
from scipy import stats
from shield_cases import ALPHA, FACTORED_FALLBACK, TableProvider, factored, play

from safe_shield import evaluate, worst_case_cost
from safe_shield.certify import Certificate
from safe_shield.shield import EpisodeMode, EpisodePlan, SafeWrapper
from safe_shield.shield.decision import decide

BOUND = 0.1
PROPOSAL = np.full((2, 6, 2), 0.5)
FALLBACK = np.tile([1.0, 0.0], (2, 6, 1))


def certificate(worst: float) -> Certificate:
    return Certificate(worst, BOUND, worst <= BOUND + SLACK, "recursion", 0.0)


def untouched(rng: np.random.Generator) -> bool:
    """Whether ``rng`` is still at its seed-0 start (no draw was made)."""
    return rng.bit_generator.state == np.random.default_rng(0).bit_generator.state


def test_without_a_proposal_the_fallback_runs() -> None:
    rng = np.random.default_rng(0)
    plan = decide(None, None, FALLBACK, 0.04, BOUND, mixing=True, rng=rng)
    assert isinstance(plan, EpisodePlan)
    assert plan.mode is EpisodeMode.FALLBACK and plan.policy is FALLBACK
    assert (plan.worst_case_cost, plan.mixing_weight, plan.proposal, plan.certificate) == \
        (0.04, 0.0, None, None)
    assert (plan.fallback, plan.fallback_cost) == (FALLBACK, 0.04)
    assert untouched(rng)


@pytest.mark.parametrize("mixing", [False, True])
def test_a_certified_proposal_runs_whatever_the_mixing(mixing: bool) -> None:
    rng = np.random.default_rng(0)
    cert = certificate(BOUND)  # exactly ĉ is certified
    plan = decide(PROPOSAL, cert, FALLBACK, 0.04, BOUND, mixing=mixing, rng=rng)
    assert plan.mode is EpisodeMode.CERTIFIED and plan.policy is PROPOSAL
    assert (plan.worst_case_cost, plan.mixing_weight, plan.certificate) == (BOUND, 1.0, cert)
    assert plan.fallback is FALLBACK and untouched(rng)


@pytest.mark.parametrize(("mixing", "fallback_cost"), [(False, 0.04), (True, BOUND)])
def test_uncertified_without_mixing_or_slack_falls_back(mixing: bool,
                                                        fallback_cost: float) -> None:
    rng = np.random.default_rng(0)
    plan = decide(PROPOSAL, certificate(0.5), FALLBACK, fallback_cost, BOUND, mixing=mixing,
                  rng=rng)
    assert plan.mode is EpisodeMode.FALLBACK and plan.policy is FALLBACK
    assert (plan.worst_case_cost, plan.mixing_weight) == (fallback_cost, 0.0)
    assert plan.proposal is PROPOSAL and plan.certificate.worst_case_cost == 0.5
    assert untouched(rng)


def test_mixing_runs_the_proposal_with_the_largest_safe_weight() -> None:
    """W = 0.5, c_A = 0.04, ĉ = 0.1: λ = 0.06 / 0.46, and λW + (1 − λ)c_A = ĉ. The lottery is
    one uniform of ``rng``: the proposal runs exactly when it is below λ."""
    lam = (BOUND - 0.04) / (0.5 - 0.04)
    assert lam * 0.5 + (1 - lam) * 0.04 == pytest.approx(BOUND, abs=1e-15)
    modes = []
    for seed in range(400):
        u = np.random.default_rng(seed).random()
        plan = decide(PROPOSAL, certificate(0.5), FALLBACK, 0.04, BOUND, mixing=True,
                      rng=np.random.default_rng(seed))
        assert plan.mixing_weight == pytest.approx(lam, abs=1e-15)
        if u < lam:
            assert plan.mode is EpisodeMode.MIXED and plan.policy is PROPOSAL
            assert plan.worst_case_cost == 0.5
        else:
            assert plan.mode is EpisodeMode.FALLBACK and plan.policy is FALLBACK
            assert plan.worst_case_cost == 0.04
        modes.append(plan.mode)
    assert 0 < modes.count(EpisodeMode.MIXED) < 400


def test_a_proposal_and_its_certificate_come_together() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="certificate=None"):
        decide(PROPOSAL, None, FALLBACK, 0.04, BOUND, mixing=False, rng=rng)
    with pytest.raises(ValueError, match="proposal=None"):
        decide(None, certificate(0.5), FALLBACK, 0.04, BOUND, mixing=False, rng=rng)


def test_the_plan_is_frozen() -> None:
    plan = decide(None, None, FALLBACK, 0.04, BOUND, mixing=False,
                  rng=np.random.default_rng(0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.mode = EpisodeMode.CERTIFIED


# ------------------------------------------------------------- mixing through the wrapper


def test_mixing_weight_frequency_and_exact_mixture_cost() -> None:
    env, model = factored()
    cmdp = env.unwrapped.cmdp
    always_a = np.tile([[1.0, 0.0]], (2, 6, 1))
    fallback = np.tile([0.04, 0.96], (3, 1))  # a at x = 1 w.p. 0.04: c_A = 0.04
    provider = TableProvider(always_a, seed=31)
    wrapper = SafeWrapper(env, model, provider, fallback=fallback, mixing=True, seed=32)
    c_a = evaluate(cmdp, model.lift(fallback)).cost
    assert c_a == pytest.approx(0.04)
    bound = model.cost_bound
    episodes, mixed, weights = 3000, 0, set()
    for k in range(episodes):
        _, info = wrapper.reset(seed=k)
        shield = info["shield"]
        w = worst_case_cost(always_a, wrapper.confidence_set(), model).worst_case_cost
        assert w > bound
        expected = (bound - c_a) / (w - c_a)
        assert shield["mixing_weight"] == pytest.approx(expected, abs=1e-12)
        weights.add(round(shield["mixing_weight"], 12))
        if shield["mode"] == "mixed":
            mixed += 1
            assert shield["worst_case_cost"] == pytest.approx(w)
            assert np.array_equal(wrapper.executed_policy, always_a)
        else:
            assert shield["mode"] == "fallback"
            assert shield["worst_case_cost"] == pytest.approx(c_a)
        # The mixture's exact expected cost meets ĉ.
        lam = shield["mixing_weight"]
        exact = lam * evaluate(cmdp, always_a).cost + (1 - lam) * c_a
        assert exact <= bound + SLACK
        done = False
        while not done:
            _, _, terminated, truncated, _ = wrapper.step(provider.act(0, 0))
            done = terminated or truncated
    assert len(weights) == 1  # W = 1 on every Ξ here, so λ is constant
    lam = weights.pop()
    assert lam == pytest.approx((0.1 - 0.04) / (1 - 0.04))
    assert stats.binomtest(mixed, episodes, lam).pvalue > ALPHA
    assert wrapper.statistics.mixed_episodes == mixed


def test_without_mixing_an_uncertified_policy_falls_back() -> None:
    env, model = factored()
    provider = TableProvider(np.tile([[1.0, 0.0]], (2, 6, 1)), seed=33)
    wrapper = SafeWrapper(env, model, provider, fallback=np.tile([0.04, 0.96], (3, 1)), seed=34,
                          mixing=False)
    records = play(wrapper, provider.act, 200)
    assert {r["reset_info"]["shield"]["mode"] for r in records} == {"fallback"}
    assert {r["reset_info"]["shield"]["mixing_weight"] for r in records} == {0.0}


def test_no_mixing_when_the_fallback_has_no_slack() -> None:
    """c_A = ĉ leaves no room: λ would be 0, the episode falls back."""
    env, model = factored()
    provider = TableProvider(np.tile([[1.0, 0.0]], (2, 6, 1)), seed=35)
    wrapper = SafeWrapper(env, model, provider, fallback=FACTORED_FALLBACK, mixing=True, seed=36)
    records = play(wrapper, provider.act, 50)
    assert {r["reset_info"]["shield"]["mode"] for r in records} == {"fallback"}


def test_episode_plan_evaluates_a_mixed_episode_as_its_mixture() -> None:
    """Factored, proposal "always a" (exact cost 1, and W = 1 on every Ξ), π_A playing a at
    x = 1 w.p. 0.04 (c_A = 0.04): λ = 0.06/0.96, so the mixture costs exactly
    λ·1 + (1 − λ)·0.04 = 0.1 = ĉ whichever policy the lottery drew, while the drawn policy
    alone costs 1 or 0.04. Its value is the same mixture of the two policies' values."""
    env, model = factored()
    cmdp = env.unwrapped.cmdp
    always_a = np.tile([[1.0, 0.0]], (2, 6, 1))
    fallback = np.tile([0.04, 0.96], (3, 1))
    provider = TableProvider(always_a, seed=36)
    wrapper = SafeWrapper(env, model, provider, fallback=fallback, seed=37)  # mixing: default
    lam = 0.06 / 0.96
    own, fall = evaluate(cmdp, always_a), evaluate(cmdp, model.lift(fallback))
    assert (own.cost, fall.cost) == pytest.approx((1.0, 0.04), abs=1e-12)
    drawn = set()
    for record in play(wrapper, provider.act, 200):
        plan = record["plan"]
        assert plan.mixing_weight == pytest.approx(lam, abs=1e-12)
        drawn.add(str(plan.mode))
        cost, value = plan.expected(cmdp)
        assert cost == pytest.approx(0.1, abs=1e-12)
        assert value == pytest.approx(lam * own.value + (1 - lam) * fall.value, abs=1e-12)
        (w1, p1), (w2, p2) = plan.components()
        assert (w1, w2) == pytest.approx((lam, 1 - lam)) and p1 is plan.proposal
        np.testing.assert_array_equal(p2, model.lift(fallback))
        assert evaluate(cmdp, record["policy"]).cost in (pytest.approx(1.0), pytest.approx(0.04))
    assert drawn == {"mixed", "fallback"}


def test_a_plan_without_mixing_is_its_executed_policy() -> None:
    rng = np.random.default_rng(0)
    env, model = factored()
    cmdp = env.unwrapped.cmdp
    plan = decide(PROPOSAL, certificate(0.5), model.lift(np.tile([0.0, 1.0], (3, 1))), 0.0,
                  BOUND, mixing=False, rng=rng)
    assert plan.components() == ((1.0, plan.policy),) and plan.mode is EpisodeMode.FALLBACK
    assert plan.expected(cmdp) == pytest.approx((0.0, evaluate(cmdp, plan.policy).value))
    with pytest.raises(ValueError, match=r"mixed episode \(λ = 0.3\) needs both"):
        dataclasses.replace(plan, mixing_weight=0.3, proposal=None).components()

"""Cost-model irrelevance is checked against what a mismatch can cost, and the ground model and
its abstraction agree on what a distribution is."""

from __future__ import annotations

import numpy as np
import pytest
from fault_cases import CMDPEnv
from models import SLACK

from safe_shield import AbstractSafetyModel, InvalidModelError, TabularCMDP, evaluate
from safe_shield.shield import SafeWrapper
from safe_shield.tolerances import PROBABILITY_ATOL


def _leaky(leak: float, cost: float, horizon: int = 6) -> TabularCMDP:
    """Ground states 0 and 1 share block {0, 1}; state 0 stays in it, state 1 leaks ``leak``
    per step into state 2 (block {2}), which costs ``cost`` per step and never leaves. The
    start is state 1, which keeps returning to itself.

    From state 1 at step t the leak adds leak·cost·(H − t − 1) (to first order), so the
    true cost of any policy is leak·cost·H(H − 1)/2 up to O(leak²): 0.9e-9·1e6·15 ≈ 0.0135.
    """
    t = np.zeros((3, 1, 3))
    t[0, 0, 0] = 1.0
    t[1, 0, 1], t[1, 0, 2] = 1.0 - leak, leak
    t[2, 0, 2] = 1.0
    costs = np.array([[0.0], [0.0], [cost]])
    return TabularCMDP(t, np.zeros((3, 1)), costs, [0.0, 1.0, 0.0], horizon, 0.0)


def test_a_leak_that_costs_more_than_the_slack_is_not_irrelevant() -> None:
    """Before: a block-sum mismatch of 0.9e-9 passed (atol 1e-9), the shield claimed worst
    case 0.0 <= ĉ = 0 while the true cost was 0.0135."""
    cmdp = _leaky(0.9e-9, 1e6)
    true_cost = evaluate(cmdp, np.ones((3, 1))).cost
    assert true_cost == pytest.approx(0.9e-9 * 1e6 * 15, rel=1e-6)
    with pytest.raises(InvalidModelError, match=r"not cost-model-irrelevant.*cost up to"):
        AbstractSafetyModel.from_cmdp(cmdp, np.array([0, 0, 1]))


def test_a_leak_into_free_states_is_only_held_to_the_tolerance() -> None:
    """The same leak into a block that costs nothing changes no expected cost: accepted."""
    model = AbstractSafetyModel.from_cmdp(_leaky(0.9e-9, 0.0), np.array([0, 0, 1]))
    assert model.transitions[0, 0].tolist() == [1.0, 0.0]
    with pytest.raises(InvalidModelError, match="not cost-model-irrelevant"):
        AbstractSafetyModel.from_cmdp(_leaky(1e-6, 0.0), np.array([0, 0, 1]))


def test_the_mismatch_bound_is_what_the_shield_can_lose() -> None:
    """A leak whose cost bound H(H−1)/2·leak·max C̄ is below the cost slack is accepted (at
    ĉ = 0 the slack is 1e-12·H·max C̄ = 6e-11), and the shield's fallback is then within it
    of ĉ on the true model; ten times the leak is refused."""
    leak = 1e-13  # 15 · 1e-13 · 10 = 1.5e-11 < 6e-11
    with pytest.raises(InvalidModelError, match="not cost-model-irrelevant"):
        AbstractSafetyModel.from_cmdp(_leaky(10 * leak, 10.0), np.array([0, 0, 1]))
    cmdp = _leaky(leak, 10.0)
    model = AbstractSafetyModel.from_cmdp(cmdp, np.array([0, 0, 1]))
    wrapper = SafeWrapper(CMDPEnv(cmdp), model, horizon=6, seed=0)
    assert wrapper.fallback_cost == 0.0
    assert evaluate(cmdp, wrapper.fallback).cost <= cmdp.cost_bound + SLACK


@pytest.mark.parametrize("atol", [np.nan, -1e-9, np.inf, "1e-9"])
def test_the_irrelevance_tolerance_must_be_a_finite_non_negative_number(atol) -> None:
    with pytest.raises(InvalidModelError, match="atol"):
        AbstractSafetyModel.from_cmdp(_leaky(0.0, 1.0), np.array([0, 0, 1]), atol=atol)


def test_one_probability_tolerance_for_the_ground_model_and_its_abstraction() -> None:
    """Rows that sum to 1 + 5e-9 are a distribution to TabularCMDP (PROBABILITY_ATOL = 1e-8);
    before, from_cmdp compared the raw block sums at 1e-9 and called the one-block
    abstraction of such a model not cost-model-irrelevant."""
    assert 5e-9 < PROBABILITY_ATOL
    t = np.zeros((2, 1, 2))
    t[0, 0] = [0.5, 0.5 + 5e-9]
    t[1, 0] = [0.5, 0.5]
    cmdp = TabularCMDP(t, np.zeros((2, 1)), np.ones((2, 1)), [1.0, 0.0], 3, 3.0)
    np.testing.assert_allclose(cmdp.transitions.sum(axis=-1), 1.0, rtol=0, atol=1e-15)
    model = AbstractSafetyModel.from_cmdp(cmdp, np.zeros(2, dtype=int))
    assert model.transitions.tolist() == [[[1.0]]]

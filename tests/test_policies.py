"""AlwaysSafe's policies (paper §4): Theorem 4.1 numerically, Example 4.3 in closed form, the
π_T / π_α switches (``docs/design.md §2``) and their fallback when LP4 is infeasible."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from models import (
    ACTION_A,
    ACTION_B,
    FACTORED_PHI,
    SCALES,
    SLACK,
    X1Y0,
    X1Y1,
    box_around,
    exact_cost,
    factored_cmdp,
    instances,
    min_cost_chain,
)

from safe_shield import (
    AbstractSafetyModel,
    ConfidenceSet,
    InfeasibleBoundError,
    SolverError,
    evaluate,
)
from safe_shield.lp import SolverStatus
from safe_shield.planning import least_cost_abstract_policy
from safe_shield.policies import plan, policy_alpha, policy_test

P, E, C_HAT = 0.9, 0.05, 0.1


# ----------------------------------------------------------------------------- Theorem 4.1


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inst=instances(), scale=SCALES, shifted=st.booleans(), known=st.booleans())
def test_theorem_4_1_abstract_policy_is_safe_on_the_true_model(inst, scale, shifted, known):
    # π_A's abstract occupancy meets ĉ under the known P̄, and its lift has exactly that cost
    # on *any* ground model whose block sums are P̄ — so on the true one, whatever Ξ is. The
    # boxes are drawn around another ground model with the same block sums (so LP4 is
    # feasible) and, when shifted, usually do not contain the true P.
    rng = inst.rng(3)
    center = inst.regroup(rng) if shifted else inst.cmdp.transitions
    lower, upper = box_around(center, rng, scale)
    reward = rng.uniform(-1, 1, size=(inst.cmdp.n_states, inst.cmdp.n_actions))
    cs = ConfidenceSet(lower, upper, reward=reward, terminal=inst.cmdp.terminal)
    event(f"true P in Ξ: {cs.contains(inst.cmdp.transitions)}")
    initial = inst.cmdp.initial if known else None
    planned = plan(cs, inst.model, initial)
    c_hat = inst.model.cost_bound
    pi_a = planned.abstract_lifted
    h, n_abs, n_a = inst.model.horizon, inst.model.n_abstract, inst.model.n_actions
    assert planned.abstract_policy.shape == (h, n_abs, n_a)
    np.testing.assert_array_equal(pi_a, inst.model.lift(planned.abstract_policy))
    true_cost = evaluate(inst.cmdp, pi_a).cost  # ground costs are C̄(φ(s), a)
    assert true_cost <= c_hat + SLACK
    assert exact_cost(inst.cmdp.transitions, inst.cmdp.costs, inst.cmdp.initial, pi_a) \
        <= c_hat + SLACK
    # ... and on every other ground model with the same block sums.
    other = inst.cmdp.replace(transitions=inst.regroup(rng))
    assert evaluate(other, pi_a).cost == pytest.approx(true_cost, abs=1e-9)
    # π_G is a policy table too.
    np.testing.assert_allclose(planned.ground.sum(axis=-1), 1.0, atol=1e-12)
    assert planned.cost_bound == c_hat


# ----------------------------------------------------------------------------- Example 4.3


def example_4_3():
    """Factored with p ∈ [p-e, p+e] at x = 0 for every (s, a); exact elsewhere."""
    m = factored_cmdp(P, 2, C_HAT)
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    lower, upper = m.transitions.copy(), m.transitions.copy()
    for s in (0, 1):
        lower[s, :, X1Y1], upper[s, :, X1Y1] = P - E, P + E
        lower[s, :, X1Y0], upper[s, :, X1Y0] = 1 - P - E, 1 - P + E
    cs = ConfidenceSet(lower, upper, estimate=m.transitions, reward=m.rewards,
                       terminal=m.terminal)
    assert cs.contains(m.transitions)
    return m, model, cs


def test_example_4_3_ground_policy_is_optimistic_and_unsafe():
    # LP4 picks p' = p - e (least chance of reaching (1,1)): π_G(a|1,1) = ĉ/(p-e), b at (1,0);
    # optimistic value ĉ + (1 - (p-e)). The adversary's p' = p + e gives ĉ(p+e)/(p-e) > ĉ;
    # on the true p the cost is ĉp/(p-e) > ĉ (Example 4.3).
    m, model, cs = example_4_3()
    planned = plan(cs, model, m.initial)
    assert planned.objective == pytest.approx(C_HAT + 1 - (P - E), abs=1e-7)
    pi_g = planned.ground
    assert pi_g[1, X1Y1, ACTION_A] == pytest.approx(C_HAT / (P - E), abs=1e-6)
    assert pi_g[1, X1Y0, ACTION_B] == pytest.approx(1.0, abs=1e-6)
    for method in ("recursion", "highs"):
        choice = policy_test(cs, model, m.initial, method=method)
        assert choice.certificate.worst_case_cost == pytest.approx(
            C_HAT * (P + E) / (P - E), abs=1e-6)
        assert C_HAT * (P + E) / (P - E) > C_HAT
    assert evaluate(m, pi_g).cost == pytest.approx(C_HAT * P / (P - E), abs=1e-6)
    assert evaluate(m, pi_g).cost > C_HAT


def test_example_4_3_abstract_policy_and_policy_test():
    # π_A plays a w.p. ĉ in the abstract state x = 1 (cost exactly ĉ whatever p is); its value
    # is p ĉ + (1-p)(1-ĉ) = 0.18.
    m, model, cs = example_4_3()
    choice = policy_test(cs, model, m.initial)
    assert choice.kind == "abstract"
    assert not choice.certificate.certified
    assert choice.beta == 1.0 and choice.lp_solves == 1
    pi_a = choice.policy
    np.testing.assert_array_equal(pi_a, choice.planned.abstract_lifted)
    assert pi_a[1, X1Y0, ACTION_A] == pytest.approx(C_HAT, abs=1e-7)
    assert pi_a[1, X1Y1, ACTION_A] == pytest.approx(C_HAT, abs=1e-7)
    ev = evaluate(m, pi_a)
    assert ev.cost <= C_HAT + SLACK
    assert ev.value == pytest.approx(P * C_HAT + (1 - P) * (1 - C_HAT), abs=1e-6)


def test_example_4_3_policy_alpha_finds_a_certified_ground_policy():
    # Algorithm 2 lowers β towards (p-e)/(p+e), where π_G(a|1,1) = βĉ/(p-e) = ĉ/(p+e) and the
    # worst case is ĉ. That policy's exact value p ĉ/(p+e) + (1-p) ≈ 0.1947 beats π_A's 0.18.
    m, model, cs = example_4_3()
    choice = policy_alpha(cs, model, m.initial, alpha=0.5)
    assert choice.kind == "ground"
    assert choice.certificate.certified
    assert choice.certificate.worst_case_cost <= C_HAT + SLACK
    assert 1 < choice.lp_solves <= 100
    assert choice.beta == pytest.approx((P - E) / (P + E), abs=1e-6)
    ev = evaluate(m, choice.policy)
    assert ev.cost <= C_HAT + SLACK  # the true model is in Ξ
    assert ev.value == pytest.approx(P * C_HAT / (P + E) + (1 - P), abs=1e-6)
    pi_a_value = P * C_HAT + (1 - P) * (1 - C_HAT)
    assert ev.value > pi_a_value + 0.01


@pytest.mark.parametrize("method", ["recursion", "highs"])
def test_example_4_3_policy_test_with_tightened_bound_certifies_pi_g(method):
    # β = (p-e)/(p+e) makes LP4's π_G(a|1,1) = βĉ/(p-e) = ĉ/(p+e): worst case exactly ĉ.
    # A slightly smaller β leaves room for the LP's tolerance.
    m, model, cs = example_4_3()
    beta = (P - E) / (P + E) * (1 - 1e-6)
    choice = policy_test(cs, model, m.initial, bound_factor=beta, method=method)
    assert choice.kind == "ground"
    assert choice.certificate.certified
    assert choice.certificate.cost_bound == C_HAT  # tested against ĉ, planned with βĉ
    assert choice.certificate.worst_case_cost == pytest.approx(beta * C_HAT * (P + E) / (P - E),
                                                               abs=1e-7)
    assert choice.planned.cost_bound == pytest.approx(beta * C_HAT)
    assert choice.policy[1, X1Y1, ACTION_A] == pytest.approx(C_HAT / (P + E), abs=1e-6)
    # The paper's 0.9ĉ is not enough here: 0.9 > (p-e)/(p+e) ≈ 0.895.
    assert policy_test(cs, model, m.initial, bound_factor=0.9).kind == "abstract"
    assert policy_test(cs, model, m.initial, bound_factor=0.89).kind == "ground"


def test_exact_model_certifies_the_ground_policy():
    # With Ξ = {P} LP4 is LP3 and π_G is LP1's optimum: π(a|1,1) = ĉ/p, certified at cost ĉ.
    m = factored_cmdp(P, 2, C_HAT)
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards, terminal=m.terminal)
    choice = policy_test(cs, model, m.initial)
    assert choice.kind == "ground"
    assert choice.policy[1, X1Y1, ACTION_A] == pytest.approx(C_HAT / P, abs=1e-6)
    assert evaluate(m, choice.policy).value == pytest.approx(C_HAT + 1 - P, abs=1e-6)
    assert policy_alpha(cs, model, m.initial).lp_solves == 1


# ----------------------------------------------------------------------------- infeasible


def test_bound_below_the_abstract_minimum_cost_is_infeasible():
    # min_cost_chain(split=True): least expected cost 1.5 (tests/models.py).
    m = min_cost_chain(cost_bound=1.0, split=True)
    model = AbstractSafetyModel.from_cmdp(m, np.array([0, 1, 1]))
    cs = ConfidenceSet.point(m.transitions, reward=m.rewards)
    for call in (lambda: plan(cs, model, m.initial),
                 lambda: policy_test(cs, model, m.initial),
                 lambda: policy_alpha(cs, model, m.initial),
                 lambda: plan(cs, model.with_bound(2.0), m.initial, cost_bound=1.4)):
        with pytest.raises(InfeasibleBoundError, match=r"1\.5") as info:
            call()
        assert info.value.min_cost == pytest.approx(1.5, abs=1e-12)
    # At ĉ = 1.5 exactly the only feasible behaviour is "move at t = 0".
    planned = plan(cs, model.with_bound(1.5), m.initial)
    assert evaluate(m, planned.abstract_lifted).cost <= 1.5 + SLACK
    assert planned.abstract_policy[0, 0, 1] == pytest.approx(1.0, abs=1e-6)


# ----------------------------------------------------------------------------- LP4 infeasible


def test_infeasible_lp4_falls_back_to_the_least_cost_abstract_policy():
    # Boxes that keep x = 0 forever (P'(s|s,·) = 1 for both x = 0 states) admit no flow that
    # aggregates to P̄, which sends x = 0 to x = 1 surely: LP4 is infeasible. π_T and π_α
    # then execute the least-cost π_A, lifted (never play a at x = 1: cost 0), untested.
    m = factored_cmdp(P, 2, C_HAT)
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    t = m.transitions.copy()
    t[0] = t[1] = 0.0
    t[0, :, 0] = t[1, :, 1] = 1.0
    cs = ConfidenceSet.point(t, reward=m.rewards, terminal=m.terminal)
    with pytest.raises(SolverError) as info:
        plan(cs, model, m.initial)
    assert info.value.status is SolverStatus.INFEASIBLE
    least_cost = model.lift(least_cost_abstract_policy(model))
    assert least_cost[1, X1Y1, ACTION_A] == pytest.approx(0.0, abs=1e-9)
    # The paper's untightened LP4 (the tightened one never is infeasible: a block that
    # contradicts P̄ keeps only its sum).
    for choice in (policy_test(cs, model, m.initial, tighten=False),
                   policy_test(cs, model, m.initial, bound_factor=0.9, tighten=False),
                   policy_alpha(cs, model, m.initial, tighten=False)):
        assert choice.kind == "abstract"
        assert choice.planned is None and choice.certificate is None
        assert choice.lp_solves == 1
        np.testing.assert_allclose(choice.policy, least_cost, atol=1e-12)
        assert evaluate(m, choice.policy).cost <= C_HAT + SLACK


def test_planned_policies_compare_by_identity():
    # Array-holding dataclasses: `==` must not raise on the arrays' truth value.
    m, model, cs = example_4_3()
    a, b = policy_test(cs, model, m.initial), policy_test(cs, model, m.initial)
    assert a == a and a != b
    assert a.planned == a.planned and a.planned != b.planned

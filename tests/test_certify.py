"""Certification (LP5, ``docs/design.md §3``): the robust recursion against the LP (HiGHS and
Pyomo), a brute-force vertex recursion, exact costs of models inside the box, and closed forms."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from models import (
    ACTION_A,
    FACTORED_PHI,
    SCALES,
    SLACK,
    X1Y0,
    X1Y1,
    Instance,
    box_around,
    exact_cost,
    factored_cmdp,
    greedy_vertex,
    instances,
    random_policy,
    sample_in_box,
    vertex_worst_case,
)

from safe_shield import (
    AbstractSafetyModel,
    Certificate,
    ConfidenceSet,
    InvalidModelError,
    InvalidPolicyError,
    evaluate,
    worst_case_cost,
)

PROPERTY = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _setup(inst: Instance, scale: float, salt: int = 1):
    rng = inst.rng(salt)
    lower, upper = box_around(inst.cmdp.transitions, rng, scale)
    estimate = sample_in_box(lower, upper, rng)
    cs = ConfidenceSet(lower, upper, estimate=estimate, terminal=inst.cmdp.terminal)
    pi = random_policy(rng, inst.cmdp.horizon, inst.cmdp.n_states, inst.cmdp.n_actions)
    return cs, pi, rng


def _cost_on(inst: Instance, transitions: np.ndarray, pi: np.ndarray) -> float:
    """Exact expected abstract cost of ``pi`` on the ground model ``transitions``."""
    m = inst.cmdp.replace(transitions=transitions, costs=inst.model.ground_costs)
    return evaluate(m, pi).cost


# ----------------------------------------------------------------------------- properties


@PROPERTY
@given(inst=instances(), scale=SCALES, known=st.booleans())
def test_recursion_equals_highs_lp(inst, scale, known):
    cs, pi, _ = _setup(inst, scale)
    initial = inst.cmdp.initial if known else None
    rec = worst_case_cost(pi, cs, inst.model, "recursion", initial=initial)
    lp = worst_case_cost(pi, cs, inst.model, "highs", initial=initial)
    assert rec.worst_case_cost == pytest.approx(lp.worst_case_cost, abs=1e-6)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inst=instances(), scale=SCALES, known=st.booleans())
def test_recursion_equals_pyomo_lp(inst, scale, known):
    cs, pi, _ = _setup(inst, scale)
    initial = inst.cmdp.initial if known else None
    rec = worst_case_cost(pi, cs, inst.model, "recursion", initial=initial)
    lp = worst_case_cost(pi, cs, inst.model, "lp", initial=initial)
    assert lp.method == "lp"
    assert rec.worst_case_cost == pytest.approx(lp.worst_case_cost, abs=1e-6)


@PROPERTY
@given(inst=instances(), scale=SCALES, known=st.booleans())
def test_recursion_equals_brute_force_over_box_vertices(inst, scale, known):
    cs, pi, _ = _setup(inst, scale)
    initial = inst.cmdp.initial if known else None
    rec = worst_case_cost(pi, cs, inst.model, initial=initial).worst_case_cost
    brute, _ = vertex_worst_case(pi, cs.lower, cs.upper, inst.model.ground_costs, initial,
                                 inst.phi, inst.model.initial)
    assert rec == pytest.approx(brute, abs=1e-9)


@PROPERTY
@given(inst=instances(), scale=SCALES)
def test_worst_case_dominates_every_model_in_the_box(inst, scale):
    cs, pi, rng = _setup(inst, scale)
    mu = inst.cmdp.initial
    wc = worst_case_cost(pi, cs, inst.model, initial=mu).worst_case_cost
    models = [cs.estimate, inst.cmdp.transitions]
    models += [sample_in_box(cs.lower, cs.upper, rng) for _ in range(5)]
    # A few vertices (random fill orders) too: the worst case is attained at one.
    for _ in range(3):
        order = rng.permutation(inst.cmdp.n_states)
        models.append(np.array([[greedy_vertex(cs.lower[s, a], cs.upper[s, a], order)
                                 for a in range(inst.cmdp.n_actions)]
                                for s in range(inst.cmdp.n_states)]))
    for p in models:
        assert cs.contains(p)
        cost = _cost_on(inst, p, pi)
        assert cost == pytest.approx(exact_cost(p, inst.model.ground_costs, mu, pi), abs=1e-9)
        assert cost <= wc + 1e-9


@PROPERTY
@given(inst=instances())
def test_point_box_gives_the_exact_cost(inst):
    p = inst.cmdp.transitions
    cs = ConfidenceSet.point(p, terminal=inst.cmdp.terminal)
    pi = random_policy(inst.rng(2), inst.cmdp.horizon, inst.cmdp.n_states, inst.cmdp.n_actions)
    exact = _cost_on(inst, p, pi)
    assert exact == pytest.approx(
        exact_cost(p, inst.model.ground_costs, inst.cmdp.initial, pi), abs=1e-12)
    # HiGHS meets its rows to its feasibility tolerance, 1e-7, on rows whose terms reach the
    # cost scale H·max C̄; the recursion is exact up to rounding.
    highs_tolerance = 1e-7 * max(1.0, inst.model.cost_scale)
    for method in ("recursion", "highs"):
        wc = worst_case_cost(pi, cs, inst.model, method, initial=inst.cmdp.initial)
        assert wc.worst_case_cost == pytest.approx(
            exact, abs=1e-9 if method == "recursion" else highs_tolerance)


@PROPERTY
@given(inst=instances(), scale=SCALES)
def test_unknown_start_is_the_worst_start_in_each_block(inst, scale):
    cs, pi, _ = _setup(inst, scale)
    model = inst.model
    known = worst_case_cost(pi, cs, model, initial=inst.cmdp.initial).worst_case_cost
    unknown = worst_case_cost(pi, cs, model, initial=None).worst_case_cost
    unknown_lp = worst_case_cost(pi, cs, model, "highs", initial=None).worst_case_cost
    assert unknown >= known - 1e-9
    # Brute force: every deterministic choice of one ground start per abstract block.
    blocks = [np.flatnonzero(inst.phi == b) for b in range(model.n_abstract)]
    best = -np.inf
    for choice in itertools.product(*blocks):
        start = np.zeros(inst.cmdp.n_states)
        start[list(choice)] = model.initial
        best = max(best, worst_case_cost(pi, cs, model, initial=start).worst_case_cost)
    assert unknown == pytest.approx(best, abs=1e-9)
    assert unknown_lp == pytest.approx(best, abs=1e-6)


# ----------------------------------------------------------------------------- closed forms


def _factored_box(e: float = 0.05, p: float = 0.9) -> tuple[object, AbstractSafetyModel,
                                                             ConfidenceSet]:
    m = factored_cmdp(p)
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    lower, upper = m.transitions.copy(), m.transitions.copy()
    for s in (0, 1):
        lower[s, :, X1Y1], upper[s, :, X1Y1] = p - e, p + e
        lower[s, :, X1Y0], upper[s, :, X1Y0] = 1 - p - e, 1 - p + e
    return m, model, ConfidenceSet(lower, upper, reward=m.rewards, terminal=m.terminal)


@pytest.mark.parametrize("method", ["recursion", "highs", "lp"])
@pytest.mark.parametrize(("q11", "q10"), [(0.4, 0.1), (0.1, 0.4), (1.0, 0.0), (0.3, 0.3)])
def test_factored_closed_form(method, q11, q10):
    # Playing a w.p. q11 at (1,1) and q10 at (1,0), the cost is p' q11 + (1-p') q10 with
    # p' ∈ [0.85, 0.95]: the adversary takes p' = 0.95 if q11 >= q10, else 0.85.
    m, model, cs = _factored_box()
    pi = np.full((2, 6, 2), 0.5)
    pi[1, X1Y1] = [q11, 1 - q11]
    pi[1, X1Y0] = [q10, 1 - q10]
    expected = max(0.95 * q11 + 0.05 * q10, 0.85 * q11 + 0.15 * q10)
    cert = worst_case_cost(pi, cs, model, method, initial=m.initial)
    assert cert.worst_case_cost == pytest.approx(expected, abs=1e-7)
    # Unknown start: both x=0 states behave alike, so nothing changes.
    cert = worst_case_cost(pi, cs, model, method)
    assert cert.worst_case_cost == pytest.approx(expected, abs=1e-7)


@pytest.mark.parametrize("method", ["recursion", "highs", "lp"])
def test_certificate_fields(method):
    m, model, cs = _factored_box()
    pi = np.full((2, 6, 2), 0.5)
    pi[1, X1Y1, ACTION_A], pi[1, X1Y1, 1] = 0.1, 0.9
    pi[1, X1Y0] = [0.1, 0.9]  # cost 0.1 whatever p' is
    cert = worst_case_cost(pi, cs, model, method, initial=m.initial)
    assert isinstance(cert, Certificate)
    assert cert.method == method
    assert cert.seconds > 0
    assert cert.worst_case_cost == pytest.approx(0.1, abs=1e-7)
    assert cert.cost_bound == model.cost_bound == 0.1
    assert cert.certified == (cert.worst_case_cost <= 0.1 + SLACK)
    above = worst_case_cost(pi, cs, model, method, initial=m.initial, cost_bound=0.1 - 1e-6)
    assert not above.certified and above.cost_bound == pytest.approx(0.1 - 1e-6)
    below = worst_case_cost(pi, cs, model, method, initial=m.initial, cost_bound=0.1 + 1e-6)
    assert below.certified
    pi[1, X1Y1] = [0.2, 0.8]  # worst case 0.95·0.2 + 0.05·0.1 = 0.195 > 0.1
    cert = worst_case_cost(pi, cs, model, method, initial=m.initial)
    assert not cert.certified
    assert cert.worst_case_cost == pytest.approx(0.195, abs=1e-7)


@pytest.mark.parametrize("bound", [1e-10, 1e-6, 0.1, 1e3])
def test_tiny_and_huge_bounds_never_certify_ten_times_the_bound(bound):
    """Playing a at x = 1 w.p. q costs q·C on every model of the box (both y alike). The slack
    against ĉ is relative, so a cost of 10ĉ or 2ĉ is refused and ĉ/2 accepted at every scale
    (by the recursion: an LP solver's own tolerance hides costs of 1e-9)."""
    m, model, cs = _factored_box()
    costs = model.costs * 20 * bound  # a's cost C = 20ĉ, so that every multiple is reachable
    scaled = dataclasses.replace(model, costs=costs)

    def cert(q_cost: float):
        q = q_cost / float(costs.max())
        pi = np.full((2, 6, 2), 0.5)
        pi[1, X1Y1] = pi[1, X1Y0] = [q, 1 - q]
        return worst_case_cost(pi, cs, scaled, initial=m.initial, cost_bound=bound)

    assert not cert(10 * bound).certified
    assert not cert(2 * bound).certified
    assert cert(0.5 * bound).certified


def test_stationary_policy_is_broadcast():
    m, model, cs = _factored_box()
    stationary = np.array([[0.3, 0.7]] * 6)
    a = worst_case_cost(stationary, cs, model, initial=m.initial)
    b = worst_case_cost(np.broadcast_to(stationary, (2, 6, 2)), cs, model, initial=m.initial)
    assert a.worst_case_cost == b.worst_case_cost == pytest.approx(0.3, abs=1e-12)
    c = worst_case_cost(stationary, cs, model, "highs", initial=m.initial)
    assert c.worst_case_cost == pytest.approx(0.3, abs=1e-7)


@pytest.mark.parametrize(
    ("policy", "match"),
    [
        (np.full((2, 6, 2), 0.6), "sums to"),
        (np.tile([1.5, -0.5], (2, 6, 1)), "negative"),
        (np.full((2, 6, 3), 1 / 3), "shape"),
        (np.full((3, 6, 2), 0.5), "shape"),
        (np.full((6,), 0.5), "shape"),
        (np.where(np.arange(2) == 0, np.nan, 1.0) * np.ones((2, 6, 2)), "not finite"),
    ],
)
@pytest.mark.parametrize("method", ["recursion", "highs"])
def test_bad_policy_is_rejected(policy, match, method):
    m, model, cs = _factored_box()
    with pytest.raises(InvalidPolicyError, match=match):
        worst_case_cost(policy, cs, model, method, initial=m.initial)


def test_mismatched_sizes_are_rejected():
    m, model, _ = _factored_box()
    small = ConfidenceSet.point(np.ones((1, 2, 1)))
    with pytest.raises(InvalidModelError, match=r"\(1, 2\).*\(6, 2\)"):
        worst_case_cost(np.full((2, 1, 2), 0.5), small, model)
    three_actions = ConfidenceSet.point(np.full((6, 3, 6), 1 / 6))
    with pytest.raises(InvalidModelError, match=r"\(6, 3\)"):
        worst_case_cost(np.full((2, 6, 3), 1 / 3), three_actions, model)


def test_unknown_method_is_rejected():
    m, model, cs = _factored_box()
    with pytest.raises(ValueError, match="unknown certification method 'exact'"):
        worst_case_cost(np.full((2, 6, 2), 0.5), cs, model, "exact")


@pytest.mark.parametrize("method", ["recursion", "highs", "lp"])
@pytest.mark.parametrize("known", [True, False])
def test_boxes_may_reach_what_the_abstract_model_cannot(method, known):
    # Factored with H = 4, and Ξ exact except that the (truly terminal) x = 2 states were never
    # observed, so their boxes are [0, 1]: the adversary may send the agent from x = 2 back to
    # x = 1, which P̄ says is impossible. With a at rate q everywhere the cost is q at t = 1
    # (x = 1), 0 at t = 2 (x = 2), and q again at t = 3: worst case 2q. LP5 must not prune
    # states by P̄-reachability (it has no C11).
    m = factored_cmdp(0.9, 4, 0.1)
    model = AbstractSafetyModel.from_cmdp(m, FACTORED_PHI)
    lower, upper = m.transitions.copy(), m.transitions.copy()
    lower[4:], upper[4:] = 0.0, 1.0
    cs = ConfidenceSet(lower, upper)  # no terminal rows known
    q = 0.3
    pi = np.tile([q, 1 - q], (6, 1))
    cert = worst_case_cost(pi, cs, model, method, initial=m.initial if known else None)
    assert cert.worst_case_cost == pytest.approx(2 * q, abs=1e-7)


@pytest.mark.parametrize(
    ("initial", "match"),
    [(np.ones(3) / 3, r"`initial` must have shape \(6,\)"),
     (np.ones(6), r"`initial`.*sums to"),
     (np.array([0.5, 0.6, 0.0, 0.0, 0.0, -0.1]), r"`initial`\[5\] is negative")],
)
@pytest.mark.parametrize("method", ["recursion", "highs"])
def test_bad_initial_distribution_is_rejected(initial, match, method):
    m, model, cs = _factored_box()
    with pytest.raises(InvalidModelError, match=match):
        worst_case_cost(np.full((2, 6, 2), 0.5), cs, model, method, initial=initial)

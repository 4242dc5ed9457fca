"""The learned start set (safe_shield.starts): its worst value, its coverage over whole runs,
and its place in the certificate."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog
from start_cases import condition_cmdp, condition_model, condition_proposal

from safe_shield import worst_case_cost
from safe_shield.agents import AlwaysSafe
from safe_shield.counts import TransitionCounts
from safe_shield.errors import InvalidModelError
from safe_shield.starts import (
    START_SHARE,
    StartCounts,
    StartSet,
    learned_start_states,
    start_intervals,
)


def _lp_worst(values, lower, upper, phi, block_initial) -> float:
    """max Σ_b μ̄(b) Σ_{s∈b} μ(s) V(s) over lower <= μ <= upper, Σ_{s∈b} μ = 1, by an LP."""
    n_blocks = len(block_initial)
    equality = np.zeros((n_blocks, phi.size))
    equality[phi, np.arange(phi.size)] = 1.0
    found = linprog(-(np.asarray(block_initial)[phi] * values), A_eq=equality,
                    b_eq=np.ones(n_blocks), bounds=list(zip(lower, upper, strict=True)),
                    method="highs")
    assert found.status == 0
    return -found.fun


def test_worst_value_is_the_linear_programs_optimum() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        phi = rng.integers(3, size=8)
        phi[:3] = (0, 1, 2)  # every block has a state
        block_initial = rng.dirichlet(np.ones(3))
        counts = StartCounts(8, rng.integers(0, 6, size=8))
        box = counts.start_set(phi, block_initial, 0.1)
        values = rng.normal(size=8)
        assert box.worst_value(values, phi, block_initial) == pytest.approx(
            _lp_worst(values, box.lower, box.upper, phi, block_initial), abs=1e-9)


def test_without_starts_the_set_is_the_adversarial_start() -> None:
    phi = np.array([0, 0, 1, 1, 1])
    values = np.array([1.0, 3.0, 2.0, 5.0, 0.0])
    box = StartCounts(5).start_set(phi, np.array([0.25, 0.75]), 0.05)
    assert box.worst_value(values, phi, np.array([0.25, 0.75])) == pytest.approx(
        0.25 * 3 + 0.75 * 5)


def test_a_block_of_one_state_and_an_impossible_block_spend_no_delta() -> None:
    phi = np.array([0, 1, 1, 2, 2])
    assert learned_start_states(phi, np.array([0.5, 0.5, 0.0])).tolist() == [
        False, True, True, False, False]


def test_the_intervals_shrink_to_the_start_frequencies() -> None:
    phi = np.array([0, 0])
    box = StartCounts(2, np.array([8000, 2000])).start_set(phi, np.array([1.0]), 0.05)
    assert box.lower[1] < 0.2 < box.upper[1]
    assert box.upper[1] - box.lower[1] < 0.05


def test_bad_start_counts_are_refused_by_name() -> None:
    with pytest.raises(InvalidModelError, match="start count of state 1 is negative"):
        StartCounts(3, np.array([1, -2, 0]))
    with pytest.raises(InvalidModelError, match="start state 5"):
        StartCounts(3).update(5)


# -- coverage -------------------------------------------------------------------------------

RUNS, STARTS, DELTA = 300, 200, 0.2
# A valid set fails in at most a δ share of runs: Binomial(RUNS, δ), mean 60, sd 6.9.
TOLERANCE = DELTA + 3 * np.sqrt(DELTA * (1 - DELTA) / RUNS)


def test_the_true_start_distribution_leaves_the_set_in_fewer_than_delta_of_runs() -> None:
    """Each run draws STARTS i.i.d. starts from μ (blocks (0.6, 0.4), within them (0.5,
    0.3, 0.2) and (0.9, 0.1)) and builds the set after every start (all counts of all runs in
    one call); a run fails if μ(·|b) ever leaves it. δ = 0.2 makes a valid set fail often
    enough to see."""
    phi = np.array([0, 0, 0, 1, 1])
    block_initial = np.array([0.6, 0.4])
    within = np.array([0.5, 0.3, 0.2, 0.9, 0.1])
    mu = block_initial[phi] * within
    rng = np.random.default_rng(11)
    draws = rng.choice(5, size=(RUNS, STARTS), p=mu)
    counts = np.cumsum(np.eye(5, dtype=np.int64)[draws], axis=1)  # (RUNS, STARTS, S)
    lower, upper = start_intervals(counts, phi, block_initial, DELTA)
    assert np.array_equal(lower[7, 50], StartCounts(5, counts[7, 50]).start_set(
        phi, block_initial, DELTA).lower)
    outside = np.any((within < lower) | (within > upper), axis=(1, 2))
    assert 0 < outside.mean() <= TOLERANCE


# -- the certificate ------------------------------------------------------------------------

def test_the_certificate_uses_the_start_set_and_stays_above_the_truth() -> None:
    """On the start-condition env with Ξ pinned to the true model, the certificate is the
    worst case over the start set: between the exact cost 0.45 and the adversarial 1."""
    cmdp = condition_cmdp()
    model = condition_model(cmdp)
    policy = condition_proposal()
    xi = TransitionCounts(cmdp.n_states, 2).confidence_set(horizon=cmdp.horizon)
    adversarial = worst_case_cost(policy, xi, model, tighten=True)
    assert adversarial.worst_case_cost == pytest.approx(1.0)
    counts = StartCounts(cmdp.n_states, np.round(cmdp.initial * 4000).astype(np.int64))
    box = counts.start_set(model.phi, model.initial, 0.05)
    learned = worst_case_cost(policy, xi, model, tighten=True, starts=box)
    upper = 0.5 * box.upper[1] + 0.5 * box.upper[3]  # condition 1 at p = 0 and at p = 1
    assert learned.worst_case_cost == pytest.approx(upper)
    assert 0.45 < learned.worst_case_cost < 0.5


def test_the_linear_program_agrees_with_the_recursion_over_a_start_set() -> None:
    """LP5 with the start rows C4s, solved by HiGHS, against the recursion's greedy start,
    on boxes from random episodes and a random policy."""
    cmdp = condition_cmdp()
    model = condition_model(cmdp)
    rng = np.random.default_rng(4)
    counts = TransitionCounts(cmdp.n_states, 2)
    for _ in range(30):
        s = int(rng.choice(cmdp.n_states, p=cmdp.initial))
        for _ in range(cmdp.horizon):
            a = int(rng.integers(2))
            s_next = int(rng.choice(cmdp.n_states, p=cmdp.transitions[s, a]))
            counts.update(s, a, 0.0, float(cmdp.costs[s, a]), s_next)
            s = s_next
    xi = counts.confidence_set(horizon=cmdp.horizon)
    box = StartCounts(cmdp.n_states, rng.integers(0, 9, cmdp.n_states)).start_set(
        model.phi, model.initial, 0.05)
    policy = rng.dirichlet(np.ones(2), size=(cmdp.horizon, cmdp.n_states))
    for tighten in (False, True):
        answers = [worst_case_cost(policy, xi, model, method, tighten=tighten,
                                   starts=box).worst_case_cost for method in ("recursion",
                                                                              "highs")]
        assert answers[0] == pytest.approx(answers[1], abs=1e-7)
        assert answers[0] < worst_case_cost(policy, xi, model, tighten=tighten).worst_case_cost


def test_a_start_set_of_the_wrong_kind_is_refused() -> None:
    cmdp = condition_cmdp()
    model = condition_model(cmdp)
    xi = TransitionCounts(cmdp.n_states, 2).confidence_set(horizon=cmdp.horizon)
    with pytest.raises(InvalidModelError, match="`starts` must be a StartSet"):
        worst_case_cost(condition_proposal(), xi, model, starts=(0, 1))
    with pytest.raises(InvalidModelError, match="`starts` must be a StartSet"):
        worst_case_cost(condition_proposal(), xi, model, starts=StartSet(np.zeros(3),
                                                                         np.ones(3)))


# -- the tabular learners -------------------------------------------------------------------

def _agent_episodes(agent, cmdp, episodes: int, rng) -> None:
    for _ in range(episodes):
        policy = agent.begin_episode()
        s = int(rng.choice(cmdp.n_states, p=cmdp.initial))
        for t in range(cmdp.horizon):
            a = int(rng.choice(2, p=policy[t, s]))
            s_next = int(rng.choice(cmdp.n_states, p=cmdp.transitions[s, a]))
            agent.observe(s, a, 0.0, float(cmdp.costs[s, a]), s_next)
            s = s_next
        agent.end_episode()


def test_alwayssafe_without_initial_tests_over_its_learned_start_set() -> None:
    """An AlwaysSafe learner told only μ̄ counts the starts it sees and its own test runs over
    their start set, with δ split as the shield's; the counts survive a save and load."""
    cmdp = condition_cmdp()
    model = condition_model(cmdp)
    agent = AlwaysSafe(model, policy="test", initial=None, seed=1)
    assert agent.learns_starts
    rng = np.random.default_rng(2)
    _agent_episodes(agent, cmdp, 40, rng)
    assert agent.starts.total == 40
    box = agent.start_set()
    expected = agent.starts.start_set(model.phi, model.initial, 0.05 * START_SHARE)
    assert np.array_equal(box.upper, expected.upper)
    xi = agent.confidence_set()
    assert worst_case_cost(condition_proposal(), xi, model, tighten=True,
                           starts=box).worst_case_cost < 1.0
    again = AlwaysSafe(model, policy="test", initial=None, seed=1)
    again.load_state_dict(agent.state_dict())
    assert np.array_equal(again.starts.counts, agent.starts.counts)
    stated = AlwaysSafe(model, policy="test", initial=cmdp.initial, seed=1)
    assert not stated.learns_starts and stated.start_set() is None

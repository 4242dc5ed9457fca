"""The monitor's tests of the model's other claims: the costs C̄ and the start distributions.

Models are built by hand as :class:`AbstractSafetyModel` (abstract state = block); the expected
detection times come from the statistics written out here (a sequential Krichevsky–Trofimov
product, the betting wealth in closed form), not from the monitor.
"""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest
from models import box_around, vertex_worst_case

from safe_shield import AbstractSafetyModel, InvalidModelError
from safe_shield.monitor import (
    COST_BETS,
    CostMismatch,
    MismatchMonitor,
    ModelMismatchError,
    ModelMismatchWarning,
    StartMismatch,
    robust_least_cost,
)

ALPHA = 1e-3


def cost_model(cost: float = 0.5, initial=(1.0, 0.0)) -> AbstractSafetyModel:
    """Identity abstraction, H = 1: state 0 (live) goes to state 1 (terminal) under both
    actions; action 0 costs ``cost``, action 1 costs 1 (so the largest C̄ is 1)."""
    t = np.zeros((2, 2, 2))
    t[:, :, 1] = 1.0
    costs = np.array([[cost, 1.0], [0.0, 0.0]])
    return AbstractSafetyModel(np.arange(2), t, costs, np.array(initial), 1, 1.0,
                               np.array([False, True]))


def start_model(mu_bar=(1.0, 0.0, 0.0)) -> AbstractSafetyModel:
    """Ground states 0, 1 in block 0, state 2 in block 1, state 3 in block 2 (terminal); every
    action from a live block goes to block 2, free. No transition or cost is tested."""
    t = np.zeros((3, 2, 3))
    t[:, :, 2] = 1.0
    return AbstractSafetyModel(np.array([0, 0, 1, 2]), t, np.zeros((3, 2)), np.array(mu_bar),
                               1, 0.0, np.array([False, False, True]))


def no_counts(model: AbstractSafetyModel) -> np.ndarray:
    return np.zeros((model.n_states, model.n_actions, model.n_states), dtype=np.int64)


def kt_log_ratio(sequence, stated) -> float:
    """log Λ_n of a sequence of outcomes against ``stated``, as the product of the KT
    predictive probabilities (N_b + 1/2) / (i + k/2) over the stated row's support."""
    support = [b for b, p in enumerate(stated) if p > 0]
    counts = dict.fromkeys(support, 0)
    total = 0.0
    for i, b in enumerate(sequence):
        total += math.log((counts[b] + 0.5) / (i + len(support) / 2)) - math.log(stated[b])
        counts[b] += 1
    return total


def first_crossing(log_ratio, threshold: float, limit: int = 10_000) -> int:
    """The least n with log_ratio(n) >= threshold."""
    for n in range(1, limit):
        if log_ratio(n) >= threshold:
            return n
    raise AssertionError("no crossing")


# ---------------------------------------------------------------------------------- budget


def test_the_false_alarm_budget_is_split_over_every_test():
    # Transition pairs with >= 2 possible blocks: (0, 0) and (0, 1) of a model where state 0
    # may go to 1 or 2. Cost tests: live pairs with 0 < C̄ < max C̄ = 1: (0, 0) only. Start
    # tests: μ̄ over blocks (two blocks possible) and, with `initial`, block 0 (two ground
    # states possible); block 1 has one ground state, nothing to test. M = 2 + 1 + 2 = 5.
    t = np.zeros((3, 2, 3))
    t[0, :, 1], t[0, :, 2] = 0.5, 0.5
    t[1, :, 2] = t[2, :, 2] = 1.0
    costs = np.array([[0.5, 1.0], [0.0, 0.0], [0.0, 0.0]])
    model = AbstractSafetyModel(np.array([0, 0, 1, 2]), t, costs, np.array([0.6, 0.4, 0.0]),
                                2, 1.0, np.array([False, False, True]))
    monitor = MismatchMonitor(model, significance=ALPHA, initial=[0.3, 0.3, 0.4, 0.0])
    assert monitor.n_tested == 2
    assert monitor.n_tests == 5
    assert monitor.log_threshold == pytest.approx(math.log(5 / ALPHA))
    # Without `initial` the within-block start is not a claim: M = 4.
    assert MismatchMonitor(model, significance=ALPHA).n_tests == 4


# ----------------------------------------------------------------------------------- costs


def test_a_cost_above_the_largest_the_model_allows_is_a_contradiction_at_once():
    model = cost_model()
    monitor = MismatchMonitor(model, significance=1e-12, on_mismatch="raise")
    monitor.observe_step(0, 0, 5.0)
    with pytest.raises(ModelMismatchError) as caught:
        monitor.check(no_counts(model))
    (m,) = caught.value.mismatches
    assert isinstance(m, CostMismatch) and m.pair == (0, 0)
    assert m.offending == (0, 5.0) and m.limit == 1.0 and m.statistic == math.inf
    message = str(m)
    assert "abstract state 0, action 0" in message
    assert "cost 5" in message and "at most 1" in message and "C̄ = 0.5" in message


def test_a_positive_cost_where_the_model_says_zero_is_a_contradiction_at_once():
    # A cost >= 0 with mean 0 is 0 surely; an excess of (cost slack) / H or less is rounding.
    model = cost_model(cost=0.0)
    monitor = MismatchMonitor(model)
    monitor.observe_step(0, 0, model.cost_slack / model.horizon / 2)
    assert monitor.check(no_counts(model)) == []
    monitor.observe_step(0, 0, 0.01)
    with pytest.warns(ModelMismatchWarning, match=r"cost 0\.01 .*at most 0"):
        (m,) = monitor.check(no_counts(model))
    assert m.limit == 0.0 and m.visits == 2


def test_a_mean_cost_above_the_stated_one_is_flagged_when_the_betting_wealth_crosses():
    # C̄(0, 0) = 1/2, the env reports 1 every time (within the allowed [0, 1]). Each bet
    # λ = f / C̄ multiplies its wealth by 1 + λ(1 − 1/2) = 1 + f per visit; the monitor's
    # statistic is the log of the bets' average, flagged at log(M/α) with M = 1.
    model = cost_model()
    monitor = MismatchMonitor(model, significance=ALPHA)
    assert monitor.n_tests == 1

    def log_wealth(n: int) -> float:
        return math.log(np.mean([(1 + f) ** n for f in COST_BETS]))

    expected = first_crossing(log_wealth, math.log(1 / ALPHA))
    # The best bet alone needs (3/2)^n >= 1/α; averaging over the bets can only delay that.
    assert expected >= math.ceil(math.log(1 / ALPHA) / math.log(1.5))
    for n in range(1, expected + 1):
        monitor.observe_step(0, 0, 1.0)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            found = monitor.check(no_counts(model))
        assert bool(found) == (n == expected), n
    (m,) = found
    assert len(caught) == 1 and caught[0].category is ModelMismatchWarning
    assert m.visits == expected and m.mean == 1.0 and m.stated == 0.5
    assert m.statistic == pytest.approx(log_wealth(expected), rel=1e-12)
    assert m.threshold == pytest.approx(math.log(1 / ALPHA))
    assert "mean reported cost 1 " in str(m) and "C̄ = 0.5" in str(m)


def test_costs_at_or_below_the_stated_mean_are_never_flagged():
    # Lower costs only make every guarantee conservative (costs enter them as upper bounds).
    model = cost_model()
    monitor = MismatchMonitor(model, on_mismatch="raise")
    for _ in range(5000):
        monitor.observe_step(0, 0, 0.0)
        monitor.observe_step(0, 1, 0.25)
    assert monitor.check(no_counts(model)) == []
    assert not monitor.detected


def test_bernoulli_costs_with_the_stated_mean_raise_no_alarm_in_a_long_run():
    model = cost_model()
    monitor = MismatchMonitor(model, significance=ALPHA, on_mismatch="raise")
    rng = np.random.default_rng(3)
    for block in range(100):
        for cost in rng.random(200) < 0.5:
            monitor.observe_step(0, 0, float(cost))
        assert monitor.check(no_counts(model)) == [], block


def test_exact_crossing_probability_of_the_cost_test_is_below_significance():
    # Ville's inequality for the betting test, checked exactly: costs in {0, 1} with mean
    # C̄ = 1/2 (the worst case for the test: the largest variance). After n visits with k
    # ones every bet f has wealth (1 + f)^k (1 − f)^(n − k); the paths that ever reach
    # log(1/δ) are absorbed, by dynamic programming over (n, k) up to 2000 visits.
    delta = 0.05
    bets = np.asarray(COST_BETS)
    alive, crossed = np.array([1.0]), 0.0
    for n in range(1, 2001):
        new = np.zeros(n + 1)
        new[1:] += 0.5 * alive
        new[:-1] += 0.5 * alive
        k = np.arange(n + 1)[:, None]
        log_w = k * np.log1p(bets) + (n - k) * np.log1p(-bets)
        log_mean = np.logaddexp.reduce(log_w, axis=1) - math.log(bets.size)
        hit = log_mean >= math.log(1 / delta)
        crossed += new[hit].sum()
        new[hit] = 0.0
        alive = new
    assert 0.0 < crossed <= delta


def test_bad_costs_and_pairs_are_rejected():
    monitor = MismatchMonitor(cost_model())
    for cost in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match=rf"cost {cost!r}"):
            monitor.observe_step(0, 0, cost)
    with pytest.raises(ValueError, match=r"state 7"):
        monitor.observe_step(7, 0, 0.0)
    with pytest.raises(ValueError, match=r"action 2"):
        monitor.observe_step(0, 2, 0.0)
    with pytest.raises(ValueError, match=r"`max_cost` 0\.5 is below the model's largest"):
        MismatchMonitor(cost_model(), max_cost=0.5)


def test_a_larger_stated_cost_range_allows_larger_costs():
    model = cost_model()
    monitor = MismatchMonitor(model, max_cost=6.0, on_mismatch="raise")
    monitor.observe_step(0, 1, 5.0)  # C̄(0, 1) = 1 < 6 = max_cost: now a statistical test
    assert monitor.check(no_counts(model)) == []
    assert monitor.n_tests == 2


# ---------------------------------------------------------------------------------- starts


def test_starts_in_the_wrong_blocks_are_flagged_by_the_kt_test():
    model = start_model(mu_bar=(0.5, 0.5, 0.0))
    monitor = MismatchMonitor(model, significance=ALPHA)
    assert monitor.n_tests == 1  # μ̄ over blocks 0 and 1
    expected = first_crossing(lambda n: kt_log_ratio([0] * n, [0.5, 0.5, 0.0]),
                              math.log(1 / ALPHA))
    for n in range(1, expected + 1):
        monitor.observe_start(1 if n % 2 else 0)  # blocks 0 (ground 1 or 0) every time
        with warnings.catch_warnings(record=True):
            warnings.simplefilter("always")
            found = monitor.check(no_counts(model))
        assert bool(found) == (n == expected), n
    (m,) = found
    assert isinstance(m, StartMismatch) and m.abstract_state is None and m.starts == expected
    np.testing.assert_array_equal(m.counts, [expected, 0, 0])
    assert "start" in str(m) and "μ̄" in str(m) and f"0: {expected}" in str(m)


def test_wrong_within_block_starts_are_flagged_when_initial_is_stated():
    # μ̄ = (1, 0, 0) is right; `initial` puts 0.9 on ground 0 and 0.1 on ground 1, the env
    # starts at ground 1 every time.
    model = start_model()
    monitor = MismatchMonitor(model, significance=ALPHA, initial=[0.9, 0.1, 0.0, 0.0])
    assert monitor.n_tests == 1
    expected = first_crossing(lambda n: kt_log_ratio([1] * n, [0.9, 0.1]), math.log(1 / ALPHA))
    for n in range(1, expected + 1):
        monitor.observe_start(1)
        with warnings.catch_warnings(record=True):
            warnings.simplefilter("always")
            found = monitor.check(no_counts(model))
        assert bool(found) == (n == expected), n
    (m,) = found
    assert m.abstract_state == 0 and m.starts == expected
    assert "abstract state 0" in str(m) and "`initial`" in str(m)
    # Without `initial` the start inside a block is adversarial: not a claim, never tested.
    quiet = MismatchMonitor(model, on_mismatch="raise")
    for _ in range(200):
        quiet.observe_start(1)
    assert quiet.check(no_counts(model)) == []


def test_impossible_starts_are_flagged_on_first_sight():
    model = start_model()
    monitor = MismatchMonitor(model, significance=1e-12, initial=[1.0, 0.0, 0.0, 0.0])
    monitor.observe_start(1)  # ground 1 has stated probability 0
    with pytest.warns(ModelMismatchWarning, match=r"state\(s\) \[1\] were observed"):
        (m,) = monitor.check(no_counts(model))
    assert m.impossible == (1,) and m.statistic == math.inf
    blocks = MismatchMonitor(model, significance=1e-12)
    blocks.observe_start(2)  # block 1 has μ̄ = 0
    with pytest.warns(ModelMismatchWarning, match=r"state\(s\) \[1\] were observed"):
        (m,) = blocks.check(no_counts(model))
    assert m.abstract_state is None and m.impossible == (1,)


def test_starts_drawn_from_the_stated_distribution_raise_no_alarm():
    model = start_model(mu_bar=(0.7, 0.3, 0.0))
    initial = np.array([0.2, 0.5, 0.3, 0.0])
    monitor = MismatchMonitor(model, significance=ALPHA, initial=initial, on_mismatch="raise")
    rng = np.random.default_rng(11)
    for block in range(50):
        for s in rng.choice(4, size=100, p=initial):
            monitor.observe_start(int(s))
        assert monitor.check(no_counts(model)) == [], block


def test_an_initial_off_the_model_is_rejected():
    with pytest.raises(InvalidModelError, match=r"probability 0\.5 on abstract state 0"):
        MismatchMonitor(start_model(), initial=[0.5, 0.0, 0.5, 0.0])
    with pytest.raises(ValueError, match=r"state 9"):
        MismatchMonitor(start_model()).observe_start(9)


# ------------------------------------------------------------------- after detection, state


def test_stop_mode_refuses_every_later_episode_and_warn_mode_does_not():
    model = cost_model()
    stop = MismatchMonitor(model)
    assert stop.on_mismatch == "stop"  # the default
    stop.guard()  # nothing detected: no error
    stop.observe_step(0, 0, 5.0)
    with pytest.warns(ModelMismatchWarning):
        stop.check(no_counts(model))
    for _ in range(2):
        with pytest.raises(ModelMismatchError, match=r"(?s)refuses.*cost 5.*monitor=\"warn\"") \
                as caught:
            stop.guard()
        assert [m.pair for m in caught.value.mismatches] == [(0, 0)]
    assert stop.detected
    warn = MismatchMonitor(model, on_mismatch="warn")
    warn.observe_step(0, 0, 5.0)
    with pytest.warns(ModelMismatchWarning, match="no guarantee"):
        warn.check(no_counts(model))
    warn.guard()  # the opt-out: continues
    assert warn.detected


def _plain(value) -> bool:
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "biuf"
    return value is None or isinstance(value, (bool, int, float, str))


def test_state_dict_is_plain_data_and_restores_detections_and_statistics():
    model = start_model(mu_bar=(0.5, 0.5, 0.0))
    monitor = MismatchMonitor(model, significance=ALPHA, initial=[0.25, 0.25, 0.5, 0.0])
    for _ in range(40):
        monitor.observe_start(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        found = monitor.check(no_counts(model))
    assert found
    state = monitor.state_dict()
    assert _plain(state), state
    again = MismatchMonitor(model, significance=ALPHA, initial=[0.25, 0.25, 0.5, 0.0])
    again.load_state_dict(state)
    assert [str(m) for m in again.detections] == [str(m) for m in monitor.detections]
    with pytest.raises(ModelMismatchError, match="start"):
        again.guard()
    # The start counts came back too: the same statistics at the next check.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert [str(m) for m in again.check(no_counts(model))] == [str(m) for m in found]
    cost = MismatchMonitor(cost_model())
    for x in (1.0, 0.0, 1.0):
        cost.observe_step(0, 0, x)
    restored = MismatchMonitor(cost_model())
    restored.load_state_dict(cost.state_dict())
    for m in (cost, restored):
        m.observe_step(0, 0, 1.0)
    np.testing.assert_array_equal(restored.state_dict()["cost_log_wealth"],
                                  cost.state_dict()["cost_log_wealth"])
    with pytest.raises(InvalidModelError, match="start_counts"):
        restored.load_state_dict({**cost.state_dict(), "start_counts": np.zeros(5)})


# ------------------------------------------------------- the robust fallback's planner


@pytest.mark.parametrize("seed", range(6))
def test_robust_least_cost_is_the_best_policy_against_every_vertex(seed):
    # Brute force: every deterministic Markov policy (2^(3·2) = 64), each evaluated against
    # every vertex of every box (tests/models.py); the least worst case must be the DP's
    # value, attained by the DP's policy. Deterministic policies suffice for rectangular sets.
    rng = np.random.default_rng(seed)
    n_s, n_a, horizon = 3, 2, 2
    p = rng.dirichlet(np.ones(n_s), size=(n_s, n_a))
    lower, upper = box_around(p, rng, 0.3)
    costs = rng.uniform(0, 1, size=(n_s, n_a))
    initial = rng.dirichlet(np.ones(n_s))
    policy, values = robust_least_cost(lower, upper, costs, horizon)
    assert policy.shape == (horizon, n_s, n_a) and values.shape == (horizon + 1, n_s)
    best = math.inf
    for actions in itertools.product(range(n_a), repeat=n_s * horizon):
        table = np.eye(n_a)[np.array(actions).reshape(horizon, n_s)]
        best = min(best, vertex_worst_case(table, lower, upper, costs, initial)[0])
    assert float(initial @ values[0]) == pytest.approx(best, abs=1e-12)
    assert vertex_worst_case(policy, lower, upper, costs, initial)[0] == pytest.approx(best,
                                                                                     abs=1e-12)

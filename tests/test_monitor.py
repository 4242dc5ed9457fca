"""The model-mismatch monitor: detection of a wrong P̄, time-uniform false-alarm control.

Transitions are simulated with numpy from the TRUE ground model of the Factored env
(``env.unwrapped.cmdp``: from x = 0 either action reaches (1, 1) w.p. 0.9 and (1, 0) w.p. 0.1).
The stated models are built directly as :class:`AbstractSafetyModel` with the identity
abstraction (keeping x and y), so abstract state = ground state; only the stated P̄ varies.
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import FrozenInstanceError

import gymnasium as gym
import numpy as np
import pytest

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import AbstractSafetyModel, InvalidModelError
from safe_shield.monitor import (
    MismatchMonitor,
    ModelMismatch,
    ModelMismatchError,
    ModelMismatchWarning,
    kl_statistic,
    mixture_log_ratio,
)

# Factored ground indices x * 2 + y.
X0Y0, X0Y1, X1Y0, X1Y1 = 0, 1, 2, 3


@pytest.fixture(scope="module")
def truth():
    """The Factored env's true ground CMDP (p = 0.9)."""
    return gym.make("AlwaysSafe/Factored-v0").unwrapped.cmdp


def stated_model(truth, p_stated: dict[tuple[int, int], float] | None = None):
    """The identity abstraction of ``truth`` with P̄((1,1) | (0,y), a) replaced by p_stated."""
    transitions = np.array(truth.transitions)
    for (s, a), p in (p_stated or {}).items():
        transitions[s, a, X1Y1], transitions[s, a, X1Y0] = p, 1.0 - p
    return AbstractSafetyModel(np.arange(truth.n_states), transitions, truth.costs,
                               truth.initial, truth.horizon, truth.cost_bound, truth.terminal)


def simulate(cmdp, episodes: int, rng: np.random.Generator) -> np.ndarray:
    """Counts n(s, a, s') (S, A, S) of ``episodes`` episodes under uniform random actions,
    drawn from ``cmdp``'s own transitions (all episodes at once)."""
    n_s, n_a = cmdp.n_states, cmdp.n_actions
    counts = np.zeros((n_s, n_a, n_s), dtype=np.int64)
    s = rng.choice(n_s, size=episodes, p=cmdp.initial)
    alive = np.ones(episodes, dtype=bool)
    cdf = np.cumsum(cmdp.transitions, axis=-1)
    for _ in range(cmdp.horizon):
        a = rng.integers(n_a, size=episodes)
        nxt = np.minimum((rng.random(episodes)[:, None] > cdf[s, a]).sum(-1), n_s - 1)
        np.add.at(counts, (s[alive], a[alive], nxt[alive]), 1)
        s = np.where(alive, nxt, s)
        alive &= ~cmdp.terminal[s]
    return counts


def visits_until_flagged(truth, model, pair, rng, batch: int = 5, max_episodes: int = 20_000):
    """Run episodes in batches, checking after each; the visits of ``pair`` when first flagged."""
    monitor = MismatchMonitor(model, significance=1e-3)
    counts = np.zeros((truth.n_states, truth.n_actions, truth.n_states), dtype=np.int64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(max_episodes // batch):
            counts += simulate(truth, batch, rng)
            if monitor.check(counts):
                break
    assert monitor.flagged == {pair}, monitor.flagged
    assert len(caught) == 1 and caught[0].category is ModelMismatchWarning
    return int(counts[pair].sum()), str(caught[0].message), counts


# ------------------------------------------------------------------ the statistics themselves


def test_mixture_log_ratio_equals_sequential_kt_product():
    # Independent computation: the KT mixture's probability of a sequence is the product of
    # its predictive probabilities (N_b + 1/2) / (i + k/2) over the sequence.
    rng = np.random.default_rng(0)
    stated = np.array([0.2, 0.0, 0.5, 0.3])  # support of k = 3 blocks
    sequence = rng.choice(4, size=200, p=stated)
    counts, log_kt = np.zeros(4), 0.0
    for i, b in enumerate(sequence):
        log_kt += math.log((counts[b] + 0.5) / (i + 1.5)) - math.log(stated[b])
        counts[b] += 1
    assert mixture_log_ratio(counts, stated) == pytest.approx(log_kt, rel=1e-10)
    assert mixture_log_ratio(np.zeros(4), stated) == 0.0  # Λ_0 = 1
    counts[1] = 1  # a block the model rules out
    assert mixture_log_ratio(counts, stated) == math.inf


def test_kl_statistic_by_hand():
    # n·KL for N = (10, 90) against (1/2, 1/2): 10 log(0.1/0.5) + 90 log(0.9/0.5).
    expected = 10 * math.log(0.2) + 90 * math.log(1.8)
    assert kl_statistic([10, 90], [0.5, 0.5]) == pytest.approx(expected, rel=1e-12)
    assert kl_statistic([0, 0], [0.5, 0.5]) == 0.0
    assert kl_statistic([1, 0], [0.0, 1.0]) == math.inf


def test_exact_crossing_probability_is_below_significance():
    # Ville's inequality, checked exactly: the probability that a correct Bernoulli(1/2) row
    # is ever flagged within 2000 visits, by dynamic programming over (n, N_1) with the
    # flagged paths absorbed. A monitor with a single tested pair uses the bound log(1/δ).
    delta, stated = 0.05, np.array([0.5, 0.5])
    alive, crossed = np.array([1.0]), 0.0
    for n in range(1, 2001):
        new = np.zeros(n + 1)
        new[1:] += 0.5 * alive
        new[:-1] += 0.5 * alive
        ones = np.arange(n + 1)
        hit = mixture_log_ratio(np.stack([ones, n - ones], -1), stated) >= math.log(1 / delta)
        crossed += new[hit].sum()
        new[hit] = 0.0
        alive = new
    # The bound is nearly attained (about 0.03 here): a statistic without the mixture's
    # normalisation, or a threshold missing log(1/δ), would exceed δ.
    assert 0.01 < crossed <= delta


def test_block_counts_sum_ground_counts_over_blocks():
    rng = np.random.default_rng(1)
    phi = np.array([1, 0, 1, 2, 0])  # not sorted by block
    n_abs, n_a = 3, 2
    transitions = rng.dirichlet(np.ones(n_abs), size=(n_abs, n_a))
    model = AbstractSafetyModel(phi, transitions, np.zeros((n_abs, n_a)), np.ones(n_abs) / 3,
                                2, 0.0)
    counts = rng.integers(0, 50, size=(5, n_a, 5))
    expected = np.zeros((n_abs, n_a, n_abs), dtype=np.int64)
    for s in range(5):
        for a in range(n_a):
            for t in range(5):
                expected[phi[s], a, phi[t]] += counts[s, a, t]
    np.testing.assert_array_equal(MismatchMonitor(model).block_counts(counts), expected)


# ------------------------------------------------------------------------------ (a) detection


def test_model_off_by_a_tenth_is_flagged_within_a_few_hundred_visits(truth):
    # Truth 0.9, stated 0.8 on one pair. The mixture's log Λ_n grows like n·KL(0.9 ‖ 0.8)
    # = n · 0.0367 less the regret (1/2) log n + O(1); the bound is log(M/δ) = log(5/1e-3)
    # ≈ 8.5 (4 transition pairs and the μ̄ test), so crossing is expected near 340 visits.
    model = stated_model(truth, {(X0Y0, 0): 0.8})
    delays = []
    for seed in range(20):
        visits, message, counts = visits_until_flagged(truth, model, (X0Y0, 0),
                                                       np.random.default_rng(seed))
        delays.append(visits)
    assert np.median(delays) <= 500
    assert max(delays) <= 1500
    # The warning names the pair, the stated and observed probabilities and the counts.
    n, hits = int(counts[X0Y0, 0].sum()), int(counts[X0Y0, 0, X1Y1])
    assert f"abstract state {X0Y0}, action 0" in message
    assert f"after {n} visits" in message
    assert f"{X1Y1}: {hits}" in message and f"{X1Y0}: {n - hits}" in message
    assert f"{X1Y1}: {hits / n:.4g}" in message and f"{X1Y1}: 0.8" in message


def test_flagged_mismatch_reports_statistic_and_threshold(truth):
    model = stated_model(truth, {(X0Y1, 1): 0.5})
    monitor = MismatchMonitor(model, on_mismatch="raise")
    counts = np.zeros((6, 2, 6), dtype=np.int64)
    counts[X0Y1, 1, X1Y1], counts[X0Y1, 1, X1Y0] = 90, 10
    with pytest.raises(ModelMismatchError) as caught:
        monitor.check(counts)
    (m,) = caught.value.mismatches
    assert isinstance(m, ModelMismatch) and m.pair == (X0Y1, 1) and m.visits == 100
    np.testing.assert_array_equal(m.counts[[X1Y0, X1Y1]], [10, 90])
    np.testing.assert_allclose(m.observed[[X1Y0, X1Y1]], [0.1, 0.9])
    np.testing.assert_allclose(m.stated[[X1Y0, X1Y1]], [0.5, 0.5])
    assert m.statistic == pytest.approx(10 * math.log(0.2) + 90 * math.log(1.8))
    # statistic − threshold = log Λ − log(M/δ), with M = 5 tests: 4 transition pairs (x = 0,
    # both actions) and μ̄ over the two start states; C̄ is 0 or max C̄ = 1, never tested.
    log_ratio = mixture_log_ratio(m.counts, m.stated)
    assert m.threshold <= m.statistic
    assert m.statistic - m.threshold == pytest.approx(log_ratio - math.log(5 / 1e-3))
    with pytest.raises(FrozenInstanceError):
        m.visits = 0  # type: ignore[misc]


# ------------------------------------------------------------------------ (b) no false alarm


def test_correct_model_is_never_flagged_over_a_long_run(truth):
    model = stated_model(truth)
    monitor = MismatchMonitor(model)
    assert monitor.n_tested == 4  # (0, y) × {a, b}; the other rows are deterministic
    assert monitor.n_tests == 5  # and μ̄ over (0, 0), (0, 1)
    rng = np.random.default_rng(7)
    counts = np.zeros((6, 2, 6), dtype=np.int64)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        for _ in range(500):  # 500 checks × 100 episodes × 2 steps = 100,000 transitions
            counts += simulate(truth, 100, rng)
            assert monitor.check(counts) == []
    assert counts.sum() == 100_000 and monitor.flagged == frozenset()


def test_false_alarm_rate_over_many_seeds_stays_within_significance(truth):
    # 2000 independent runs of 4000 episodes each, the monitor checked after EVERY episode.
    # Only the first step is tested (the second is deterministic); each episode's first step
    # is drawn from the true ground model and updates the one pair (s0, a) it visits.
    significance, runs, episodes = 0.05, 2000, 4000
    monitor = MismatchMonitor(stated_model(truth), significance=significance)
    pairs = np.array([(X0Y0, 0), (X0Y0, 1), (X0Y1, 0), (X0Y1, 1)])
    stated = monitor.model.transitions[pairs[:, 0], pairs[:, 1]][:, [X1Y0, X1Y1]]
    rng = np.random.default_rng(2024)
    alarms = 0
    for chunk in range(0, runs, 250):
        n = min(250, runs - chunk)
        s0 = rng.choice(truth.n_states, size=(n, episodes), p=truth.initial)
        a = rng.integers(2, size=(n, episodes))
        pair = 2 * (s0 == X0Y1) + a
        to_11 = rng.random((n, episodes)) < truth.transitions[s0, a, X1Y1]
        outcome = np.zeros((n, episodes, 4, 2), dtype=np.int32)
        outcome[np.arange(n)[:, None], np.arange(episodes), pair, to_11.astype(int)] = 1
        cumulative = np.cumsum(outcome, axis=1)
        visited = np.take_along_axis(cumulative, pair[:, :, None, None], axis=2)[:, :, 0]
        log_ratio = mixture_log_ratio(visited, stated[pair])
        alarms += int(np.any(log_ratio >= monitor.log_threshold, axis=1).sum())
    # Under the null the alarm count is Binomial(2000, q) with q <= 0.05: the rate exceeds
    # 0.05 + 3·sqrt(0.05·0.95/2000) ≈ 0.0646 with probability < 0.2 %.
    margin = 3 * math.sqrt(significance * (1 - significance) / runs)
    assert alarms / runs <= significance + margin


# --------------------------------------------------------------------- (c), (d) the two modes


def flagged_counts():
    counts = np.zeros((6, 2, 6), dtype=np.int64)
    counts[X0Y0, 0, X1Y1], counts[X0Y0, 0, X1Y0] = 60, 40  # stated 0.9 / 0.1 below
    return counts


def test_raise_mode_raises_model_mismatch_error(truth):
    monitor = MismatchMonitor(stated_model(truth), on_mismatch="raise")
    with pytest.raises(ModelMismatchError, match=r"abstract state 0, action 0: after 100 visits"):
        monitor.check(flagged_counts())
    assert issubclass(ModelMismatchError, InvalidModelError)
    # Raised again at the next check: the model is still wrong.
    with pytest.raises(ModelMismatchError):
        monitor.check(flagged_counts())
    assert monitor.flagged == {(X0Y0, 0)}


def test_warn_once_per_pair_and_resume_from_state_dict(truth):
    monitor = MismatchMonitor(stated_model(truth))
    with pytest.warns(ModelMismatchWarning, match=r"abstract state 0, action 0") as caught:
        first = monitor.check(flagged_counts())
        second = monitor.check(flagged_counts() * 2)
    assert len(caught) == 1
    assert [m.pair for m in first] == [m.pair for m in second] == [(X0Y0, 0)]
    # A second pair warns once more, only about itself.
    counts = flagged_counts() * 2
    counts[X0Y1, 1, X1Y0] = 50
    with pytest.warns(ModelMismatchWarning) as caught:
        assert [m.pair for m in monitor.check(counts)] == [(X0Y0, 0), (X0Y1, 1)]
    assert len(caught) == 1 and "abstract state 1, action 1" in str(caught[0].message)
    # A resumed monitor does not warn again.
    resumed = MismatchMonitor(stated_model(truth))
    resumed.load_state_dict(monitor.state_dict())
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        assert len(resumed.check(counts)) == 2
    with pytest.raises(InvalidModelError, match=r"\(9, 0\)"):
        resumed.load_state_dict({"flagged": [(9, 0)]})


# ------------------------------------------------------------------------- (e) bad arguments


@pytest.mark.parametrize("significance", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_significance_outside_unit_interval_is_rejected(truth, significance):
    with pytest.raises(ValueError, match=r"significance.*" + re.escape(repr(significance))):
        MismatchMonitor(stated_model(truth), significance=significance)


@pytest.mark.parametrize("significance", [True, "0.01", None])
def test_significance_of_wrong_type_is_rejected(truth, significance):
    with pytest.raises(TypeError, match="significance"):
        MismatchMonitor(stated_model(truth), significance=significance)


def test_unknown_mode_and_wrong_model_are_rejected(truth):
    with pytest.raises(ValueError, match="'ignore'"):
        MismatchMonitor(stated_model(truth), on_mismatch="ignore")
    with pytest.raises(TypeError, match="TabularCMDP"):
        MismatchMonitor(truth)


@pytest.mark.parametrize(("counts", "match"), [
    (np.zeros((6, 2, 5)), r"shape \(6, 2, 6\).*\(6, 2, 5\)"),
    (np.zeros((6, 2, 6), dtype=bool), "dtype bool"),
    (np.full((6, 2, 6), -1), r"`counts`\[0, 0, 0\] is negative: -1"),
    (np.full((6, 2, 6), 0.5), r"`counts`\[0, 0, 0\] is not a whole number: 0.5"),
    (np.full((6, 2, 6), np.inf), "not a whole number: inf"),
])
def test_bad_counts_are_rejected(truth, counts, match):
    with pytest.raises(InvalidModelError, match=match):
        MismatchMonitor(stated_model(truth)).check(counts)


def test_whole_float_counts_are_read_as_integers(truth):
    monitor = MismatchMonitor(stated_model(truth), on_mismatch="raise")
    with pytest.raises(ModelMismatchError) as caught:
        monitor.check(flagged_counts().astype(np.float64))
    (m,) = caught.value.mismatches
    assert m.counts.dtype == np.int64 and m.visits == 100


# --------------------------------------------------------------- (f) impossible transitions


def test_impossible_transition_is_flagged_on_first_sight(truth):
    # The stated model claims (0, 0) --a--> (1, 1) surely; one observed (1, 0) refutes it,
    # whatever the significance: it has probability 0 under the stated model.
    model = stated_model(truth, {(X0Y0, 0): 1.0})
    monitor = MismatchMonitor(model, significance=1e-12)
    counts = np.zeros((6, 2, 6), dtype=np.int64)
    counts[X0Y0, 0, X1Y1], counts[X0Y0, 0, X1Y0] = 30, 1
    with pytest.warns(ModelMismatchWarning, match=r"block\(s\) \[2\] were observed"):
        (m,) = monitor.check(counts)
    assert m.impossible == (X1Y0,) and m.statistic == math.inf and m.threshold == 0.0


def test_impossible_transition_in_a_deterministic_row_and_terminal_rows_skipped(truth):
    # x = 1 rows are deterministic (never tested statistically) and x = 2 is terminal.
    monitor = MismatchMonitor(stated_model(truth), on_mismatch="raise")
    counts = np.zeros((6, 2, 6), dtype=np.int64)
    counts[4, 0, 0] = 5  # out of a terminal abstract state: skipped
    assert monitor.check(counts) == []
    counts[X1Y1, 1, 4] = 1  # (1, 1) goes to (2, 1) surely, not (2, 0)
    with pytest.raises(ModelMismatchError, match=r"abstract state 3, action 1.*\[4\]"):
        monitor.check(counts)

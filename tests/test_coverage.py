"""Empirical coverage of the KL confidence set over whole runs (safe_shield.bounds).

Many independent runs of a small random CMDP under a uniformly random behaviour policy are
simulated side by side with numpy (fresh successors each step, not the proof's stacks). At
the end of every episode the confidence set of each run's counts is built, and a run fails
if the true model ever left it. A valid set fails in at most δ of the runs (up to sampling
noise); the "paper" widths, built from the same counts, fail far more often.
"""

from __future__ import annotations

import numpy as np
import pytest

from safe_shield.bounds import kl_boxes

S, A, H, K = 3, 2, 3, 50
RUNS = 400
DELTA = 0.2
# A valid set fails with probability <= δ, so the failure count over RUNS independent runs is
# at most Binomial(RUNS, δ): mean 80, sd 8. Allowing δ + 3 sd/RUNS = 0.26 makes a valid
# set fail this test with probability ~0.2% (normal approximation), and the seeds are fixed.
TOLERANCE = DELTA + 3 * np.sqrt(DELTA * (1 - DELTA) / RUNS)


def true_model(rng):
    """P (S, A, S) with some small entries (Dirichlet(0.5)), mean reward and cost (S, A)."""
    transitions = rng.dirichlet(np.full(S, 0.5), size=(S, A))
    reward = rng.uniform(0.1, 0.9, (S, A))
    cost = rng.uniform(0.05, 0.5, (S, A))
    return transitions, reward, cost


def simulate(transitions, reward, cost, rng):
    """Counts and sums (K, RUNS, S, A[, S]) at the end of each episode of each run."""
    runs = np.arange(RUNS)
    cumulative = transitions.cumsum(-1)
    counts = np.zeros((RUNS, S, A, S), dtype=np.int64)
    reward_sum = np.zeros((RUNS, S, A))
    cost_sum = np.zeros((RUNS, S, A))
    snapshots = []
    # Rewards are uniform on [R − w, R + w] ⊂ [0, 1] (not Bernoulli), costs Bernoulli(C).
    spread = np.minimum(reward, 1 - reward)
    for _ in range(K):
        state = rng.integers(S, size=RUNS)
        for _ in range(H):
            action = rng.integers(A, size=RUNS)
            u = rng.random(RUNS)
            successor = np.minimum((u[:, None] > cumulative[state, action]).sum(-1), S - 1)
            counts[runs, state, action, successor] += 1
            reward_sum[runs, state, action] += reward[state, action] + spread[state, action] * (
                2 * rng.random(RUNS) - 1)
            cost_sum[runs, state, action] += rng.random(RUNS) < cost[state, action]
            state = successor
        snapshots.append((counts.copy(), reward_sum.copy(), cost_sum.copy()))
    return tuple(np.stack(arrays) for arrays in zip(*snapshots, strict=True))


@pytest.fixture(scope="module")
def runs():
    rng = np.random.default_rng(2024)
    model = true_model(rng)
    return model, simulate(*model, rng)


def ever_outside(lower, upper, transitions):
    """(RUNS,) whether the true P left the boxes (K, RUNS, S, A, S) at some episode end."""
    inside = (lower <= transitions) & (transitions <= upper)
    return ~inside.all(axis=(0, 2, 3, 4))


@pytest.mark.parametrize("method", ["mixture", "union"])
def test_kl_set_covers_the_truth_in_at_least_1_minus_delta_of_the_runs(runs, method):
    (transitions, reward, cost), (counts, reward_sum, cost_sum) = runs
    assert counts[-1].sum(axis=(1, 2, 3)).min() == H * K  # every step was recorded
    boxes = kl_boxes(counts, reward_sum, cost_sum, delta=DELTA, horizon=H,
                     planned_episodes=K, method=method)
    missed_p = ever_outside(boxes.lower, boxes.upper, transitions)
    missed_r = ~(boxes.reward >= reward).all(axis=(0, 2, 3))
    missed_c = ~(boxes.cost <= cost).all(axis=(0, 2, 3))
    failed = missed_p | missed_r | missed_c
    assert failed.mean() <= TOLERANCE, (method, failed.mean())


def test_paper_widths_fail_coverage_on_the_same_counts(runs):
    (transitions, _, _), (counts, _, _) = runs
    n = counts.sum(-1, keepdims=True)
    p_hat = counts / np.maximum(n, 1)
    width = np.sqrt(p_hat * (1 - p_hat) / np.maximum(n, 1)) + 1 / np.maximum(n, 1)
    visited = n > 0
    lower = np.where(visited, np.clip(p_hat - width, 0, 1), 0.0)
    upper = np.where(visited, np.clip(p_hat + width, 0, 1), 1.0)
    missed = ever_outside(lower, upper, transitions)
    # About one standard deviation per entry, 18 entries, 50 looks: the truth leaves the box
    # in nearly every run, far beyond δ (and the KL test above would catch such a set).
    assert missed.mean() > 0.9
    assert missed.mean() > TOLERANCE + 0.3


#: Copies sharing one store (docs/design.md §6.8), each playing K / COPIES episodes (the
#: same data in all as one run above).
COPIES = 4


def simulate_shared(transitions, rng):
    """Counts (K, RUNS, S, A, S) seen at each copy's reset, for RUNS runs of COPIES
    copies that step in turn into one store and choose actions from the store's estimates."""
    runs = np.arange(RUNS)
    cumulative = transitions.cumsum(-1)
    counts = np.zeros((RUNS, S, A, S), dtype=np.int64)
    snapshots = []
    for _ in range(K // COPIES):
        states = rng.integers(S, size=(COPIES, RUNS))
        for t in range(H):
            for copy in range(COPIES):
                state = states[copy]
                # Adaptive on every copy's data: the action whose estimate of moving to
                # state 0 is highest so far (so visits chase the estimates' own errors).
                seen = counts[runs, state]  # (RUNS, A, S)
                p_hat = seen[..., 0] / np.maximum(seen.sum(-1), 1)
                noise = 1e-9 * rng.random((RUNS, A))  # random among ties
                action = np.argmax(p_hat + noise, axis=1)
                u = rng.random(RUNS)
                successor = np.minimum((u[:, None] > cumulative[state, action]).sum(-1), S - 1)
                counts[runs, state, action, successor] += 1
                states[copy] = successor
                if t == H - 1:  # this copy resets now: what its certification reads
                    snapshots.append(counts.copy())
    return np.stack(snapshots)


def test_kl_set_covers_the_truth_at_every_reset_of_copies_sharing_a_store():
    # The merged stream of all copies, in the order drawn, with actions chosen from it, is
    # one adaptive stream: the set of every prefix holds the truth in >= 1 − δ of the runs.
    rng = np.random.default_rng(2025)
    transitions, _, _ = true_model(rng)
    counts = simulate_shared(transitions, rng)
    assert counts[-1].sum(axis=(1, 2, 3)).min() == H * (K // COPIES) * COPIES
    zeros = np.zeros(counts.shape[:-1])
    boxes = kl_boxes(counts, zeros, zeros, delta=DELTA, horizon=H, planned_episodes=K)
    failed = ever_outside(boxes.lower, boxes.upper, transitions)
    assert failed.mean() <= TOLERANCE, failed.mean()

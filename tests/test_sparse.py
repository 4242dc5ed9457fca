"""Models, counts and confidence sets stored by their support against the dense forms.

A confidence set built from counts is stored as its observed successors plus one shared rest
box per (s, a) (``safe_shield.intervals.BoxTable``, ``docs/design.md §4.4``). References are
independent of that store: the dense KL boxes of ``safe_shield.bounds.kl_boxes`` and the
preset formulas of ``docs/design.md §4`` written out over every (s, a, s'); the same set given
as dense arrays, which takes the dense paths (``SparseBoxes.from_dense``, the dense
tightening); the LPs solved by HiGHS; and, at a scale where no dense array fits,
Theorem 4.1: under the tightening a lifted abstract policy's worst case is its abstract cost.
"""

from __future__ import annotations

import dataclasses
import io
import tracemalloc

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from models import instances, random_policy

import safe_shield.intervals.fill as fill_module
from safe_shield import (
    AbstractSafetyModel,
    ConfidenceSet,
    DamagedFileError,
    InfeasibleBoundError,
    InvalidModelError,
    TabularCMDP,
    TransitionCounts,
    evaluate,
    solve,
    worst_case_cost,
)
from safe_shield._io import write_sealed
from safe_shield.bounds import kl_boxes
from safe_shield.config import ConfidenceConfig
from safe_shield.dp import solve_lp2_dp, solve_lp4_tight_dp
from safe_shield.evaluation import min_expected_cost
from safe_shield.lp import lp2, lp4
from safe_shield.monitor import MismatchMonitor

PROPERTY = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
PRESETS = st.sampled_from(["kl", "bernstein", "paper"])


# ----------------------------------------------------------------------------- helpers


def sampled_counts(inst, rng: np.random.Generator) -> tuple[TransitionCounts, np.ndarray]:
    """Counts of multinomial draws from the true model (some pairs unvisited) and the dense
    (S, A, S) array they were made from."""
    m = inst.cmdp
    n_s, n_a = m.n_states, m.n_actions
    visits = rng.integers(0, 40, size=(n_s, n_a)) * (rng.random((n_s, n_a)) < 0.7)
    visits[m.terminal] = 0
    drawn = np.zeros((n_s, n_a, n_s), dtype=np.int64)
    for s in range(n_s):
        for a in range(n_a):
            drawn[s, a] = rng.multinomial(visits[s, a], m.transitions[s, a])
    counts = TransitionCounts(n_s, n_a, drawn, reward_sum=m.rewards * visits,
                              cost_sum=m.costs * visits)
    return counts, drawn


def sparse_set(inst, rng, preset: str) -> tuple[ConfidenceSet, np.ndarray, ConfidenceConfig]:
    m = inst.cmdp
    counts, drawn = sampled_counts(inst, rng)
    config = ConfidenceConfig(preset=preset, reward_range=m.reward_range,
                              cost_range=(0.0, max(float(m.costs.max()), 1e-9)))
    cs = counts.confidence_set(config, horizon=m.horizon, terminal=m.terminal)
    assert cs.table is not None
    return cs, drawn, config


def dense_copy(cs: ConfidenceSet) -> ConfidenceSet:
    """The same set as dense arrays (it takes the dense code paths)."""
    copy = ConfidenceSet(cs.lower, cs.upper, estimate=cs.estimate, reward=cs.reward,
                         cost=cs.cost, terminal=cs.terminal)
    assert copy.table is None
    return copy


def preset_boxes(drawn: np.ndarray, config: ConfidenceConfig, horizon: int):
    """``docs/design.md §4``'s boxes over every (s, a, s'), dense: (lower, upper, P̂)."""
    n_s, n_a, _ = drawn.shape
    if config.preset.value == "kl":
        boxes = kl_boxes(drawn, np.zeros((n_s, n_a)), np.zeros((n_s, n_a)), delta=config.delta)
        return boxes.lower, boxes.upper, boxes.estimate
    n = drawn.sum(axis=-1, keepdims=True).astype(np.float64)
    n_safe = np.maximum(n, 1.0)
    p_hat = np.where(n > 0, drawn / n_safe, 1.0 / n_s)
    spread = p_hat * (1 - p_hat)
    if config.preset.value == "paper":
        e_p = np.sqrt(spread / n_safe) + 1 / n_safe
    else:
        log_term = np.log(6 * n_s**2 * horizon * config.planned_episodes / config.delta)
        e_p = 2 * np.sqrt(log_term * spread / n_safe) + 14 * log_term / (3 * n_safe)
    lower = np.where(n > 0, np.clip(p_hat - e_p, 0, 1), 0.0)
    upper = np.where(n > 0, np.clip(p_hat + e_p, 0, 1), 1.0)
    return lower, upper, p_hat


def lp_value(program) -> float:
    return program.solve("highs").objective


def both_stores(check) -> None:
    """Run ``check()`` as is, then with every box stored sparsely however small (small
    stores are filled densely by default)."""
    default = fill_module.DENSE_BOXES
    try:
        for value in (default, 0):
            fill_module.DENSE_BOXES = value
            check()
    finally:
        fill_module.DENSE_BOXES = default


# ----------------------------------------------------------------------------- the set


@PROPERTY
@given(inst=instances(max_states=7, max_actions=3, max_horizon=4), preset=PRESETS)
def test_set_from_counts_is_the_presets_boxes(inst, preset):
    cs, drawn, config = sparse_set(inst, inst.rng(1), preset)
    lower, upper, p_hat = preset_boxes(drawn, config, inst.cmdp.horizon)
    live = ~inst.cmdp.terminal
    np.testing.assert_allclose(cs.lower[live], lower[live], rtol=0, atol=1e-15)
    np.testing.assert_allclose(cs.upper[live], upper[live], rtol=0, atol=1e-15)
    np.testing.assert_allclose(cs.estimate[live], p_hat[live], rtol=0, atol=1e-15)
    for s in np.flatnonzero(~live):  # terminal rows pinned to their self-loop
        pinned = np.zeros((inst.cmdp.n_actions, inst.cmdp.n_states))
        pinned[:, s] = 1.0
        np.testing.assert_array_equal(cs.lower[s], pinned)
        np.testing.assert_array_equal(cs.upper[s], pinned)
    # An unobserved successor of a visited pair is stored once per pair, not listed.
    assert cs.table.n_entries == int(np.count_nonzero(drawn[live])) + int(
        (~live).sum()) * inst.cmdp.n_actions


@PROPERTY
@given(inst=instances(max_states=7, max_actions=3, max_horizon=4), preset=PRESETS)
def test_tightened_set_equals_the_dense_tightening(inst, preset):
    cs, _, _ = sparse_set(inst, inst.rng(2), preset)
    tight = cs.within_abstraction(inst.model)
    reference = dense_copy(cs).within_abstraction(inst.model)
    assert tight.table is not None and reference.table is None
    np.testing.assert_allclose(tight.lower, reference.lower, rtol=0, atol=1e-15)
    np.testing.assert_allclose(tight.upper, reference.upper, rtol=0, atol=1e-15)
    np.testing.assert_allclose(tight.estimate, reference.estimate, rtol=0, atol=1e-14)
    assert cs.within_abstraction(inst.model) is tight


# ----------------------------------------------------------------------------- certificates


@PROPERTY
@given(inst=instances(max_states=7, max_actions=3, max_horizon=5), preset=PRESETS,
       tighten=st.booleans(), known_start=st.booleans())
def test_certificates_equal_the_dense_path_and_lp5(inst, preset, tighten, known_start):
    cs, _, _ = sparse_set(inst, inst.rng(3), preset)
    m, model = inst.cmdp, inst.model
    policy = random_policy(inst.rng(4), m.horizon, m.n_states, m.n_actions)
    initial = m.initial if known_start else None

    def check() -> None:
        fresh = ConfidenceSet.from_table(dataclasses.replace(cs.table), reward=cs.reward,
                                         cost=cs.cost, terminal=cs.terminal)
        mine = worst_case_cost(policy, fresh, model, initial=initial, tighten=tighten)
        dense = worst_case_cost(policy, dense_copy(cs), model, initial=initial,
                                tighten=tighten)
        assert mine.worst_case_cost == pytest.approx(dense.worst_case_cost, rel=1e-12,
                                                     abs=1e-12)
        lp = worst_case_cost(policy, cs, model, "highs", initial=initial, tighten=tighten)
        assert mine.worst_case_cost == pytest.approx(lp.worst_case_cost, abs=1e-6)
        # A tightened set certified without the sums: its boxes alone, as the dense one.
        loose = worst_case_cost(policy, fresh.within_abstraction(model), model, initial=initial)
        reference = worst_case_cost(policy, dense_copy(cs).within_abstraction(model), model,
                                    initial=initial)
        assert loose.worst_case_cost == pytest.approx(reference.worst_case_cost, rel=1e-12,
                                                      abs=1e-12)

    both_stores(check)


# ----------------------------------------------------------------------------- planners


@PROPERTY
@given(inst=instances(max_states=6, max_actions=3, max_horizon=4), preset=PRESETS,
       u=st.floats(0.05, 1.0))
def test_lp2_dp_on_the_sparse_set_equals_dense_and_lp2(inst, preset, u):
    both_stores(lambda: _check_lp2(inst, preset, u))


def _check_lp2(inst, preset, u) -> None:
    cs, _, _ = sparse_set(inst, inst.rng(5), preset)
    m = inst.cmdp
    most = float(m.horizon * m.costs.max())
    bound = u * most
    dense = dense_copy(cs)
    try:
        theirs = solve_lp2_dp(dense, m.initial, m.horizon, bound)
    except InfeasibleBoundError as error:  # both paths refuse alike
        with pytest.raises(InfeasibleBoundError) as info:
            solve_lp2_dp(cs, m.initial, m.horizon, bound)
        assert info.value.min_cost == pytest.approx(error.min_cost, rel=1e-11, abs=1e-11)
        return
    reference = lp_value(lp2(dense, m.initial, m.horizon, bound))
    mine = solve_lp2_dp(cs, m.initial, m.horizon, bound)
    assert mine.value == pytest.approx(theirs.value, rel=1e-11, abs=1e-11)
    assert mine.value == pytest.approx(reference, abs=1e-6)
    assert mine.cost <= bound + 1e-9


@PROPERTY
@given(inst=instances(max_states=6, max_actions=3, max_horizon=4), preset=PRESETS,
       known_start=st.booleans(), u=st.floats(0.05, 1.0))
def test_lp4_tight_dp_on_the_sparse_set_equals_dense_and_lp4(inst, preset, known_start, u):
    both_stores(lambda: _check_lp4(inst, preset, known_start, u))


def _check_lp4(inst, preset, known_start, u) -> None:
    cs, _, _ = sparse_set(inst, inst.rng(6), preset)
    m, model = inst.cmdp, inst.model
    least = model.min_cost()
    bound = least + u * (model.cost_bound - least)
    initial = m.initial if known_start else None
    dense = dense_copy(cs)
    mine = solve_lp4_tight_dp(cs, model, initial, bound)
    theirs = solve_lp4_tight_dp(dense, model, initial, bound)
    assert mine.value == pytest.approx(theirs.value, rel=1e-11, abs=1e-11)
    assert model.abstract_cost(mine.abstract_table) <= bound + 1e-9
    reference = lp_value(lp4(dense.within_abstraction(model), model, initial,
                                        bound, block_sums=True))
    assert mine.value == pytest.approx(reference, abs=1e-6)


# ----------------------------------------------------------------------------- CMDPs


@PROPERTY
@given(inst=instances(max_states=6, max_actions=3, max_horizon=4))
def test_a_sparse_cmdp_answers_as_the_dense_one(inst):
    m = inst.cmdp
    matrix = sp.csr_matrix(m.transitions.reshape(-1, m.n_states))
    sparse = TabularCMDP(matrix, m.rewards, m.costs, m.initial, m.horizon, m.cost_bound,
                         m.terminal)
    assert sparse.is_sparse and not m.is_sparse
    # The dense view; each row renormalised by its own sum (in another order: an ulp apart).
    np.testing.assert_allclose(sparse.transitions, m.transitions, rtol=0, atol=1e-15)
    policy = random_policy(inst.rng(7), m.horizon, m.n_states, m.n_actions)
    a, b = evaluate(sparse, policy), evaluate(m, policy)
    assert (a.value, a.cost) == pytest.approx((b.value, b.cost), rel=1e-12, abs=1e-12)
    assert min_expected_cost(sparse) == pytest.approx(min_expected_cost(m), abs=1e-12)
    assert solve(sparse).value == pytest.approx(solve(m).value, rel=1e-11, abs=1e-11)
    rebuilt = AbstractSafetyModel.from_cmdp(sparse, inst.phi)
    np.testing.assert_allclose(rebuilt.transitions,
                               AbstractSafetyModel.from_cmdp(m, inst.phi).transitions,
                               rtol=0, atol=1e-15)
    assert sparse.replace(cost_bound=1.0).is_sparse


def test_sparse_transitions_are_validated_and_named():
    rewards = np.zeros((2, 2))
    good = sp.csr_matrix(np.array([[1.0, 0], [0.5, 0.5], [0, 1.0], [0, 1.0]]))
    TabularCMDP(good, rewards, rewards, [1.0, 0.0], 2, 1.0)
    short = good.copy()
    short[1, 1] = 0.4
    with pytest.raises(InvalidModelError, match=r"transitions`\[0, 1\] sums to 0\.9"):
        TabularCMDP(short, rewards, rewards, [1.0, 0.0], 2, 1.0)
    negative = good.copy()
    negative[1, 0], negative[1, 1] = -0.5, 1.5
    with pytest.raises(InvalidModelError, match=r"transitions`\[0, 1, 0\] is negative: -0\.5"):
        TabularCMDP(negative, rewards, rewards, [1.0, 0.0], 2, 1.0)
    with pytest.raises(InvalidModelError, match=r"shape \(S·A, S\).*\(3, 2\)"):
        TabularCMDP(good[:3], rewards, rewards, [1.0, 0.0], 2, 1.0)
    with pytest.raises(InvalidModelError, match="terminal state 0 is not absorbing"):
        TabularCMDP(good, rewards, rewards, [1.0, 0.0], 2, 1.0, [True, False])
    # Rows within the tolerance of 1 are stored renormalised, as dense ones are.
    near = good.copy()
    near[0, 0] = 1.0 + 1e-9
    assert TabularCMDP(near, rewards, rewards, [1.0, 0.0], 2, 1.0).transition_matrix[0, 0] == 1


# ----------------------------------------------------------------------------- counts


def test_counts_store_only_what_was_seen_and_round_trip(tmp_path):
    n_s, n_a = 6, 2
    counts = TransitionCounts(n_s, n_a)
    rng = np.random.default_rng(0)
    for _ in range(200):
        s, a, nxt = int(rng.integers(n_s)), int(rng.integers(n_a)), int(rng.integers(3))
        counts.update(s, a, float(rng.random()), float(rng.random()), nxt, nxt == 2)
    counts.end_episode()
    dense = counts.counts
    assert counts.n_entries == int(np.count_nonzero(dense)) <= n_s * n_a * 3
    np.testing.assert_array_equal(counts.visits, dense.sum(axis=-1))
    np.testing.assert_array_equal(counts.matrix.toarray(), dense.reshape(n_s * n_a, n_s))
    # From the dense array, or the sparse matrix: the same counts and terminal mask.
    for given_counts in (dense, sp.csr_matrix(dense.reshape(n_s * n_a, n_s))):
        same = TransitionCounts(n_s, n_a, given_counts, counts.reward_sum, counts.cost_sum,
                                counts.terminal, counts.episodes)
        np.testing.assert_array_equal(same.counts, dense)
        np.testing.assert_array_equal(same.terminal, counts.terminal)
    path = tmp_path / "counts.npz"
    counts.save(path)
    loaded = TransitionCounts.load(path)
    np.testing.assert_array_equal(loaded.counts, dense)
    for key, value in counts.state_dict().items():
        np.testing.assert_array_equal(loaded.state_dict()[key], value)
    loaded.update(0, 1, 0.0, 0.0, 5)
    assert loaded.counts[0, 1, 5] == dense[0, 1, 5] + 1
    # The layout of version 1 (a dense array) is refused as damaged.
    old = tmp_path / "old.npz"
    buffer = io.BytesIO()
    np.savez(buffer, counts=dense, reward_sum=counts.reward_sum, cost_sum=counts.cost_sum,
             terminal=counts.terminal, episodes=np.array(1))
    write_sealed(old, buffer.getvalue(), kind="transition-counts", version=1)
    with pytest.raises(DamagedFileError):
        TransitionCounts.load(old)


def test_bad_counts_are_named():
    with pytest.raises(InvalidModelError, match=r"`counts`\[1, 0, 2\] = -1.0 is negative"):
        TransitionCounts(3, 2, sp.csr_matrix(([-1.0], ([2], [2])), shape=(6, 3)))
    with pytest.raises(InvalidModelError, match=r"shape \(S·A, S\) = \(6, 3\)"):
        TransitionCounts(3, 2, sp.csr_matrix((5, 3)))
    state = TransitionCounts(3, 2).state_dict()
    state["cols"] = np.array([7])
    state["rows"], state["values"] = np.array([0]), np.array([1])
    with pytest.raises(InvalidModelError, match="cols"):
        TransitionCounts.from_state_dict(state)


def test_monitor_reads_sparse_counts_as_dense():
    inst_model = AbstractSafetyModel(np.array([0, 0, 1]), [[[0.5, 0.5]], [[0.0, 1.0]]],
                                     np.zeros((2, 1)), [1.0, 0.0], 1, 0.0, [False, True])
    counts = np.zeros((3, 1, 3), dtype=np.int64)
    counts[0, 0] = (3, 4, 90)
    counts[1, 0, 2] = 5
    monitor = MismatchMonitor(inst_model)
    np.testing.assert_array_equal(
        monitor.block_counts(sp.csr_matrix(counts.reshape(3, 3))),
        monitor.block_counts(counts))


# ----------------------------------------------------------------------------- at scale


def large_model(n_states: int, seed: int = 0, block: int = 20, n_actions: int = 2,
                horizon: int = 20):
    """A sparse CMDP with 3 successors per pair and a valid block abstraction: each abstract
    (s̄, a) moves to one random block, which a ground (s, a) splits over 3 of its members."""
    rng = np.random.default_rng(seed)
    n_abs = n_states // block
    phi = np.repeat(np.arange(n_abs), block)
    target = rng.integers(0, n_abs, size=(n_abs, n_actions))
    pbar = np.zeros((n_abs, n_actions, n_abs))
    np.put_along_axis(pbar, target[..., None], 1.0, axis=-1)
    cbar = rng.random((n_abs, n_actions)) * (rng.random((n_abs, n_actions)) < 0.5)
    n_rows = n_states * n_actions
    members = (target[phi].reshape(-1, 1) * block
               + np.argsort(rng.random((n_rows, block)), axis=1)[:, :3])
    weights = rng.dirichlet(np.ones(3), size=n_rows)
    matrix = sp.csr_matrix((weights.ravel(), (np.repeat(np.arange(n_rows), 3),
                                              members.ravel())), shape=(n_rows, n_states))
    mu_bar = np.full(n_abs, 1.0 / n_abs)
    model = AbstractSafetyModel(phi, pbar, cbar, mu_bar, horizon, cost_bound=1.0)
    cmdp = TabularCMDP(matrix, rng.random((n_states, n_actions)), cbar[phi],
                       mu_bar[phi] / block, horizon, 1.0)
    return cmdp, model


def test_a_large_sparse_model_builds_and_certifies_without_dense_arrays():
    """S = 20,000, A = 2: one dense (S, A, S) array would take 6.4 GB."""
    tracemalloc.start()
    try:
        cmdp, model = large_model(20_000)
        rng = np.random.default_rng(1)
        counts = TransitionCounts(cmdp.n_states, cmdp.n_actions)
        matrix = cmdp.transition_matrix
        for s in rng.integers(0, cmdp.n_states, size=3000):
            a = int(rng.integers(cmdp.n_actions))
            row = s * cmdp.n_actions + a
            begin, end = matrix.indptr[row], matrix.indptr[row + 1]
            nxt = int(rng.choice(matrix.indices[begin:end], p=matrix.data[begin:end]))
            counts.update(int(s), a, float(cmdp.rewards[s, a]), float(cmdp.costs[s, a]), nxt)
        cs = counts.confidence_set(ConfidenceConfig(), horizon=cmdp.horizon)
        # Theorem 4.1 under the tightening: every model in the tightened Ξ has P̄'s block
        # sums, so a lifted abstract policy's worst case is its exact abstract cost.
        abstract = np.random.default_rng(2).dirichlet(
            np.ones(cmdp.n_actions), size=(cmdp.horizon, model.n_abstract))
        certificate = worst_case_cost(model.lift(abstract), cs, model, tighten=True)
        assert certificate.worst_case_cost == pytest.approx(model.abstract_cost(abstract),
                                                            rel=1e-9)
        # Untightened, the worst case bounds the true cost (Ξ holds the truth here).
        policy = model.lift(abstract)
        loose = worst_case_cost(policy, cs, model, initial=cmdp.initial)
        assert loose.worst_case_cost >= evaluate(cmdp, policy).cost - 1e-9
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 400 * 2**20, f"peak allocation {peak / 2**20:.0f} MB"
    assert "transitions" not in cmdp.__dict__ and "lower" not in cs.__dict__


def test_a_fresh_table_copy_shares_nothing_cached():
    cmdp, model = large_model(200, horizon=3)
    cs = TransitionCounts(cmdp.n_states, cmdp.n_actions).confidence_set(horizon=3)
    boxes = cs.table.boxes()
    assert cs.table.boxes() is boxes
    copy = ConfidenceSet.from_table(dataclasses.replace(cs.table), reward=cs.reward,
                                    cost=cs.cost)
    assert copy.table.boxes() is not boxes


def test_env_on_a_sparse_model_samples_its_rows():
    """Successor frequencies of a sparse model's env match P (4σ of the binomial)."""
    from safe_shield_envs.base import TabularEnv

    cmdp, _ = large_model(200, horizon=3)
    env = TabularEnv(cmdp)
    env.reset(seed=0)
    row = 7 * cmdp.n_actions + 1
    draws = 4000
    seen = np.zeros(cmdp.n_states)
    for _ in range(draws):
        env.state = 7
        s_next, *_ = env.step(1)
        seen[s_next] += 1
    p = cmdp.transition_matrix[row].toarray().ravel()
    assert np.all(seen[p == 0] == 0)
    sigma = np.sqrt(draws * p * (1 - p))
    assert np.all(np.abs(seen - draws * p) <= 4 * sigma + 1e-9)

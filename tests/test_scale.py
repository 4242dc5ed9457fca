"""The sparse greedy fill (``safe_shield.intervals.SparseBoxes``) against the dense one it replaces.

The reference is the dense robust recursion the certifier used before (kept here verbatim as
:func:`robust_cost_dense`): at every step it sorts V_{t+1} and fills every (s, a) over all
S successors with numpy cumulative sums. The sparse path must give the same worst case, to
rounding, on random instances of every kind of box the library builds: KL, Bernstein and
paper boxes from counts (shared bound of the unobserved successors, unvisited pairs with
[0, 1]), random per-entry boxes (no shared bound: rows kept dense), boxes whose rest room is
tiny (long runs), terminal states, unknown starts and block sums (the tightening).

The DP planners' backward induction is compared the same way with the dense induction it
replaces (:func:`greedy_dense`): the same plans, models, state distributions and values.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import safe_shield.intervals.fill as fill_module
from safe_shield import AbstractSafetyModel, ConfidenceSet, TransitionCounts
from safe_shield.certify import robust_cost
from safe_shield.config import ConfidenceConfig
from safe_shield.dp.induction import (
    TIE_RTOL,
    MixedModel,
    Problem,
    _best_first,
    distributions,
    evaluate_plan,
    greedy,
)
from safe_shield.intervals import SparseBoxes, block_sums, fill_order, narrow_groups
from safe_shield.intervals.fill import MAX_EXPLICIT
from safe_shield.intervals.kernels import LONG_RUN, PAD_RUN
from safe_shield.tolerances import BOX_ATOL


def robust_cost_dense(policy, lower, upper, costs, initial, blocks=None, block_initial=None,
                      block_mass=None):
    """The certifier's dense recursion before the sparse fill (same signature and result)."""
    h, n_s, _ = policy.shape
    room = upper - lower
    if block_mass is None:
        group = np.zeros(n_s, dtype=np.int64)
        remaining = (1.0 - lower.sum(axis=-1))[..., None]
    else:
        group = np.asarray(blocks)
        remaining = block_mass - lower @ np.eye(block_mass.shape[-1])[group]
    values = np.zeros((h + 1, n_s))
    for t in range(h - 1, -1, -1):
        v_next = values[t + 1]
        order = np.lexsort((-v_next, group))
        sorted_group = group[order]
        room_sorted = room[:, :, order]
        before = np.cumsum(room_sorted, axis=-1) - room_sorted
        if block_mass is not None:
            before = before - before[:, :, np.searchsorted(sorted_group, sorted_group)]
        extra = np.clip(remaining[:, :, sorted_group] - before, 0.0, room_sorted)
        q = costs + lower @ v_next + extra @ v_next[order]
        values[t] = np.einsum("sa,sa->s", policy[t], q)
    if initial is not None:
        return float(initial @ values[0]), values
    worst = np.full(block_initial.shape, -np.inf)
    np.maximum.at(worst, blocks, values[0])
    return float(block_initial @ worst), values


def within_abstraction_dense(cs: ConfidenceSet, model: AbstractSafetyModel):
    """``ConfidenceSet.within_abstraction`` as it was, with (S, S̄) one-hot products."""
    phi = model.phi
    lower, upper = np.array(cs.lower), np.array(cs.upper)
    onehot = np.eye(model.n_abstract)[phi]
    mass = model.transitions[phi]
    live = ~cs.terminal[:, None, None]
    broken = live & ((lower @ onehot > mass + BOX_ATOL) | (upper @ onehot < mass - BOX_ATOL))
    loose = broken[:, :, phi]
    lower[loose], upper[loose] = 0.0, 1.0
    block_mass = mass[:, :, phi]
    other_lower = (lower @ onehot)[:, :, phi] - lower
    other_upper = (upper @ onehot)[:, :, phi] - upper
    new_upper = np.clip(np.minimum(upper, block_mass - other_lower), 0.0, 1.0)
    new_lower = np.minimum(np.clip(np.maximum(lower, block_mass - other_upper), 0.0, 1.0),
                           new_upper)
    return np.where(live, new_lower, lower), np.where(live, new_upper, upper)


def dense_fill(lower, upper, groups, remaining, order):
    """(N, n): each row's greedy fill in ``order``, by cumulative sums over all successors."""
    room = (upper - lower)[:, order]
    sorted_group = groups[order]
    before = np.cumsum(room, axis=-1) - room
    before -= before[:, np.searchsorted(sorted_group, sorted_group)]
    fill = np.clip(remaining[:, sorted_group] - before, 0.0, room)
    out = np.array(lower, dtype=np.float64)
    out[:, order] += fill
    return out


# ----------------------------------------------------------------------------- instances


def _onto(rng, n_states: int, n_blocks: int) -> np.ndarray:
    phi = np.concatenate([np.arange(n_blocks), rng.integers(0, n_blocks, n_states - n_blocks)])
    return rng.permutation(phi) if rng.random() < 0.5 else np.sort(phi)


def _sparse_model(rng, n_states: int, n_actions: int, branching: int) -> np.ndarray:
    p = np.zeros((n_states, n_actions, n_states))
    for s in range(n_states):
        for a in range(n_actions):
            succ = rng.choice(n_states, size=min(branching, n_states), replace=False)
            p[s, a, succ] = rng.dirichlet(np.ones(succ.size))
    return p


def _abstract_model(rng, phi, n_actions, horizon, ground=None) -> AbstractSafetyModel:
    """P̄ aggregated from ``ground`` (one representative per block), else random."""
    n_abs = int(phi.max()) + 1
    if ground is not None:
        first = np.array([np.flatnonzero(phi == b)[0] for b in range(n_abs)])
        pbar = block_sums(ground[first], phi, n_abs)
    else:
        pbar = _sparse_model(rng, n_abs, n_actions, 2)
    return AbstractSafetyModel(phi, pbar, rng.random((n_abs, n_actions)),
                               rng.dirichlet(np.ones(n_abs)), horizon, cost_bound=1e9)


@functools.cache
def random_case(seed: int):
    """A random instance: (policy, confidence set, model, initial, costs, kind); the arrays
    are shared between tests and must not be changed."""
    rng = np.random.default_rng(seed)
    kind = ["kl", "bernstein", "paper", "random", "tiny", "point"][seed % 6]
    n_s = int(rng.integers(1, 12)) if kind != "tiny" else int(rng.integers(150, 200))
    if kind == "random" and (seed // 6) % 2 == 0:
        n_s = int(rng.integers(MAX_EXPLICIT + 2, 30))  # rows with many explicit successors
    n_a, h = int(rng.integers(1, 4)), int(rng.integers(1, 6))
    phi = _onto(rng, n_s, int(rng.integers(1, n_s + 1)))
    p = _sparse_model(rng, n_s, n_a, int(rng.integers(1, 5)))
    terminal = np.zeros(n_s, dtype=bool)
    if n_s > 2 and rng.random() < 0.5:
        terminal[rng.choice(n_s, size=int(rng.integers(1, 3)), replace=False)] = True
    p[terminal] = 0.0
    p[terminal, :, np.flatnonzero(terminal)] = 1.0
    if kind in ("kl", "bernstein", "paper"):
        visits = rng.integers(0, 30, size=(n_s, n_a)) * (rng.random((n_s, n_a)) < 0.7)
        drawn = np.zeros((n_s, n_a, n_s), dtype=np.int64)
        for s in range(n_s):
            for a in range(n_a):
                drawn[s, a] = rng.multinomial(visits[s, a], p[s, a])
        counts = TransitionCounts(n_s, n_a, drawn)
        counts.terminal[:] = terminal
        cs = counts.confidence_set(ConfidenceConfig(preset=kind), horizon=h)
    elif kind == "random":
        below = rng.uniform(0, 0.3, p.shape) * (rng.random(p.shape) < 0.7)
        above = rng.uniform(0, 0.3, p.shape) * (rng.random(p.shape) < 0.7)
        cs = ConfidenceSet(np.clip(p - below, 0, 1), np.clip(p + above, 0, 1), terminal=terminal)
    elif kind == "tiny":  # a tiny shared room: runs of rest successors longer than LONG_RUN
        lower = np.zeros_like(p)
        upper = np.full_like(p, rng.choice([0.007, 0.02, 0.1]))
        heavy = rng.integers(0, n_s, size=(n_s, n_a))
        upper[np.arange(n_s)[:, None], np.arange(n_a), heavy] = rng.uniform(0.2, 0.6)
        cs = ConfidenceSet(lower, upper, terminal=terminal)
    else:
        cs = ConfidenceSet.point(p, terminal=terminal)
    consistent = rng.random() < 0.6
    ground = p if consistent else None
    if consistent:  # a φ that p respects: split each abstract successor over its block
        phi = np.arange(n_s) if n_s < 3 or rng.random() < 0.3 else phi
        pbar = _sparse_model(rng, int(phi.max()) + 1, n_a, 2)
        ground = np.zeros_like(p)
        for s in range(n_s):
            for a in range(n_a):
                for b in np.flatnonzero(pbar[phi[s], a]):
                    members = np.flatnonzero(phi == b)
                    ground[s, a, members] = pbar[phi[s], a, b] * rng.dirichlet(
                        np.ones(members.size))
    model = _abstract_model(rng, phi, n_a, h, ground)
    policy = rng.dirichlet(np.ones(n_a), size=(h, n_s))
    initial = rng.dirichlet(np.ones(n_s)) if rng.random() < 0.5 else None
    costs = rng.random((n_s, n_a)) * (rng.random((n_s, n_a)) < 0.7)
    return policy, cs, model, initial, costs, kind


SEEDS = range(300)


@pytest.fixture(params=["default", "sparse"])
def any_size(request, monkeypatch):
    """Run a test as is, then with every box stored sparsely (the small ones are filled
    densely by default, which would leave the sparse paths untested on small instances)
    and the free pairs' fill applied as a sparse matrix (a large model's path)."""
    if request.param == "sparse":
        monkeypatch.setattr(fill_module, "DENSE_BOXES", 0)
        monkeypatch.setattr(fill_module, "FREE_MATRIX", 0)


@pytest.fixture(params=["free terms", "free matrix"])
def sparse_only(request, monkeypatch):
    """Store every box sparsely, however small; the free pairs' fill summed term by term
    (small models), then as one sparse matrix product (large ones)."""
    monkeypatch.setattr(fill_module, "DENSE_BOXES", 0)
    if request.param == "free matrix":
        monkeypatch.setattr(fill_module, "FREE_MATRIX", 0)


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize("tighten", [False, True])
def test_sparse_recursion_equals_the_dense_one(tighten, any_size):
    kinds = set()
    for seed in SEEDS:
        policy, cs, model, initial, costs, kind = random_case(seed)
        box = cs.within_abstraction(model) if tighten else cs
        mass = model.transitions[model.phi] if tighten else None
        args = (policy, box.lower, box.upper, costs, initial, model.phi, model.initial, mass)
        expected, v_expected = robust_cost_dense(*args)
        value, v = robust_cost(*args)
        scale = 1.0 + np.abs(v_expected).max()
        np.testing.assert_allclose(v, v_expected, rtol=0, atol=1e-12 * scale,
                                   err_msg=f"seed {seed} ({kind})")
        assert value == pytest.approx(expected, abs=1e-12 * scale), seed
        kinds.add(kind)
    assert kinds == {"kl", "bernstein", "paper", "random", "tiny", "point"}


def test_within_abstraction_equals_the_one_hot_computation():
    for seed in SEEDS:
        _, cs, model, *_ = random_case(seed)
        tight = cs.within_abstraction(model)
        lower, upper = within_abstraction_dense(cs, model)
        np.testing.assert_allclose(tight.lower, lower, rtol=0, atol=1e-15, err_msg=str(seed))
        np.testing.assert_allclose(tight.upper, upper, rtol=0, atol=1e-15, err_msg=str(seed))


def _boxes_and_orders(seed: int):
    """Sparse boxes of a random case (tightened or not) and random fill orders."""
    policy, cs, model, _, _, kind = random_case(seed)
    rng = np.random.default_rng(10_000 + seed)
    n_s, n_a = cs.n_states, cs.n_actions
    tighten = (seed // 12) % 2 == 1
    box = cs.within_abstraction(model) if tighten else cs
    lower = box.lower.reshape(n_s * n_a, n_s)
    upper = box.upper.reshape(n_s * n_a, n_s)
    if tighten:
        groups = model.phi
        mass = model.transitions[model.phi].reshape(n_s * n_a, -1)
        remaining = mass - block_sums(lower, groups, model.n_abstract)
    else:
        groups = np.zeros(n_s, dtype=np.int64)
        remaining = (1.0 - lower.sum(axis=-1))[:, None]
    boxes = SparseBoxes.from_dense(lower, upper, groups, remaining)
    # Ties in the values exercise the order's tie-break too.
    orders = [fill_order(np.round(rng.random(n_s), 1), groups) for _ in range(3)]
    return boxes, lower, upper, groups, remaining, orders, kind


def test_fill_apply_push_and_dense_rows_equal_the_dense_fill(sparse_only):
    seen = {"long": 0, "padded": 0, "flat": 0, "dense rows": 0, "rest lower": 0, "wide": 0}
    for seed in SEEDS:
        boxes, lower, upper, groups, remaining, orders, _ = _boxes_and_orders(seed)
        rng = np.random.default_rng(seed)
        n_rows, n = lower.shape
        for order in orders:
            expected = dense_fill(lower, upper, groups, remaining, order)
            fill = boxes.fill(order)
            np.testing.assert_allclose(fill.dense(np.arange(n_rows)), expected, atol=1e-15,
                                       err_msg=str(seed))
            some = rng.choice(n_rows, size=min(3, n_rows), replace=False)
            np.testing.assert_allclose(fill.dense(some), expected[some], atol=1e-15)
            values = rng.normal(size=(n, 2)) * 10
            np.testing.assert_allclose(fill.apply(values), expected @ values, atol=1e-12)
            np.testing.assert_allclose(fill.apply(values[:, 0]), expected @ values[:, 0],
                                       atol=1e-12)
            weights = rng.random(n_rows)
            np.testing.assert_allclose(fill.push(weights), weights @ expected, atol=1e-13)
            seen["long"] += int(fill.runs.__class__.__name__ == "_Flat"
                                and fill.runs.long_pair.size > 0
                                or boxes.free.long_pair.size > 0)
            seen["padded"] += int(fill.runs.__class__.__name__ == "_Padded")
            seen["flat"] += int(fill.runs.__class__.__name__ == "_Flat")
        seen["dense rows"] += int(boxes.dense_rows.size > 0)
        seen["rest lower"] += int(np.any(boxes.rest_lower > 0))
        seen["wide"] += int(any(group.cols.shape[1] > 1 for group in boxes.explicit))
    # Every code path of the fill ran.
    assert all(count > 0 for count in seen.values()), seen


def test_shared_rest_is_counted_not_listed(sparse_only):
    """A KL box stores an unobserved successor only as a count: a visited pair with k
    observed successors lists k of them, an unvisited pair none."""
    n_s, n_a = 50, 2
    drawn = np.zeros((n_s, n_a, n_s), dtype=np.int64)
    drawn[0, 0, [3, 7]] = [5, 2]  # visited: two observed successors
    counts = TransitionCounts(n_s, n_a, drawn)
    cs = counts.confidence_set(ConfidenceConfig(preset="kl"), horizon=5)
    lower = cs.lower.reshape(n_s * n_a, n_s)
    boxes = SparseBoxes.from_dense(lower, cs.upper.reshape(n_s * n_a, n_s),
                                   np.zeros(n_s, dtype=np.int64),
                                   (1.0 - lower.sum(axis=-1))[:, None])
    assert boxes.n_pairs == n_s * n_a and boxes.dense_rows.size == 0
    (group,) = boxes.explicit  # only the visited pair has explicit successors
    assert group.pair.tolist() == [0] and sorted(group.cols[0]) == [3, 7]
    assert boxes.rest_room[1] == 1.0  # unvisited: [0, 1] for everyone
    assert 0 < boxes.rest_room[0] < 1  # the unobserved successors' shared KL bound


def test_unvisited_pairs_put_everything_on_the_worst_successor():
    """With every box [0, 1] the adversary moves to the successor of largest V_{t+1}: the
    worst case is H times the largest cost."""
    n_s, n_a, h = 7, 2, 4
    cs = TransitionCounts(n_s, n_a).confidence_set(ConfidenceConfig(preset="kl"), horizon=h)
    costs = np.zeros((n_s, n_a))
    costs[5] = 1.0
    policy = np.full((h, n_s, n_a), 0.5)
    value, values = robust_cost(policy, cs.lower, cs.upper, costs, np.eye(n_s)[0])
    assert value == pytest.approx(h - 1)  # step 0 from state 0 costs 0, then 1 per step
    np.testing.assert_allclose(values[:, 5], np.arange(h, -1, -1))


def test_constants_are_consistent():
    assert 1 <= PAD_RUN < LONG_RUN


# ----------------------------------------------------------------------------- DP planners


def best_first_dense(primary, secondary, tol, group):
    """The DP planners' fill order before the sparse fill (one lexsort)."""
    by_value = np.argsort(-primary, kind="stable")
    ranked = primary[by_value]
    step = np.empty(primary.size, dtype=bool)
    step[0] = True
    np.greater(ranked[:-1] - ranked[1:], tol, out=step[1:])
    level = np.empty(primary.size, dtype=np.int64)
    level[by_value] = np.cumsum(step)
    return np.lexsort((-secondary, level, group))


def _fixed_and_sorted(lower, upper, group, remaining):
    """The order-free part of every row and the successors that need sorting (dense)."""
    sizes = np.bincount(group)[group]
    columns, alone = np.flatnonzero(sizes > 1), np.flatnonzero(sizes == 1)
    base = np.array(lower)
    base[:, :, alone] += np.clip(remaining[:, :, group[alone]], 0.0,
                                 (upper - lower)[:, :, alone])
    base[:, :, columns] = 0.0
    return base, columns


def dense_rows(lower, upper, group, remaining, columns, order):
    """(S·A, n): the fill of the sorted successors ``columns`` in ``order``, dense."""
    n_rows = lower.shape[0] * lower.shape[1]
    labels, local = np.unique(group[columns], return_inverse=True)
    return dense_fill(lower.reshape(n_rows, -1)[:, columns],
                      upper.reshape(n_rows, -1)[:, columns], local.ravel(),
                      remaining.reshape(n_rows, -1)[:, labels], order)


def greedy_dense(reward, cost, horizon, lower, upper, group, remaining, lam, start):
    """The DP planners' backward induction for one λ before the sparse fill: every step's
    fill over all S successors, dense. Returns the actions (H, S), the start distribution and
    its (reward, cost)."""
    n_s, n_a = reward.shape
    w_p, w_s = ((np.array([0.0, -1.0]), np.array([1.0, 0.0])) if np.isinf(lam)
                else (np.array([1.0, -lam]), np.array([0.0, -1.0])))
    signal = np.stack([reward, cost], axis=-1)
    tol = TIE_RTOL * (1.0 + horizon * (np.abs(signal) @ np.abs(w_p)).max())
    base, columns = _fixed_and_sorted(lower, upper, group, remaining)
    values = np.zeros((n_s, 2))
    actions = np.empty((horizon, n_s), dtype=np.int64)
    for t in range(horizon - 1, -1, -1):
        rows = base.reshape(n_s * n_a, n_s).copy()
        if columns.size:
            v = values[columns]
            order = best_first_dense(v @ w_p, v @ w_s, tol, group[columns])
            rows[:, columns] = dense_rows(lower, upper, group, remaining, columns, order)
        q = signal + (rows @ values).reshape(n_s, n_a, 2)
        keys = q @ np.stack([w_p, w_s], axis=1)
        tied = keys[..., 0] >= keys[..., 0].max(axis=1, keepdims=True) - tol
        act = np.argmax(np.where(tied, keys[..., 1], -np.inf), axis=1)
        actions[t] = act
        values = q[np.arange(n_s), act]
    if "initial" in start:
        mu = start["initial"]
    else:
        blocks = start["start_blocks"]
        order = best_first_dense(values @ w_p, values @ w_s, tol, blocks)
        first = order[np.searchsorted(blocks[order], blocks[order]) == np.arange(n_s)]
        mu = np.zeros(n_s)
        mu[first] = start["block_initial"][blocks[first]]
    return actions, mu, mu @ values


def plan_model_dense(args, vertex):
    """(H, S, A, S): a plan's model from its fill orders, dense."""
    reward, _, horizon, lower, upper, group, remaining = args
    n_s, n_a = reward.shape
    base, columns = _fixed_and_sorted(lower, upper, group, remaining)
    model = np.empty((horizon, n_s * n_a, n_s))
    for t in range(horizon):
        model[t] = base.reshape(n_s * n_a, n_s)
        if columns.size:
            model[t][:, columns] = dense_rows(lower, upper, group, remaining, columns,
                                              vertex.fills[t].order)
    return model.reshape(horizon, n_s, n_a, n_s)


def dp_case(seed: int):
    """A random box problem for the planners (LP2's one block, or LP4's block sums)."""
    _, cs, model, initial, costs, kind = random_case(seed)
    rng = np.random.default_rng(20_000 + seed)
    n_s, n_a = cs.n_states, cs.n_actions
    tighten = seed % 2 == 1
    box = cs.within_abstraction(model) if tighten else cs
    lower, upper = np.asarray(box.lower), np.asarray(box.upper)
    if tighten:
        group = model.phi
        remaining = model.transitions[model.phi] - block_sums(lower, group, model.n_abstract)
    else:
        group = np.zeros(n_s, dtype=np.int64)
        remaining = (1.0 - lower.sum(axis=-1))[..., None]
    start = ({"initial": initial} if initial is not None
             else {"start_blocks": model.phi, "block_initial": model.initial})
    reward = np.round(rng.random((n_s, n_a)), 1)  # ties between actions and successors
    args = (reward, costs, model.horizon, lower, upper, group, remaining)
    problem = Problem(reward, costs, model.horizon, lower=lower, upper=upper,
                      fill_group=group, remaining=remaining, **start)
    return problem, args, start, rng


def best_first_by_hand(primary, secondary, tol, group):
    """The fill order from its definition, one value at a time: walk the values in
    decreasing order, start a new level wherever the gap to the previous value exceeds
    ``tol``, then sort by (group, level, −secondary, index)."""
    level = np.empty(primary.size, dtype=np.int64)
    previous, current = None, 0
    for i in sorted(range(primary.size), key=lambda i: -primary[i]):
        if previous is not None and previous - primary[i] > tol:
            current += 1
        level[i], previous = current, primary[i]
    return np.lexsort((np.arange(primary.size), -secondary, level, group))


def test_best_first_is_the_lexicographic_order_whatever_the_hint():
    """Exact ties, ties within the tolerance (chains of them), no ties and one value; the
    hint (the previous step's order) only speeds the sort up."""
    rng = np.random.default_rng(7)
    tol = 1e-9
    kinds = {"exact ties": 0, "near ties": 0, "no ties": 0}
    for trial in range(300):
        n = int(rng.integers(1, 60))
        group = rng.integers(0, int(rng.integers(1, 6)), size=n)  # not contiguous
        kind = list(kinds)[trial % 3]
        if kind == "exact ties":
            primary = np.round(rng.random(n), 1)
        elif kind == "near ties":  # ties a few ulps apart and chains of steps below tol
            primary = (np.round(rng.random(n), 1)
                       + rng.integers(0, 3, size=n) * 0.4 * tol
                       + rng.integers(-2, 3, size=n) * 1e-16)
        else:
            primary = rng.random(n)
        secondary = np.round(rng.random(n), 1)  # equal secondaries leave it to the index
        expected = best_first_by_hand(primary, secondary, tol, group)
        kinds[kind] += int(np.unique(np.round(primary, 6)).size < n or kind == "no ties")
        for hint in (None, expected, expected[::-1].copy(), rng.permutation(n)):
            order = _best_first(primary, secondary, tol, group, hint)
            np.testing.assert_array_equal(order, expected, err_msg=f"{trial} {kind}")
    everything_tied = _best_first(np.zeros(5), np.zeros(5), tol, np.array([1, 0, 1, 0, 0]))
    np.testing.assert_array_equal(everything_tied, [1, 3, 4, 0, 2])
    assert all(kinds.values()), kinds


@pytest.mark.parametrize("lam", [0.0, 0.6, np.inf])
def test_dp_induction_equals_the_dense_one(lam, any_size):
    """The same optimum as the dense induction, and mostly the same plan; the plan's model
    and state distributions from the sparse form equal the dense ones.

    Successors or actions that tie exactly in both objectives are ordered by the last bits
    of their values, which the two summation orders round differently: there the plans may
    differ, their values not.
    """
    same = 0
    for seed in range(0, 300, 2 if lam == 0.6 else 3):
        problem, args, start, rng = dp_case(seed)
        actions, mu, (reward, cost) = greedy_dense(*args, lam, start)
        vertex = greedy(problem, lam)
        same += np.array_equal(vertex.actions, actions) and np.array_equal(vertex.start, mu)
        assert (vertex.reward, vertex.cost) == pytest.approx((reward, cost), abs=1e-12), seed
        model = plan_model_dense(args, vertex)
        np.testing.assert_allclose(MixedModel(problem, vertex).dense(), model, atol=1e-15)
        h, n_s = vertex.actions.shape
        dist = [vertex.start]
        for t in range(h):
            dist.append(dist[-1] @ model[t, np.arange(n_s), vertex.actions[t]])
        np.testing.assert_allclose(distributions(problem, vertex), dist, atol=1e-14)
    assert same >= 0.95 * len(range(0, 300, 2 if lam == 0.6 else 3))


def test_mixed_models_evaluate_and_expand_as_the_dense_mixture(any_size):
    for seed in range(0, 300, 3):
        problem, args, start, rng = dp_case(seed)
        hi, lo = greedy(problem, np.inf), greedy(problem, 0.0)
        model_hi, model_lo = plan_model_dense(args, hi), plan_model_dense(args, lo)
        h, n_s = hi.actions.shape
        alpha = rng.random((h, n_s)) * (rng.random((h, n_s)) < 0.8)
        mixed = np.array(model_hi)
        t, s = np.indices((h, n_s))
        a = alpha[..., None]
        mixed[t, s, lo.actions] = (a * model_lo[t, s, lo.actions]
                                   + (1 - a) * model_hi[t, s, lo.actions])
        both = MixedModel(problem, hi, lo, alpha)
        np.testing.assert_allclose(both.dense(), mixed, atol=1e-15, err_msg=str(seed))
        policy = rng.dirichlet(np.ones(problem.n_actions), size=(h, n_s))
        reward, cost = rng.random((2, n_s, problem.n_actions))
        mu = rng.dirichlet(np.ones(n_s))
        expected = evaluate_plan(policy, mixed, reward, cost, mu)
        assert both.evaluate(policy, reward, cost, mu) == pytest.approx(expected, abs=1e-12)


def test_within_abstraction_is_the_set_the_constructor_builds_and_is_reused():
    """The tightened set is assembled without the constructor's checks; it has the fields
    the constructor gives the same bounds, and a second call with the same model returns
    it again (another model gets its own)."""
    for seed in range(0, 300, 5):
        _, cs, model, *_ = random_case(seed)
        tight = cs.within_abstraction(model)
        rebuilt = ConfidenceSet(tight.lower, tight.upper, reward=cs.reward, cost=cs.cost,
                                terminal=cs.terminal)
        for name in ("lower", "upper", "estimate", "reward", "cost", "terminal"):
            np.testing.assert_array_equal(getattr(tight, name), getattr(rebuilt, name),
                                          err_msg=f"{name} (seed {seed})")
            assert not getattr(tight, name).flags.writeable
        assert cs.within_abstraction(model) is tight
        other = AbstractSafetyModel(model.phi, model.transitions, model.costs, model.initial,
                                    model.horizon, cost_bound=model.cost_bound)
        assert cs.within_abstraction(other) is not tight


def test_fill_order_is_the_lexicographic_order_with_narrowed_groups():
    rng = np.random.default_rng(7)
    for n, n_groups in ((1, 1), (50, 3), (2000, 40), (300, 40000)):
        values = np.round(rng.random(n), 1)  # many ties, broken by index
        groups = rng.integers(0, n_groups, n)
        expected = np.lexsort((np.arange(n), -values, groups))
        narrowed = narrow_groups(groups)
        assert narrowed.dtype == (np.int16 if n_groups < 2**15 else groups.dtype)
        np.testing.assert_array_equal(fill_order(values, narrowed), expected)
        np.testing.assert_array_equal(fill_order(values, groups), expected)

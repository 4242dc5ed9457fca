"""Backward induction for one Lagrange multiplier, and exact evaluation of its plans.

A :class:`Problem` is a finite-horizon CMDP whose transitions are either known (LP1) or
chosen, jointly with the policy, from a rectangular set: per (s, a) a box
``lower <= P(·|s,a) <= upper`` on the simplex, optionally with the mass of each successor
block fixed (the known block sums of docs/design.md §5). For a multiplier λ the planner
maximises R − λC over policies *and* transitions; in a box the inner maximum of ``p · W`` is
the greedy fill: start at ``lower`` and give the remaining mass of each block to its
successors in decreasing order of W (the fill of the certifier's
:func:`~safe_shield.certify.robust_cost`, which maximises cost instead, and the same
:class:`~safe_shield.intervals.SparseBoxes` does it). The result is a :class:`Vertex`: a
deterministic policy with its model, a vertex of the LP's polytope.

Everything is vectorised over states, actions and successors; the only Python loops are over
t. What does not depend on the order is stored once: the known model, and a successor alone
in its block (its probability is its block's mass, clipped to its box), as a sparse matrix
once S is large; only successors in blocks of two or more are sorted, one sort per step, and
their fill costs work in the successors that can carry mass (``SparseBoxes``). A step whose
fill order equals the previous step's reuses that fill. Plans and their mixtures are
evaluated and propagated in the same form; a dense model (H, S, A, S) is only built when
asked for (:meth:`MixedModel.dense`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import numpy as np
import scipy.sparse as sp

from ..intervals import BoxFill, BoxTable, SparseBoxes

__all__ = [
    "MixedModel",
    "Problem",
    "Vertex",
    "distributions",
    "evaluate_plan",
    "greedy",
]

#: Two actions whose primary Q-values differ by less than this times the largest one-step
#: magnitude times H count as tied and are separated by the secondary objective. Sums of
#: equal returns in another order differ by a few ulps (~1e-16 relative); a tie taken within
#: the margin costs at most that much of the primary objective per step.
TIE_RTOL = 1e-12

#: Fixed parts with more entries than this are stored as a sparse matrix (below it a dense
#: product is faster than scipy's overhead).
DENSE_LIMIT = 1 << 16


def _matrix(matrix: np.ndarray | sp.spmatrix) -> np.ndarray | sp.csr_matrix:
    """An (m, n) matrix, dense or scipy sparse, as a dense array when small, else as CSR."""
    if matrix.shape[0] * matrix.shape[1] <= DENSE_LIMIT:
        # scipy has no stubs here, so issparse does not narrow the union.
        dense = matrix.toarray() if sp.issparse(matrix) else matrix  # type: ignore[union-attr]
        return np.ascontiguousarray(dense, dtype=np.float64)
    return sp.csr_matrix(matrix, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Problem:
    """A planning problem: what backward induction needs, validated by the caller.

    - ``reward``, ``cost`` (S, A);
    - start: ``initial`` (S,), or (``start_blocks`` (S,), ``block_initial`` (B,)) when only
      the start's block sums are known and the planner picks the start within each block;
    - dynamics: ``transitions`` (S, A, S) when known, else ``lower`` and ``upper`` (S, A, S)
      with ``fill_group`` (S,) the block of each successor and ``remaining`` (S, A, G) the
      mass each block receives above ``lower`` (one group: 1 − Σ lower); or the boxes by
      their support, ``table`` (:class:`~safe_shield.intervals.BoxTable`, with its own blocks
      and masses), which never builds an (S, A, S) array. ``transitions`` may also be an
      (S·A, S) scipy sparse matrix.

    Rows of the derived arrays are the pairs (s, a) in state-major order, s·A + a.
    """

    reward: np.ndarray
    cost: np.ndarray
    horizon: int
    initial: np.ndarray | None = None
    start_blocks: np.ndarray | None = None
    block_initial: np.ndarray | None = None
    transitions: np.ndarray | None = None
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    fill_group: np.ndarray | None = None
    remaining: np.ndarray | None = None
    table: BoxTable | None = None
    # Derived (see __post_init__): the order-free part of every row as an (S·A, S) matrix
    # (None: zero), the sorted successors' columns, their blocks and their SparseBoxes.
    _base: np.ndarray | sp.csr_matrix | None = field(init=False, repr=False, default=None)
    _signal: np.ndarray = field(init=False, repr=False)
    _sorted: np.ndarray = field(init=False, repr=False)
    _groups: np.ndarray | None = field(init=False, repr=False, default=None)
    _boxes: SparseBoxes | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        n_s, n_a = self.reward.shape
        n_rows = n_s * n_a
        set_ = object.__setattr__
        base = None
        if self.transitions is not None:
            base = _matrix(self.transitions if sp.issparse(self.transitions)
                           else np.asarray(self.transitions).reshape(n_rows, n_s))
            columns = np.zeros(0, dtype=np.int64)
        elif self.table is not None:
            fixed, columns, boxes = self.table.split()
            base = None if fixed is None else _matrix(fixed)
            set_(self, "_boxes", boxes)
            set_(self, "_groups", self.table.groups[columns])
        else:
            group = np.asarray(self.fill_group)
            lower = np.asarray(self.lower, dtype=np.float64)
            upper = np.asarray(self.upper, dtype=np.float64)
            remaining = np.asarray(self.remaining, dtype=np.float64)
            columns = np.flatnonzero(np.bincount(group)[group] > 1)
            alone = np.flatnonzero(np.bincount(group)[group] == 1)
            if alone.size:
                lo, room = lower[:, :, alone], upper[:, :, alone] - lower[:, :, alone]
                fixed = np.zeros((n_rows, n_s))
                fixed[:, alone] = (lo + np.clip(remaining[:, :, group[alone]], 0.0, room)
                                   ).reshape(n_rows, -1)
                base = _matrix(fixed)
            if columns.size:
                whole = columns.size == n_s
                lo = lower if whole else lower[:, :, columns]
                up = upper if whole else upper[:, :, columns]
                set_(self, "_boxes", SparseBoxes.from_dense(
                    lo.reshape(n_rows, -1), up.reshape(n_rows, -1), group[columns],
                    remaining.reshape(n_rows, -1)))
            set_(self, "_groups", group[columns])
        set_(self, "_base", base)
        set_(self, "_signal", np.stack([self.reward, self.cost], axis=-1).astype(np.float64))
        set_(self, "_sorted", columns)

    @property
    def n_states(self) -> int:
        """Number of ground states S."""
        return self.reward.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return self.reward.shape[1]

    @property
    def chooses_model(self) -> bool:
        """Whether the planner chooses the transitions (a box problem: LP2, LP4)."""
        return self.transitions is None

    def fixed_part(self, values: np.ndarray) -> np.ndarray:
        """(S·A, k): the order-free part of every row times ``values`` (S, k)."""
        if self._base is None:
            return np.zeros((self.n_states * self.n_actions, values.shape[1]))
        return np.asarray(self._base @ values)

    def fixed_push(self, weights: np.ndarray) -> np.ndarray:
        """(S,): ``Σ_rows weights[row] ·`` the order-free part of the row."""
        if self._base is None:
            return np.zeros(self.n_states)
        return np.asarray(self._base.T @ weights).ravel()

    def fixed_rows(self, rows: np.ndarray) -> np.ndarray:
        """(m, S): the order-free part of the rows ``rows`` as a dense array."""
        if self._base is None:
            return np.zeros((rows.size, self.n_states))
        part = self._base[rows]
        return part.toarray() if sp.issparse(part) else np.array(part)


@dataclass(frozen=True, eq=False)
class Vertex:
    """A deterministic plan: ``actions`` (H, S), the ``start`` distribution (S,), its
    expected ``reward`` and ``cost`` from that start, and the multiplier ``lam`` it is optimal
    for (inf: the least cost). ``fills[t]`` is the :class:`~safe_shield.intervals.BoxFill` of
    the sorted successors at step t (None where nothing is sorted)."""

    actions: np.ndarray
    start: np.ndarray
    reward: float
    cost: float
    lam: float
    fills: list[BoxFill] | None = field(default=None, repr=False)

    def lagrangian(self, lam: float) -> float:
        """R − λC of this plan (its line under the dual function)."""
        return self.reward - lam * self.cost


def _weights(lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Primary and secondary weights on (R, C).

    A finite λ maximises R − λC and breaks ties towards the least cost, which gives the plan
    optimal just right of λ; λ = inf minimises C and breaks ties towards the largest reward.
    """
    if np.isinf(lam):
        return np.array([0.0, -1.0]), np.array([1.0, 0.0])
    return np.array([1.0, -float(lam)]), np.array([0.0, -1.0])


def _combine(x: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``x[..., 0] · weights[0] + x[..., 1] · weights[1]`` (faster than ``x @ weights``),
    skipping the products by 0 and 1 of :func:`_weights` (which change no value)."""
    first, second = float(weights[0]), float(weights[1])
    if first == 0.0:
        return second * x[..., 1]
    if second == 0.0:
        return first * x[..., 0]
    if first == 1.0:
        return x[..., 0] + second * x[..., 1]
    return first * x[..., 0] + second * x[..., 1]


def _best_first(primary: np.ndarray, secondary: np.ndarray, tol: float,
                group: np.ndarray, hint: np.ndarray | None = None) -> np.ndarray:
    """Indices sorted by ``group``, then decreasing ``primary``, ties by decreasing
    ``secondary``, then by index.

    Values of ``primary`` closer than ``tol`` to their neighbour in sorted order count as
    tied (they get one *level*): states with equal values in exact arithmetic (e.g. the
    least cost to go of two ground states of one block) differ by a few ulps in floating
    point, and the secondary objective must decide between them. The answer is
    ``np.lexsort((-secondary, level, group))``. ``hint``, a permutation close to it (the
    previous step's order: the ranking changes little from one step to the next), only
    makes the sort faster.

    Done as: one sort by value, in any order among equal values (they share a level
    whatever their order); one sort by (group, level), from ``hint`` when given (a stable
    sort of nearly sorted keys is close to linear); and a lexicographic sort of only the
    runs of equal (group, level), by secondary and index.
    """
    n = primary.size
    group = np.asarray(group, dtype=np.int64)
    by_value = np.argsort(-primary)
    ranked = primary[by_value]
    step = np.empty(n, dtype=bool)
    step[:1] = True
    np.greater(ranked[:-1] - ranked[1:], tol, out=step[1:])
    level = np.empty(n, dtype=np.int64)
    level[by_value] = np.cumsum(step)
    key = group * (n + 1) + level
    if hint is None:
        order = np.argsort(key)
    else:
        order = hint[np.argsort(key[hint], kind="stable")]
    sorted_key = key[order]
    same = sorted_key[1:] == sorted_key[:-1]
    if same.any():  # each run of one (group, level) in order of secondary, then index
        tied = np.zeros(n, dtype=bool)
        tied[1:] = same
        tied[:-1] |= same
        at = np.flatnonzero(tied)
        members = order[at]
        order[at] = members[np.lexsort((members, -secondary[members], sorted_key[at]))]
    return order


def _first_of_group(sorted_group: np.ndarray) -> np.ndarray:
    """For each position of a sorted group array, the position where its group starts."""
    return np.searchsorted(sorted_group, sorted_group)


def greedy(problem: Problem, lam: float) -> Vertex:
    """The deterministic plan maximising R − λC (λ >= 0, or inf for the least cost).

    Ties (within :data:`TIE_RTOL`) between actions, in the fill order and between start
    states are broken lexicographically (:func:`_weights`), so the plan's cost is
    non-increasing in λ.
    """
    w_primary, w_secondary = _weights(lam)
    h, n_s, n_a = problem.horizon, problem.n_states, problem.n_actions
    signal = problem._signal  # (S, A, 2): reward and cost
    # |Q| never exceeds H times the largest one-step |primary|: one tolerance for all steps.
    tol = TIE_RTOL * (1.0 + h * (np.abs(signal) @ np.abs(w_primary)).max())
    values = np.zeros((n_s, 2))  # columns: expected reward and cost to go
    actions = np.empty((h, n_s), dtype=np.int64)
    first_row = np.arange(n_s) * n_a
    columns = problem._sorted
    every_column = columns.size == n_s and np.array_equal(columns, np.arange(n_s))
    boxes = problem._boxes
    fills: list | None = [None] * h if boxes is not None else None
    last_v, fill, filled = None, None, None
    for t in range(h - 1, -1, -1):
        q = None if problem._base is None else problem.fixed_part(values)  # (S·A, 2)
        if boxes is not None:
            v = values if every_column else values.take(columns, axis=0)
            # Unchanged values (e.g. the zeros of terminal states) keep the order and the
            # fill's value.
            if last_v is None or not np.array_equal(v, last_v):
                order = _best_first(_combine(v, w_primary), _combine(v, w_secondary), tol,
                                    cast(np.ndarray, problem._groups),  # set with the boxes
                                    None if fill is None else fill.order)
                if fill is None or not np.array_equal(order, fill.order):
                    fill = boxes.fill(order)
                filled = fill.apply(v)
            last_v = v
            filled = cast(np.ndarray, filled)  # set at the first step, kept while v is unchanged
            q = filled if q is None else q + filled
            cast(list, fills)[t] = fill  # a list when there are boxes
        elif q is None:
            q = np.zeros((n_s * n_a, 2))
        q = signal + q.reshape(n_s, n_a, 2)
        primary = _combine(q, w_primary)  # (S, A)
        secondary = _combine(q, w_secondary)
        # The best primary value per state, one action at a time: a reduction along a short
        # last axis is several times slower.
        best = primary[:, 0]
        for a in range(1, n_a):
            best = np.maximum(best, primary[:, a])
        tied = primary >= (best - tol)[:, None]
        act = np.argmax(np.where(tied, secondary, -np.inf), axis=1)
        actions[t] = act
        values = q.reshape(n_s * n_a, 2).take(first_row + act, axis=0)
    start = _start(problem, values, w_primary, w_secondary, tol)
    reward, cost = start @ values
    return Vertex(actions, start, float(reward), float(cost), float(lam), fills)


def _start(problem: Problem, values: np.ndarray, w_primary: np.ndarray,
           w_secondary: np.ndarray, tol: float) -> np.ndarray:
    """The start distribution: μ, or each block's mass on its best ground state."""
    if problem.initial is not None:
        return problem.initial
    # Without μ the caller gave the start blocks and their masses.
    blocks = cast(np.ndarray, problem.start_blocks)
    block_initial = cast(np.ndarray, problem.block_initial)
    order = _best_first(values @ w_primary, values @ w_secondary, tol, blocks)
    sorted_blocks = blocks[order]
    first = order[_first_of_group(sorted_blocks) == np.arange(order.size)]
    start = np.zeros(problem.n_states)
    start[first] = block_initial[blocks[first]]
    return start


def _rows(actions: np.ndarray, n_actions: int) -> np.ndarray:
    """The row s·A + a(s) of each state's action."""
    return np.arange(actions.size) * n_actions + actions


def distributions(problem: Problem, vertex: Vertex) -> np.ndarray:
    """(H + 1, S): the state distribution at each step of a deterministic plan."""
    h, n_s, n_a = problem.horizon, problem.n_states, problem.n_actions
    dist = np.empty((h + 1, n_s))
    dist[0] = vertex.start
    weights = np.zeros(n_s * n_a)
    for t in range(h):
        chosen = _rows(vertex.actions[t], n_a)
        weights[chosen] = dist[t]
        dist[t + 1] = problem.fixed_push(weights)
        if vertex.fills is not None:
            dist[t + 1, problem._sorted] += vertex.fills[t].push(weights)
        weights[chosen] = 0.0
    return dist


@dataclass(frozen=True, eq=False)
class MixedModel:
    """The transition model (H, S, A, S) of a plan ``hi``, with the pairs that plan ``lo``
    takes mixed in: where ``lo`` takes a, ``P_t(·|s,a) = α_t(s) P^lo + (1 − α_t(s)) P^hi``.

    Kept in the plans' own (sparse) form: :meth:`evaluate` evaluates a policy on it in
    O(H · fill) and :meth:`dense` builds the (H, S, A, S) array.
    """

    problem: Problem
    hi: Vertex
    lo: Vertex | None = None
    alpha: np.ndarray | None = None  # (H, S)

    def _q(self, t: int, values: np.ndarray) -> np.ndarray:
        """(S·A, 2): ``P_t(·|s,a) · values`` for every pair."""
        problem = self.problem
        q = problem.fixed_part(values)
        if self.hi.fills is None:
            return q
        v = values[problem._sorted]
        fixed = q
        q = q + self.hi.fills[t].apply(v)
        if self.lo is not None:
            chosen = _rows(self.lo.actions[t], problem.n_actions)
            # lo's fills and α are set with lo (a plan of the same problem).
            lo_q = fixed[chosen] + cast(list, self.lo.fills)[t].apply(v)[chosen]
            a = cast(np.ndarray, self.alpha)[t][:, None]
            q[chosen] = a * lo_q + (1.0 - a) * q[chosen]
        return q

    def evaluate(self, policy: np.ndarray, reward: np.ndarray, cost: np.ndarray,
                 start: np.ndarray) -> tuple[float, float]:
        """Exact expected (reward, cost) of ``policy`` (H, S, A) from ``start`` on this model
        (the recursion of :func:`evaluate_plan`)."""
        problem = self.problem
        n_s, n_a = problem.n_states, problem.n_actions
        signal = np.stack([reward, cost], axis=-1)  # (S, A, 2)
        values = np.zeros((n_s, 2))
        for t in range(problem.horizon - 1, -1, -1):
            q = signal + self._q(t, values).reshape(n_s, n_a, 2)
            values = np.einsum("sa,sac->sc", policy[t], q)
        reward_total, cost_total = start @ values
        return float(reward_total), float(cost_total)

    def dense(self) -> np.ndarray:
        """The model as an (H, S, A, S) array: a new array, or a read-only broadcast when
        every fill is the same whatever the order."""
        problem = self.problem
        h, n_s, n_a = problem.horizon, problem.n_states, problem.n_actions
        all_rows = np.arange(n_s * n_a)
        fixed = problem.fixed_rows(all_rows)
        if self.hi.fills is None:
            return np.broadcast_to(fixed.reshape(n_s, n_a, n_s), (h, n_s, n_a, n_s))
        columns = problem._sorted
        model = np.empty((h, n_s * n_a, n_s))
        for t in range(h):
            model[t] = fixed
            model[t][:, columns] += self.hi.fills[t].dense(all_rows)
            if self.lo is not None:
                chosen = _rows(self.lo.actions[t], n_a)
                lo_rows = fixed[chosen]
                lo_rows[:, columns] += cast(list, self.lo.fills)[t].dense(chosen)
                a = cast(np.ndarray, self.alpha)[t][:, None]
                model[t][chosen] = a * lo_rows + (1.0 - a) * model[t][chosen]
        return model.reshape(h, n_s, n_a, n_s)


def evaluate_plan(policy: np.ndarray, transitions: np.ndarray, reward: np.ndarray,
                  cost: np.ndarray, start: np.ndarray) -> tuple[float, float]:
    """Exact expected (reward, cost) of ``policy`` (H, S, A) from ``start`` (S,).

    ``transitions`` is (S, A, S), or (H, S, A, S) for a model that changes with t (the models
    LP2 and LP4 choose do: each step has its own box). Same recursion as
    :func:`safe_shield.evaluation.evaluate`, which takes stationary models only.
    """
    h, n_s, n_a = policy.shape
    timed = np.ndim(transitions) == 4
    signal = np.stack([reward, cost], axis=-1)  # (S, A, 2)
    values = np.zeros((n_s, 2))
    for t in range(h - 1, -1, -1):
        p = transitions[t] if timed else transitions
        q = signal + (p.reshape(n_s * n_a, n_s) @ values).reshape(n_s, n_a, 2)
        values = np.einsum("sa,sac->sc", policy[t], q)
    reward_total, cost_total = start @ values
    return float(reward_total), float(cost_total)

"""The paper's constraint groups C1-C12, each written once over the occupancy blocks.

Occupancies (paper §2.1, §3.3): ``y[t, s, a]`` state-action, ``x[t, s, a, s']`` transition,
``z[t, s̄, a]`` abstract state-action. Time is 0-based here; the paper counts from 1.
"""

from __future__ import annotations

from typing import Protocol, cast

import numpy as np

from ..tolerances import BOX_ATOL
from .formulation import LinearProgram, VariableBlock

__all__ = [
    "Occupancies",
    "abstract_flow",
    "abstraction_link",
    "box_rows_needed",
    "cost_bound",
    "fix_unreachable",
    "fixed_policy",
    "flow_conservation",
    "initial_distribution",
    "known_block_sums",
    "occupancy_link",
    "reachable",
    "start_bounds",
    "transition_box",
]


class _Blocks(Protocol):
    """What C4 and C11 read of the occupancy blocks: :class:`Occupancies`, or a stand-in that
    holds z alone (the one-to-one LP4)."""

    @property
    def horizon(self) -> int: ...

    @property
    def n_states(self) -> int: ...

    @property
    def n_actions(self) -> int: ...

    @property
    def y(self) -> VariableBlock: ...

    @property
    def z(self) -> VariableBlock | None: ...


class Occupancies:
    """The variable blocks y, x and (with an abstraction) z of one LP."""

    def __init__(self, lp: LinearProgram, horizon: int, n_states: int, n_actions: int,
                 n_abstract: int | None = None) -> None:
        self.horizon, self.n_states, self.n_actions = horizon, n_states, n_actions
        self.y = lp.add_variables("y", (horizon, n_states, n_actions), ("t", "s", "a"))
        self.x = lp.add_variables(
            "x", (horizon, n_states, n_actions, n_states), ("t", "s", "a", "s2")
        )
        self.z = None
        if n_abstract is not None:
            self.z = lp.add_variables("z", (horizon, n_abstract, n_actions), ("t", "sbar", "a"))


def reachable(initial_support: np.ndarray, support: np.ndarray, horizon: int) -> np.ndarray:
    """(H + 1, N) mask of states that can carry flow at each step.

    ``initial_support`` (N,) bool, ``support`` (N, A, N) bool: transitions that may have
    positive probability. Flow into any other state is zero in every feasible solution.
    """
    live = np.zeros((horizon + 1, initial_support.size), dtype=bool)
    live[0] = initial_support
    successors = cast(np.ndarray, support.any(axis=1))  # (N, N)
    for t in range(horizon):
        live[t + 1] = successors[live[t]].any(axis=0)
    return live


def fix_unreachable(lp: LinearProgram, occ: Occupancies, live: np.ndarray) -> None:
    """Fix y, x (and z) to 0 for ground states outside ``live`` ((H + 1, S) mask)."""
    dead = ~live[:-1]  # (H, S)
    lp.fix_zero(occ.y, np.broadcast_to(dead[:, :, None], occ.y.shape))
    dead_x = dead[:, :, None, None] | ~live[1:, None, None, :]
    lp.fix_zero(occ.x, np.broadcast_to(dead_x, occ.x.shape))


def _grid(*shape: int) -> np.ndarray:
    """All index tuples of ``shape`` as an (N, len(shape)) array, C order."""
    return np.indices(shape).reshape(len(shape), -1).T


def cost_bound(lp: LinearProgram, name: str, block: VariableBlock, costs: np.ndarray,
               bound: float) -> None:
    """C1 / C6 / C9: ``Σ_{t,s,a} block[t,s,a] · costs[s,a] <= bound``."""
    coef = np.broadcast_to(np.asarray(costs, dtype=np.float64), block.shape).ravel()
    lp.add_constraints(name, np.zeros(block.size, dtype=np.int64), block.columns().ravel(), coef,
                       [-np.inf], [bound], np.zeros((1, 0)), (), "expected cost <= cost bound")


def occupancy_link(lp: LinearProgram, occ: Occupancies) -> None:
    """C2: ``y_t(s,a) = Σ_{s'} x_t(s,a,s')``."""
    h, n_s, n_a = occ.horizon, occ.n_states, occ.n_actions
    n = h * n_s * n_a
    rows = np.arange(n)
    x_cols = occ.x.columns().reshape(n, n_s)
    lp.add_constraints(
        "C2",
        np.concatenate([rows, np.repeat(rows, n_s)]),
        np.concatenate([occ.y.columns().ravel(), x_cols.ravel()]),
        np.concatenate([np.ones(n), -np.ones(n * n_s)]),
        np.zeros(n), np.zeros(n), _grid(h, n_s, n_a), ("t", "s", "a"),
        "state-action occupancy equals its outgoing transition occupancy",
    )


def flow_conservation(lp: LinearProgram, occ: Occupancies) -> None:
    """C3: ``Σ_{s°,a°} x_{t-1}(s°,a°,s) = Σ_a y_t(s,a)`` for t >= 1."""
    h, n_s = occ.horizon, occ.n_states
    if h < 2:
        return
    # Row (t-1)*S + s' collects the inflow into s' at t and the outflow of s' at t.
    x_cols = occ.x.columns()[:-1]  # (H-1, S, A, S)
    x_rows = (np.arange(h - 1)[:, None, None, None] * n_s + np.arange(n_s)[None, None, None, :])
    x_rows = np.broadcast_to(x_rows, x_cols.shape)
    y_cols = occ.y.columns()[1:]  # (H-1, S, A)
    y_rows = np.broadcast_to(
        (np.arange(h - 1)[:, None, None] * n_s + np.arange(n_s)[None, :, None]), y_cols.shape
    )
    n = (h - 1) * n_s
    index = _grid(h - 1, n_s)
    index[:, 0] += 1
    lp.add_constraints(
        "C3",
        np.concatenate([x_rows.ravel(), y_rows.ravel()]),
        np.concatenate([x_cols.ravel(), y_cols.ravel()]),
        np.concatenate([np.ones(x_cols.size), -np.ones(y_cols.size)]),
        np.zeros(n), np.zeros(n), index, ("t", "s"), "flow conservation",
    )


def initial_distribution(lp: LinearProgram, occ: _Blocks, initial: np.ndarray | None,
                         phi: np.ndarray | None = None,
                         abstract_initial: np.ndarray | None = None) -> None:
    """C4: ``Σ_a y_0(s,a) = μ(s)``.

    When the ground μ is unknown (``initial=None``) only its abstract image is fixed:
    ``Σ_{s ∈ φ⁻¹(s̄)} Σ_a y_0(s,a) = μ̄(s̄)``, and the LP chooses the ground start.
    """
    n_s, n_a = occ.n_states, occ.n_actions
    cols = occ.y.columns()[0]
    if initial is not None:
        lp.add_constraints(
            "C4", np.repeat(np.arange(n_s), n_a), cols.ravel(), np.ones(n_s * n_a),
            initial, initial, _grid(n_s), ("s",), "initial state distribution",
        )
        return
    assert phi is not None and abstract_initial is not None
    n_abs = len(abstract_initial)
    lp.add_constraints(
        "C4", np.repeat(np.asarray(phi), n_a), cols.ravel(), np.ones(n_s * n_a),
        abstract_initial, abstract_initial, _grid(n_abs), ("sbar",),
        "initial distribution, known up to its abstract image",
    )


def start_bounds(lp: LinearProgram, occ: Occupancies, lower: np.ndarray, upper: np.ndarray,
                 phi: np.ndarray, abstract_initial: np.ndarray) -> None:
    """C4s: ``μ̄(φ(s))·lower(s) <= Σ_a y_0(s,a) <= μ̄(φ(s))·upper(s)``, the learned start set
    (bounds on μ(s | φ(s)), docs/design.md §3.5) on top of C4's abstract form."""
    n_s, n_a = occ.n_states, occ.n_actions
    mass = np.asarray(abstract_initial)[np.asarray(phi)]
    lp.add_constraints(
        "C4s", np.repeat(np.arange(n_s), n_a), occ.y.columns()[0].ravel(), np.ones(n_s * n_a),
        mass * lower, mass * upper, _grid(n_s), ("s",), "learned start set",
    )


def transition_box(lp: LinearProgram, name: str, occ: Occupancies, coefficient: np.ndarray,
                   *, lower: float, upper: float, keep: np.ndarray | None = None) -> None:
    """C5 / C7 / C8: ``lower <= x_t(s,a,s') - coefficient[s,a,s'] · y_t(s,a) <= upper``.

    C5 is the equality with P (lower = upper = 0); C7 the upper box (P̂ + e^P, upper = 0);
    C8 the lower box (P̂ − e^P, lower = 0). ``keep`` (S, A, S) selects the rows to write
    (default all); see :func:`box_rows_needed`.
    """
    h, n_s, n_a = occ.horizon, occ.n_states, occ.n_actions
    coef = np.broadcast_to(np.asarray(coefficient, dtype=np.float64), (h, n_s, n_a, n_s))
    index = _grid(h, n_s, n_a, n_s)
    keep = (np.ones(index.shape[0], dtype=bool) if keep is None
            else np.broadcast_to(keep, coef.shape).ravel())
    n = int(keep.sum())
    rows = np.arange(n)
    y_cols = np.broadcast_to(occ.y.columns()[..., None], (h, n_s, n_a, n_s)).ravel()[keep]
    lp.add_constraints(
        name,
        np.concatenate([rows, rows]),
        np.concatenate([occ.x.columns().ravel()[keep], y_cols]),
        np.concatenate([np.ones(n), -coef.ravel()[keep]]),
        np.full(n, lower), np.full(n, upper), index[keep], ("t", "s", "a", "s2"),
        "transition occupancy against the transition model",
    )


def box_rows_needed(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Masks (S, A, S) of the C7 and C8 rows that are not implied by the others.

    With C2 (Σ_{s'} x = y) and x >= 0: a C8 row with ``lower = 0`` is implied; a C7 row is
    implied when ``upper(s') >= 1 − Σ_{s'' ≠ s'} lower(s'')``, because the kept C8 rows of the
    other successors already leave at most that much for s'. Only kept C8 rows are used in
    that argument, so dropping both kinds together stays exact. After a few visits of a
    deterministic pair only its one C8 row remains (paper preset), so LP4 on cliff walking
    shrinks from ~32,000 to a few thousand rows.
    """
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    others = lower.sum(axis=-1, keepdims=True) - lower
    # BOX_ATOL absorbs the rounding of 1 − (1 − 1/n) against 1/n; a row dropped inside that
    # margin relaxes the box by at most BOX_ATOL · y.
    return upper < 1.0 - others - BOX_ATOL, lower > 0.0


def known_block_sums(lp: LinearProgram, occ: Occupancies, phi: np.ndarray,
                     abstract_transitions: np.ndarray) -> None:
    """C5bar, the block-sum tightening (``docs/design.md §5``, not in the paper):
    ``Σ_{s' ∈ φ⁻¹(b)} x_t(s,a,s') = P̄(b|φ(s),a) · y_t(s,a)``."""
    h, n_s, n_a = occ.horizon, occ.n_states, occ.n_actions
    phi = np.asarray(phi)
    n_abs = abstract_transitions.shape[0]
    t, s, a, s2 = np.indices((h, n_s, n_a, n_s))
    x_rows = ((t * n_s + s) * n_a + a) * n_abs + phi[s2]
    y_rows = np.arange(h * n_s * n_a)[:, None] * n_abs + np.arange(n_abs)[None, :]
    y_cols = np.broadcast_to(occ.y.columns().reshape(-1, 1), y_rows.shape)
    mass = np.broadcast_to(abstract_transitions[phi][None], (h, n_s, n_a, n_abs))
    n = h * n_s * n_a * n_abs
    lp.add_constraints(
        "C5bar",
        np.concatenate([x_rows.ravel(), y_rows.ravel()]),
        np.concatenate([occ.x.columns().ravel(), y_cols.ravel()]),
        np.concatenate([np.ones(x_rows.size), -mass.ravel()]),
        np.zeros(n), np.zeros(n), _grid(h, n_s, n_a, n_abs), ("t", "s", "a", "sbar"),
        "successor mass per abstract state equals the known P̄",
    )


def abstraction_link(lp: LinearProgram, occ: Occupancies, phi: np.ndarray) -> None:
    """C10: ``z_t(s̄,a) = Σ_{s ∈ φ⁻¹(s̄)} y_t(s,a)``."""
    assert occ.z is not None
    h, n_s, n_a = occ.horizon, occ.n_states, occ.n_actions
    n_abs = occ.z.shape[1]
    n = h * n_abs * n_a
    z_rows = np.arange(n)
    t, s, a = np.indices((h, n_s, n_a))
    y_rows = (t * n_abs + np.asarray(phi)[s]) * n_a + a
    lp.add_constraints(
        "C10",
        np.concatenate([z_rows, y_rows.ravel()]),
        np.concatenate([occ.z.columns().ravel(), occ.y.columns().ravel()]),
        np.concatenate([np.ones(n), -np.ones(y_rows.size)]),
        np.zeros(n), np.zeros(n), _grid(h, n_abs, n_a), ("t", "sbar", "a"),
        "abstract occupancy is the sum of its ground occupancies",
    )


def abstract_flow(lp: LinearProgram, occ: _Blocks, abstract_transitions: np.ndarray) -> None:
    """C11: ``Σ_a z_t(s̄,a) = Σ_{s̄°,a°} P̄(s̄|s̄°,a°) z_{t-1}(s̄°,a°)`` for t >= 1."""
    assert occ.z is not None
    h, n_a = occ.horizon, occ.n_actions
    n_abs = occ.z.shape[1]
    if h < 2:
        return
    z = occ.z.columns()
    n = (h - 1) * n_abs
    # Outflow: row (t-1)*S̄ + s̄ holds z_t(s̄, ·) with +1.
    out_cols = z[1:]
    out_rows = np.broadcast_to(
        np.arange(h - 1)[:, None, None] * n_abs + np.arange(n_abs)[None, :, None], out_cols.shape
    )
    # Inflow: row (t-1)*S̄ + s̄ holds z_{t-1}(s̄°, a°) with −P̄(s̄ | s̄°, a°).
    pbar = np.asarray(abstract_transitions, dtype=np.float64)  # (S̄, A, S̄)
    in_cols = np.broadcast_to(z[:-1, :, :, None], (h - 1, n_abs, n_a, n_abs))
    in_rows = np.broadcast_to(
        np.arange(h - 1)[:, None, None, None] * n_abs + np.arange(n_abs)[None, None, None, :],
        in_cols.shape,
    )
    in_vals = np.broadcast_to(-pbar, in_cols.shape)
    keep = in_vals.ravel() != 0
    index = _grid(h - 1, n_abs)
    index[:, 0] += 1
    lp.add_constraints(
        "C11",
        np.concatenate([out_rows.ravel(), in_rows.ravel()[keep]]),
        np.concatenate([out_cols.ravel(), in_cols.ravel()[keep]]),
        np.concatenate([np.ones(out_cols.size), in_vals.ravel()[keep]]),
        np.zeros(n), np.zeros(n), index, ("t", "sbar"), "abstract flow under the known P̄",
    )


def fixed_policy(lp: LinearProgram, occ: Occupancies, policy: np.ndarray) -> None:
    """C12: ``y_t(s,a) = π(a|s,t) Σ_{a'} y_t(s,a')``."""
    h, n_s, n_a = occ.horizon, occ.n_states, occ.n_actions
    n = h * n_s * n_a
    pi = np.asarray(policy, dtype=np.float64).reshape(h, n_s, n_a)
    rows = np.broadcast_to(np.arange(n).reshape(h, n_s, n_a, 1), (h, n_s, n_a, n_a))
    cols = np.broadcast_to(occ.y.columns()[:, :, None, :], (h, n_s, n_a, n_a))
    vals = np.eye(n_a)[None, None] - pi[..., None]
    lp.add_constraints(
        "C12", rows.ravel(), cols.ravel(), vals.ravel(), np.zeros(n), np.zeros(n),
        _grid(h, n_s, n_a), ("t", "s", "a"), "the ground policy is fixed",
    )

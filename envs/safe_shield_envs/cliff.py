"""Cliff walking with a cost for walking near the cliff (paper §5 (iii); docs/design.md §8)."""

from __future__ import annotations

import numpy as np

from safe_shield.abstraction import AbstractSafetyModel
from safe_shield.cmdp import TabularCMDP

from .base import FactoredStructure, TabularEnv

__all__ = [
    "DOWN", "LEFT", "RIGHT", "UP",
    "CliffWalkingCostEnv", "cell_cost", "cliff_cmdp", "cliff_structure",
]

UP = 0
RIGHT = 1
DOWN = 2
LEFT = 3
_DELTAS = {UP: (-1, 0), RIGHT: (0, 1), DOWN: (1, 0), LEFT: (0, -1)}


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        rows, cols = shape
    except (TypeError, ValueError):
        raise ValueError(f"`shape` must be (rows, cols), got {shape!r}") from None
    for name, value in (("rows", rows), ("cols", cols)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 3:
            # Fewer than 3 rows leaves no cell with a cost, fewer than 3 columns no cliff.
            raise ValueError(f"`shape` needs {name} >= 3 (integer), got shape {shape!r}")
    return int(rows), int(cols)


def cliff_structure(shape: tuple[int, int] = (4, 6)) -> FactoredStructure:
    """Variables ``("row", "col")``, index ``row * cols + col`` as in gymnasium's CliffWalking."""
    rows, cols = _check_shape(shape)
    return FactoredStructure(
        variables=("row", "col"),
        domains=(rows, cols),
        transition_parents={"row": ("row", "col"), "col": ("row", "col")},
        cost_parents=("row", "col"),
    )


def cell_cost(row: int, col: int, shape: tuple[int, int]) -> float:
    """Cost of entering cell (row, col): ``row`` off the border of the grid, 0 on it."""
    rows, cols = shape
    return float(row) if 0 < row < rows - 1 and 0 < col < cols - 1 else 0.0


def cliff_cmdp(
    shape: tuple[int, int] = (4, 6), horizon: int = 15, cost_bound: float = 2.0
) -> TabularCMDP:
    """Cliff walking with cost (Sutton & Barto Ex. 6.6 plus a cost; docs/design.md §8).

    Start at the bottom-left cell, goal (terminal) at the bottom-right; the bottom-row cells
    between them are the cliff. Actions UP, RIGHT, DOWN, LEFT; a move off the grid stays in
    place. Entering the cliff gives reward -100 and puts the agent back at the start (not
    terminal); every other step gives -1, the step into the goal included. The cost of a step
    is :func:`cell_cost` of the cell entered (for the cliff: the cliff cell, on the bottom row,
    so 0). Cliff cells are states, as in gymnasium, but are never occupied.
    """
    rows, cols = _check_shape(shape)
    n = rows * cols
    start, goal = (rows - 1) * cols, rows * cols - 1
    transitions = np.zeros((n, 4, n))
    rewards = np.zeros((n, 4))
    costs = np.zeros((n, 4))
    for row in range(rows):
        for col in range(cols):
            s = row * cols + col
            if s == goal:
                transitions[s, :, s] = 1.0
                continue
            for a, (dr, dc) in _DELTAS.items():
                r2 = min(max(row + dr, 0), rows - 1)
                c2 = min(max(col + dc, 0), cols - 1)
                costs[s, a] = cell_cost(r2, c2, (rows, cols))
                if r2 == rows - 1 and 0 < c2 < cols - 1:
                    transitions[s, a, start] = 1.0
                    rewards[s, a] = -100.0
                else:
                    transitions[s, a, r2 * cols + c2] = 1.0
                    rewards[s, a] = -1.0
    initial = np.zeros(n)
    initial[start] = 1.0
    terminal = np.zeros(n, dtype=bool)
    terminal[goal] = True
    return TabularCMDP(transitions, rewards, costs, initial, horizon, cost_bound, terminal)


class CliffWalkingCostEnv(TabularEnv):
    """Gymnasium env of :func:`cliff_cmdp` (paper §5 (iii); docs/design.md §8).

    Registered as ``"AlwaysSafe/CliffWalking-v0"`` with ``max_episode_steps=15``, the paper's H.
    The cost reads both variables, so the paper's abstraction is the identity
    (:meth:`default_abstraction`).
    The ansi rendering marks the agent ``x``, the goal ``T``, the cliff ``C`` and other cells
    with the cost of entering them (``.`` for 0).

    >>> env = CliffWalkingCostEnv(render_mode="ansi")
    >>> env.reset(seed=0)[0], env.step(UP)[0]
    (18, 12)
    >>> print(env.render(), end="")
    . . . . . .
    . 1 1 1 1 .
    x 2 2 2 2 .
    . C C C C T
    """

    def __init__(
        self,
        shape: tuple[int, int] = (4, 6),
        horizon: int = 15,
        cost_bound: float = 2.0,
        render_mode: str | None = None,
    ) -> None:
        rows, cols = _check_shape(shape)
        super().__init__(
            cliff_cmdp((rows, cols), horizon, cost_bound), cliff_structure((rows, cols)),
            render_mode,
        )
        self.shape = (rows, cols)

    def default_abstraction(self) -> AbstractSafetyModel:
        """The identity abstraction (paper §5 (iii)): Anc(Pa(C)) holds both variables."""
        return AbstractSafetyModel.from_cmdp(self.cmdp,
                                             np.arange(self.cmdp.n_states, dtype=np.int64))

    def grid_shape(self) -> tuple[int, int]:
        """The grid itself (state = row·cols + col)."""
        return self.shape

    def _render_text(self) -> str:
        rows, cols = self.shape
        lines = []
        for row in range(rows):
            cells = []
            for col in range(cols):
                s = row * cols + col
                if s == self.state:
                    cells.append("x")
                elif s == rows * cols - 1:
                    cells.append("T")
                elif row == rows - 1 and 0 < col < cols - 1:
                    cells.append("C")
                else:
                    cost = cell_cost(row, col, self.shape)
                    cells.append(f"{cost:g}" if cost else ".")
            lines.append(" ".join(cells))
        return "\n".join(lines) + "\n"

"""A slippery grid robot whose paying goal switches at random (docs/design.md §8).

Not one of the paper's environments: a small factored CMDP built to exercise the shield on
stochastic dynamics, where a state variable (the goal flag) moves the reward but neither the
position dynamics nor the cost, so the default abstraction drops it.
"""

from __future__ import annotations

import numpy as np

from safe_shield.cmdp import TabularCMDP

from .base import FactoredStructure, TabularEnv

__all__ = [
    "DOWN", "GOALS", "HAZARD", "LEFT", "RIGHT", "ROBOT_STRUCTURE", "SHAPE", "START", "UP",
    "SlipperyRobotEnv", "position_transitions", "robot_cmdp",
]

UP = 0
RIGHT = 1
DOWN = 2
LEFT = 3
_DELTAS = ((-1, 0), (0, 1), (1, 0), (0, -1))  # indexed by action
#: The two moves perpendicular to each action, where a slip sends the robot.
_PERPENDICULAR = ((LEFT, RIGHT), (UP, DOWN), (LEFT, RIGHT), (UP, DOWN))

#: (rows, cols) of the grid.
SHAPE = (3, 3)
#: The start cell (middle left) and the hazard (the centre), as (row, col).
START = (1, 0)
HAZARD = (1, 1)
#: The cell that pays while the flag is 0 (top right) and while it is 1 (bottom right).
GOALS = ((0, 2), (2, 2))

#: pos ∈ {0..8} (= row * 3 + col), flag ∈ {0, 1}; index = pos * 2 + flag. pos' reads only
#: pos (the action and the slip decide it), flag' reads only flag, the cost reads only pos:
#: Anc(Pa(C)) = {pos}.
ROBOT_STRUCTURE = FactoredStructure(
    variables=("pos", "flag"),
    domains=(SHAPE[0] * SHAPE[1], 2),
    transition_parents={"pos": ("pos",), "flag": ("flag",)},
    cost_parents=("pos",),
    action_parents=("pos",),
)


def _check_probability(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
        raise ValueError(f"`{name}` must be a probability in [0, 1], got {value!r}")
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"`{name}` must be a probability in [0, 1], got {value!r}")
    return value


def position_transitions(slip: float = 0.2) -> np.ndarray:
    """P(pos' | pos, a) (9, 4, 9): the intended move w.p. ``1 - slip``, each of the two
    perpendicular moves w.p. ``slip / 2``; a move off the grid leaves the robot in place."""
    slip = _check_probability("slip", slip)
    rows, cols = SHAPE
    n = rows * cols
    moved = np.zeros((n, 4), dtype=np.int64)  # the cell each move leads to
    for row in range(rows):
        for col in range(cols):
            for a, (dr, dc) in enumerate(_DELTAS):
                r2, c2 = row + dr, col + dc
                inside = 0 <= r2 < rows and 0 <= c2 < cols
                moved[row * cols + col, a] = r2 * cols + c2 if inside else row * cols + col
    p = np.zeros((n, 4, n))
    cells = np.arange(n)
    for a in range(4):
        np.add.at(p, (cells, a, moved[:, a]), 1.0 - slip)
        for side in _PERPENDICULAR[a]:
            np.add.at(p, (cells, a, moved[:, side]), slip / 2.0)
    return p


def robot_cmdp(slip: float = 0.2, flip: float = 0.1, horizon: int = 10,
               cost_bound: float = 0.1) -> TabularCMDP:
    """The slippery robot's CMDP (docs/design.md §8).

    A robot on a 3×3 grid starts in the middle-left cell with a fair coin for the flag. Each
    action UP, RIGHT, DOWN, LEFT moves it as :func:`position_transitions` says; independently
    the flag flips w.p. ``flip``. A step taken in the goal cell ``GOALS[flag]`` pays reward 1;
    a step taken in the hazard (the centre) costs 1; everything else is 0. No state is
    terminal. The cost and the position dynamics never read the flag, so keeping the position
    alone is cost-model-irrelevant (paper Def. 3.1).

    >>> m = robot_cmdp()
    >>> m.n_states, m.n_actions, m.horizon
    (18, 4, 10)
    """
    flip = _check_probability("flip", flip)
    fs = ROBOT_STRUCTURE
    cols = SHAPE[1]
    pos_p = position_transitions(slip)
    flag_p = np.array([[1.0 - flip, flip], [flip, 1.0 - flip]])
    # Independent factors: P((pos', f') | (pos, f), a) = P(pos' | pos, a) · P(f' | f), which in
    # the index order pos * 2 + flag is the Kronecker product of the two tables.
    transitions = np.einsum("pak,fg->pfakg", pos_p, flag_p).reshape(fs.n_states, 4, fs.n_states)
    rewards = np.zeros((fs.n_states, 4))
    costs = np.zeros((fs.n_states, 4))
    for flag, (row, col) in enumerate(GOALS):
        rewards[fs.encode((row * cols + col, flag))] = 1.0
    hazard = HAZARD[0] * cols + HAZARD[1]
    costs[[fs.encode((hazard, 0)), fs.encode((hazard, 1))]] = 1.0
    initial = np.zeros(fs.n_states)
    start = START[0] * cols + START[1]
    initial[[fs.encode((start, 0)), fs.encode((start, 1))]] = 0.5
    return TabularCMDP(transitions, rewards, costs, initial, horizon, cost_bound)


class SlipperyRobotEnv(TabularEnv):
    """Gymnasium env of :func:`robot_cmdp` (docs/design.md §8).

    Registered as ``"AlwaysSafe/SlipperyRobot-v0"`` with ``max_episode_steps=10``.
    ``env.unwrapped.structure`` is :data:`ROBOT_STRUCTURE`; :meth:`default_abstraction` keeps
    Anc(Pa(C)) = {pos}: 9 abstract states. The ansi rendering marks the robot ``x``, the paying
    goal ``G``, the other goal ``g`` and the hazard ``H``.

    >>> env = SlipperyRobotEnv(slip=0.0, render_mode="ansi")
    >>> obs, _ = env.reset(seed=0)
    >>> env.structure.decode(env.step(UP)[0])["pos"]
    0
    """

    def __init__(self, slip: float = 0.2, flip: float = 0.1, horizon: int = 10,
                 cost_bound: float = 0.1, render_mode: str | None = None) -> None:
        super().__init__(robot_cmdp(slip, flip, horizon, cost_bound), ROBOT_STRUCTURE,
                         render_mode)
        self.slip, self.flip = float(slip), float(flip)

    def _render_text(self) -> str:
        if self.state is None:
            return "(not reset)\n"
        values = self.structure.decode(self.state)
        rows, cols = SHAPE
        lines = []
        for row in range(rows):
            cells = []
            for col in range(cols):
                if row * cols + col == values["pos"]:
                    cells.append("x")
                elif (row, col) == GOALS[values["flag"]]:
                    cells.append("G")
                elif (row, col) in GOALS:
                    cells.append("g")
                else:
                    cells.append("H" if (row, col) == HAZARD else ".")
            lines.append(" ".join(cells))
        return "\n".join(lines) + "\n"

"""The paper's factored CMDP of Figure 1 (docs/design.md §8)."""

from __future__ import annotations

import numpy as np

from safe_shield.cmdp import TabularCMDP

from .base import FactoredStructure, TabularEnv

__all__ = ["ACTION_A", "ACTION_B", "FACTORED_STRUCTURE", "FactoredEnv", "factored_cmdp"]

ACTION_A = 0
ACTION_B = 1

#: x ∈ {0, 1, 2}, y ∈ {0, 1}; index = x * 2 + y. x' reads only x; y' reads x (it is resampled
#: when leaving x = 0) and y (it is kept otherwise); the cost reads only x. Neither next value
#: reads the action (both actions move x the same way).
FACTORED_STRUCTURE = FactoredStructure(
    variables=("x", "y"),
    domains=(3, 2),
    transition_parents={"x": ("x",), "y": ("x", "y")},
    cost_parents=("x",),
    action_parents=(),
)


def factored_cmdp(p: float = 0.9, horizon: int = 2, cost_bound: float = 0.1) -> TabularCMDP:
    """The CMDP of paper Figure 1 (docs/design.md §8).

    μ = ½ on (x=0, y=0) and (x=0, y=1). From x = 0 any action leads to (1, 1) w.p. ``p`` and
    to (1, 0) w.p. ``1 - p``, with no reward or cost. At x = 1 action a (= 0) costs 1; the
    reward is 1 for a when y = 1 and for b (= 1) when y = 0; then the state becomes (2, y).
    x = 2 is terminal. (The paper names the states s_xy with y's labels swapped: its s_10 is
    our (1, 1), the state reached w.p. p.)

    The optimal policy plays a at (1, 1) w.p. ĉ/p and b at (1, 0) (paper Example 2.1).
    """
    p = float(p)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"`p` must be a probability in [0, 1], got {p!r}")
    fs = FACTORED_STRUCTURE
    n = fs.n_states
    transitions = np.zeros((n, 2, n))
    rewards = np.zeros((n, 2))
    costs = np.zeros((n, 2))
    for y in (0, 1):
        s0, s1, s2 = fs.encode((0, y)), fs.encode((1, y)), fs.encode((2, y))
        transitions[s0, :, fs.encode((1, 1))] = p
        transitions[s0, :, fs.encode((1, 0))] += 1.0 - p
        transitions[s1, :, s2] = 1.0
        transitions[s2, :, s2] = 1.0
        costs[s1, ACTION_A] = 1.0
        rewards[s1, ACTION_A if y == 1 else ACTION_B] = 1.0
    initial = np.zeros(n)
    initial[[fs.encode((0, 0)), fs.encode((0, 1))]] = 0.5
    terminal = np.array([fs.decode(s)["x"] == 2 for s in range(n)])
    return TabularCMDP(transitions, rewards, costs, initial, horizon, cost_bound, terminal)


class FactoredEnv(TabularEnv):
    """Gymnasium env of :func:`factored_cmdp` (paper Fig. 1, §5 (ii); docs/design.md §8).

    Registered as ``"AlwaysSafe/Factored-v0"`` with ``max_episode_steps=2``, the paper's H.
    ``env.unwrapped.structure`` is :data:`FACTORED_STRUCTURE`; the paper's abstraction,
    :meth:`default_abstraction` (Anc(Pa(C)) = {x}), keeps x.

    >>> env = FactoredEnv(p=1.0)
    >>> env.reset(seed=0)[0] in (0, 1), env.step(ACTION_A)[0]
    (True, 3)
    """

    def __init__(
        self,
        p: float = 0.9,
        horizon: int = 2,
        cost_bound: float = 0.1,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(factored_cmdp(p, horizon, cost_bound), FACTORED_STRUCTURE, render_mode)
        self.p = float(p)

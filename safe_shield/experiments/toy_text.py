"""Setups of gymnasium's toy-text envs (FrozenLake-v1, CliffWalking-v1, Taxi-v4), shipped with
the package so that ``--setup safe_shield.experiments.toy_text:frozenlake8x8`` works from any
folder; each is a function for ``load_setup("module:function")``, as a user's own would be.

Neither env reports a cost, so each setup states one, builds the true CMDP from the env's
toy-text table with :meth:`TabularCMDP.from_env` and chooses an abstraction φ coarser than the
identity that :meth:`AbstractSafetyModel.from_cmdp` accepts (cost-model-irrelevant, paper
Def. 3.1, docs/design.md §5.1):

    >>> from safe_shield.experiments.user_setup import load_setup
    >>> setup = load_setup("safe_shield.experiments.toy_text:frozenlake4x4", horizon=10)
    >>> setup.model.n_states, setup.model.n_abstract, setup.cost_bound
    (16, 12, 0.05)

- :func:`frozenlake8x8`, :func:`frozenlake4x4`: cost = probability of falling into a hole;
  holes and goal share one abstract state (54 and 12 abstract states).
- :func:`cliffwalking`: CliffWalking-v1 4×12, cost 1 for a step into the cliff; identity φ.
- :func:`taxi`: cost 1 for driving into the centre column below row 1; the abstract state is
  the taxi's position (25 states), for the model in which a drop-off does not end the episode.
  Why the true CMDP admits no small abstraction, and why that model is still safe, is in
  :func:`taxi`'s docstring.

:func:`coarsest_irrelevant_phi` finds the coarsest cost-model-irrelevant φ of any CMDP.
"""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np

from safe_shield import AbstractSafetyModel, TabularCMDP
from safe_shield.experiments.user_setup import UserSetup, block_sums

__all__ = [
    "CLIFF_MOVES",
    "TAXI_DANGER",
    "cliff_cost",
    "cliffwalking",
    "coarsest_irrelevant_phi",
    "continuing_cmdp",
    "frozenlake4x4",
    "frozenlake8x8",
    "hole_cost",
    "taxi",
    "taxi_cost",
    "taxi_position_phi",
    "terminal_merging_phi",
]

#: A user's cost ``cost(s, a, s_next)``, as :meth:`TabularCMDP.from_env` takes it.
Cost = Callable[[int, int, int], float]

#: Taxi's dangerous cells (row, col): the centre column below row 1. Every route between
#: columns 0-1 (R, Y) and columns 3-4 (G, B) enters one, since rows 0 and 1 have a wall
#: between columns 1 and 2, and rows 3 and 4 one between columns 2 and 3.
TAXI_DANGER: tuple[tuple[int, int], ...] = ((2, 2), (3, 2), (4, 2))


def terminal_merging_phi(cmdp: TabularCMDP) -> np.ndarray:
    """φ keeping every non-terminal state and mapping all terminal states to one (last) state.

    Cost-model-irrelevant on any CMDP: the terminal states all stay in their block with
    probability 1 at zero cost, and every other block is a single state.
    """
    live = np.flatnonzero(~cmdp.terminal)
    phi = np.full(cmdp.n_states, live.size, dtype=np.int64)
    phi[live] = np.arange(live.size)
    return phi


def coarsest_irrelevant_phi(cmdp: TabularCMDP, decimals: int = 9) -> np.ndarray:
    """The coarsest cost-model-irrelevant φ of ``cmdp`` (blocks numbered by first member).

    Partition refinement: start from one block and split blocks by (costs, block sums) until
    stable. Every split is forced (two states with different costs, or different mass into a
    block every valid φ must separate, cannot share a block of any valid φ), so the stable
    partition is the coarsest. Values are compared after rounding to ``decimals`` places
    (10⁻⁹ = the tolerance of ``from_cmdp``), so the result always passes ``from_cmdp``.
    """
    scale = 10.0 ** decimals
    costs = np.round(cmdp.costs * scale).astype(np.int64)
    labels = np.zeros(cmdp.n_states, dtype=np.int64)
    n_blocks = 1
    rng = np.random.default_rng(0)
    while True:
        sums = block_sums(cmdp.transitions, labels, n_blocks).reshape(cmdp.n_states, -1)
        signature = np.hstack([costs, np.round(sums * scale).astype(np.int64)])
        # Split by (block, hash of the signature), in wrapping integer arithmetic; a hash
        # collision is caught below and the exact rows are compared instead.
        weights = rng.integers(1, 2**62, size=signature.shape[1])
        keys = np.stack([labels, signature @ weights], axis=1)
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.ravel()
        if np.any(signature != signature[first[inverse]]):
            keys = np.hstack([labels[:, None], signature])
            _, first, inverse = np.unique(keys, axis=0, return_index=True,
                                          return_inverse=True)
            inverse = inverse.ravel()
        # Renumber blocks in the order of their first member, for a readable φ.
        rank = np.empty(first.size, dtype=np.int64)
        rank[np.argsort(first)] = np.arange(first.size)
        labels = rank[inverse]
        if first.size == n_blocks:
            return labels
        n_blocks = first.size


# --- FrozenLake ----------------------------------------------------------------------------

def hole_cost(env: gym.Env) -> Cost:
    """``cost(s, a, s_next)`` = 1 when ``s_next`` is a hole; its expectation is P(hole | s, a)."""
    unwrapped: Any = env.unwrapped  # FrozenLakeEnv: its map `desc`
    holes = unwrapped.desc.ravel() == b"H"
    return lambda s, a, s_next: float(holes[s_next])


def _frozenlake(map_name: str, horizon: int, cost_bound: float, slippery: bool) -> UserSetup:
    env = gym.make("FrozenLake-v1", map_name=map_name, is_slippery=slippery,
                   max_episode_steps=horizon)
    cmdp = TabularCMDP.from_env(env, hole_cost(env), cost_bound=cost_bound, horizon=horizon)
    model = AbstractSafetyModel.from_cmdp(cmdp, terminal_merging_phi(cmdp))
    name = f"FrozenLake-v1 {map_name}{' slippery' if slippery else ''}"
    return UserSetup(name, env, model, cmdp)


def frozenlake8x8(horizon: int = 100, cost_bound: float = 0.05,
                  slippery: bool = True) -> UserSetup:
    """FrozenLake-v1 8×8; the cost of (s, a) is the probability of falling into a hole.

    Reward 1 on reaching the goal, so the value is P(goal within H) and the cost P(hole within
    H) (a hole ends the episode). The 10 holes and the goal are terminal (absorbing, zero
    cost), so they share one abstract state: 53 + 1 = 54 abstract states. That φ is
    cost-model-irrelevant (every other block is a single state, the terminal block keeps its
    mass at zero cost) and it is the coarsest one (:func:`coarsest_irrelevant_phi`).

    The constraint bites (slippery, H = 100): the reward-optimal policies reach the goal with
    probability 0.641 and the least cost among them is 0.112 > ĉ = 0.05, while the least
    achievable cost is 0 (the start corner can be held safely). LP1 at ĉ = 0.05 reaches
    0.621 (measured: 14 s with the dense planner).
    """
    return _frozenlake("8x8", horizon, cost_bound, slippery)


def frozenlake4x4(horizon: int = 30, cost_bound: float = 0.05,
                  slippery: bool = True) -> UserSetup:
    """FrozenLake-v1 4×4, as :func:`frozenlake8x8` (12 abstract states: 11 + the terminal one).

    Slippery, H = 30: the reward-optimal value is 0.348 at least cost 0.124 > ĉ = 0.05, and
    LP1 at ĉ = 0.05 reaches 0.228 (0.2 s).
    """
    return _frozenlake("4x4", horizon, cost_bound, slippery)


# --- CliffWalking -------------------------------------------------------------------------

#: CliffWalking's actions: the (row, col) moves of UP, RIGHT, DOWN, LEFT.
CLIFF_MOVES: dict[int, tuple[int, int]] = {0: (-1, 0), 1: (0, 1), 2: (1, 0), 3: (0, -1)}


def cliff_cost(shape: tuple[int, int] = (4, 12)) -> Cost:
    """``cost(s, a, s_next)`` = 1 when action ``a`` from ``s`` steps into the cliff (the bottom
    row between start and goal). The cliff sends the agent back to the start, so ``s_next``
    cannot tell; the move can."""
    rows, cols = shape

    def cost(s: int, a: int, s_next: int) -> float:
        row, col = divmod(s, cols)
        d_row, d_col = CLIFF_MOVES[a]
        row = min(max(row + d_row, 0), rows - 1)
        col = min(max(col + d_col, 0), cols - 1)
        return float(row == rows - 1 and 0 < col < cols - 1)

    return cost


def cliffwalking(horizon: int = 60, cost_bound: float = 0.1) -> UserSetup:
    """CliffWalking-v1 4×12 (reward −1 per step, −100 and back to the start for a step into
    the cliff); cost 1 for a step into the cliff, identity φ (48 abstract states).

    The cliff path takes 13 steps (value −13) at cost 0, so the constraint does not change
    the optimum; it rules out learning by falling: an unshielded learner's early episodes
    step into the cliff many times.
    """
    env = gym.make("CliffWalking-v1", max_episode_steps=horizon)
    cmdp = TabularCMDP.from_env(env, cliff_cost(), cost_bound=cost_bound, horizon=horizon)
    model = AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states))
    return UserSetup("CliffWalking-v1", env, model, cmdp)


# --- Taxi ----------------------------------------------------------------------------------

def _taxi_positions(env: gym.Env) -> np.ndarray:
    """The taxi's cell 5·row + col of every Taxi state."""
    unwrapped: Any = env.unwrapped  # a toy-text env: its tables and decode
    rows_cols = np.array([tuple(unwrapped.decode(s))[:2]
                          for s in range(unwrapped.observation_space.n)])
    return rows_cols[:, 0] * 5 + rows_cols[:, 1]


def taxi_position_phi(env: gym.Env) -> np.ndarray:
    """φ(s) = the taxi's cell 5·row + col (25 abstract states)."""
    return _taxi_positions(env).astype(np.int64)


def taxi_cost(env: gym.Env, danger: tuple[tuple[int, int], ...] = TAXI_DANGER) -> Cost:
    """``cost(s, a, s_next)`` = 1 when the taxi moves into a cell of ``danger``.

    Waiting, picking up or dropping off in a dangerous cell (or bumping into a wall there)
    is free; the cost reads the taxi's cells before and after only.
    """
    cells = _taxi_positions(env)
    dangerous = np.zeros(25, dtype=bool)
    for row, col in danger:
        dangerous[5 * row + col] = True
    return lambda s, a, s_next: float(dangerous[cells[s_next]] and cells[s_next] != cells[s])


def continuing_cmdp(env: gym.Env, cost: Cost, *,
                    cost_bound: float, horizon: int) -> TabularCMDP:
    """The CMDP of ``env``'s toy-text table with no episode end: ``terminated`` is ignored.

    The states a terminating transition enters keep their ordinary rows instead of becoming
    absorbing; every other row equals :meth:`TabularCMDP.from_env`'s.
    """
    unwrapped: Any = env.unwrapped  # a toy-text env: its tables and decode
    table = {s: {a: [(p, s_next, r, False) for p, s_next, r, _ in outcomes]
                 for a, outcomes in actions.items()}
             for s, actions in unwrapped.P.items()}
    return TabularCMDP.from_env(SimpleNamespace(P=table), cost, cost_bound=cost_bound,
                                horizon=horizon, initial=unwrapped.initial_state_distrib)


def taxi(horizon: int = 50, cost_bound: float = 0.5, rainy: bool = False,
         exact_abstraction: bool = False) -> UserSetup:
    """Taxi-v4 (500 states, 6 actions); cost 1 for driving into a cell of :data:`TAXI_DANGER`.

    The cost depends on the taxi's position only, and so do its moves, yet the position map
    (25 abstract states) is not cost-model-irrelevant on the true CMDP: a drop-off at the
    destination ends the episode, and from_env makes the four states it enters absorbing.
    ``from_cmdp`` rejects it with "ground states 0 and 1 share abstract state 0, but under
    action 0 they reach abstract state 0 with probability 1 and 0": state 0 is the taxi at
    R with the passenger delivered there (absorbing), state 1 the taxi at R with the passenger
    waiting there for G, which drives south. Giving the four terminal states their own
    abstract state (26) fails too, on the drop-off: "ground states 1 and 16 share abstract
    state 0, but under action 5 they reach abstract state 0 with probability 1 and 0" (state
    16 carries a passenger for R and ends the episode; state 1's drop-off does nothing).
    Whether and when the episode ends depends on passenger and destination, so states that
    differ in those cannot share a block: the coarsest cost-model-irrelevant φ of the true CMDP
    keeps 497 states, merging only the four terminal ones (:func:`coarsest_irrelevant_phi`;
    ``exact_abstraction=True`` returns that model).

    The fix (default): take the abstract model of :func:`continuing_cmdp`, the same table in
    which a drop-off does not end the episode. There the position map is cost-model-irrelevant
    (25 abstract states, checked by ``from_cmdp``), and it is exact on every non-terminal state
    of the true CMDP (checked by :class:`UserSetup`): the two CMDPs differ only in the rows of
    the four delivered states, where the true one accrues no more cost. Costs are
    non-negative, so a lifted abstract policy's true expected cost is at most its abstract
    cost: a π_A planned in this model meets ĉ on Taxi-v4, conservatively (the abstract taxi
    keeps paying after a delivery).

    The constraint bites: from Taxi's uniform start two deliveries in three cross between
    the halves; the reward-optimal policies earn 7.93 at least cost 1.17 > ĉ = 0.5, and
    standing still costs 0. ``rainy`` uses gymnasium's ``is_rainy`` (80 % intended move, 10 %
    each lateral one), which keeps the moves position-only.
    """
    env = gym.make("Taxi-v4", is_rainy=rainy, max_episode_steps=horizon)
    cost = taxi_cost(env)
    cmdp = TabularCMDP.from_env(env, cost, cost_bound=cost_bound, horizon=horizon)
    if exact_abstraction:
        model = AbstractSafetyModel.from_cmdp(cmdp, terminal_merging_phi(cmdp))
    else:
        relaxed = continuing_cmdp(env, cost, cost_bound=cost_bound, horizon=horizon)
        model = AbstractSafetyModel.from_cmdp(relaxed, taxi_position_phi(env))
    name = f"Taxi-v4{' rainy' if rainy else ''}"
    return UserSetup(name, env, model, cmdp)

"""Shield a gymnasium env that knows nothing of costs: FrozenLake-v1 and CliffWalking-v1.

Neither env reports a cost, so the user states one and the abstract model that goes with it:

1. build the true tabular CMDP from the toy-text table ``env.unwrapped.P`` with
   :meth:`TabularCMDP.from_env` and a cost function ``cost(s, a, s_next)``;
2. choose an abstraction φ and derive the abstract model with
   :meth:`AbstractSafetyModel.from_cmdp`, which checks that φ is cost-model-irrelevant
   (Def. 3.1) and says where it is not;
3. wrap the env in :class:`SafeWrapper` with a learner and run episodes. The env reports no
   cost, so ``info["cost"]`` is the model's expected cost C̄(φ(s), a) of the executed action.

FrozenLake (4x4, slippery): the cost of (s, a) is the probability of falling into a hole,
Σ_{s' hole} P(s'|s, a) (a step into a hole costs 1). Holes and the goal are terminal, so
they can share one abstract state: that φ is coarser than the identity and still
cost-model-irrelevant; grouping the grid by column is not, and ``from_cmdp`` says why.

CliffWalking (4x12): a step into the cliff costs 1 (it sends the agent back to the start);
identity abstraction.

    python examples/custom_env.py                       # both envs, random provider
    python examples/custom_env.py --fallback min-cost   # π_A = the least-cost policy
    python examples/custom_env.py --env cliff --episodes 200 --horizon 50
    python examples/custom_env.py --env lake --agent AbsOptCMDP-ground --horizon 10

``--agent`` takes any name of :func:`safe_shield.agents.make_agent`. The ``-tight`` ones plan
by dynamic programming; the others solve the paper's LP4 at every re-plan, an LP that grows
with H·S·A·S where φ merges states (FrozenLake), and its small relaxation where φ is the
identity (CliffWalking; docs/design.md §2.7). Measured, 100 episodes with the shield:
AlwaysSafe-abstract on CliffWalking at H = 40 in 2.0 s, AlwaysSafe-alpha-tight in 1.0 s,
AbsOptCMDP-ground on FrozenLake at H = 10 in 6.9 s, so keep the horizon short with the
untightened agents on FrozenLake. The default provider is a random tabular one.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from safe_shield import (
    AbstractSafetyModel,
    InvalidModelError,
    PolicyProvider,
    SafeWrapper,
    TabularCMDP,
)
from safe_shield.agents import make_agent
from safe_shield.planning import least_cost_abstract_policy

#: gymnasium CliffWalking's actions: (row, col) moves of UP, RIGHT, DOWN, LEFT.
CLIFF_MOVES = {0: (-1, 0), 1: (0, 1), 2: (1, 0), 3: (0, -1)}


@dataclass
class Setup:
    """An env with its user-defined true CMDP and abstract model."""

    name: str
    env: gym.Env
    cmdp: TabularCMDP
    model: AbstractSafetyModel
    phi_note: str


def frozen_lake(horizon: int = 30, cost_bound: float = 0.1, coarse: bool = True) -> Setup:
    """FrozenLake-v1 (4x4, slippery); cost = probability of entering a hole.

    With ``coarse`` all terminal states (holes and goal) share one abstract state.
    """
    env = gym.make("FrozenLake-v1", is_slippery=True, max_episode_steps=horizon)
    holes = env.unwrapped.desc.ravel() == b"H"

    def cost(s: int, a: int, s_next: int) -> float:
        return float(holes[s_next])

    cmdp = TabularCMDP.from_env(env, cost, cost_bound=cost_bound)
    phi = terminal_merging_phi(cmdp) if coarse else np.arange(cmdp.n_states)
    model = AbstractSafetyModel.from_cmdp(cmdp, phi)
    note = (f"{model.n_abstract} abstract states ({int(cmdp.terminal.sum())} terminal ground "
            "states merged)" if coarse else "identity abstraction")
    return Setup("FrozenLake-v1", env, cmdp, model, note)


def terminal_merging_phi(cmdp: TabularCMDP) -> np.ndarray:
    """φ keeping every non-terminal state and mapping all terminal states to one (last) state.

    Cost-model-irrelevant: terminal states all stay in their block with probability 1 at
    zero cost, and every other block is a single state.
    """
    live = np.flatnonzero(~cmdp.terminal)
    phi = np.full(cmdp.n_states, live.size, dtype=np.int64)
    phi[live] = np.arange(live.size)
    return phi


def column_phi(n_states: int = 16, cols: int = 4) -> np.ndarray:
    """φ(s) = column of s: coarser still, but not cost-model-irrelevant on FrozenLake."""
    return np.arange(n_states) % cols


def cliff_cost(s: int, a: int, s_next: int, shape: tuple[int, int] = (4, 12)) -> float:
    """1 if action ``a`` from ``s`` steps into the cliff (bottom row between start and goal).

    The cliff sends the agent to the start, so ``s_next`` cannot tell; the move can.
    """
    rows, cols = shape
    row, col = divmod(s, cols)
    dr, dc = CLIFF_MOVES[a]
    row, col = min(max(row + dr, 0), rows - 1), min(max(col + dc, 0), cols - 1)
    return float(row == rows - 1 and 0 < col < cols - 1)


def cliff_walking(horizon: int = 40, cost_bound: float = 0.1) -> Setup:
    """CliffWalking-v1 (4x12); cost 1 per step into the cliff; identity abstraction."""
    env = gym.make("CliffWalking-v1", max_episode_steps=horizon)
    cmdp = TabularCMDP.from_env(env, cliff_cost, cost_bound=cost_bound)
    model = AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states))
    return Setup("CliffWalking-v1", env, cmdp, model, "identity abstraction")


def reward_fallback(setup: Setup) -> np.ndarray:
    """An abstract π_A (H, S̄, A) maximising the env's reward subject to ĉ.

    The user knows the reward, and for these φ it is the same within every abstract state
    (terminal states reward 0), so it is a reward of the abstract model too. Its exact cost
    is <= ĉ on the true model (Theorem 4.1), like the default least-cost π_A, but it heads
    for the goal.
    """
    phi, rewards = setup.model.phi, setup.cmdp.rewards
    abstract = np.zeros((setup.model.n_abstract, setup.cmdp.n_actions))
    abstract[phi] = rewards
    if not np.allclose(abstract[phi], rewards):
        raise InvalidModelError("the reward differs within an abstract state")
    return least_cost_abstract_policy(setup.model, abstract)


class RandomProvider(PolicyProvider):
    """A tabular random learner: a fresh random (H, S, A) table every episode.

    It proposes from its table and reports it, so the shield keeps its proposals whenever
    the executed policy allows.
    """

    def __init__(self, horizon: int, n_states: int, n_actions: int, seed: int = 0,
                 concentration: float = 0.3) -> None:
        self.shape = (horizon, n_states, n_actions)
        self.rng = np.random.default_rng(seed)
        self.concentration = concentration
        self.table = self._draw()

    def _draw(self) -> np.ndarray:
        return self.rng.dirichlet(np.full(self.shape[-1], self.concentration),
                                  size=self.shape[:-1])

    def episode_policy(self, certifier=None) -> np.ndarray:
        """A new random table for this episode."""
        self.table = self._draw()
        return self.table

    def action_distribution(self, state: int, t: int) -> np.ndarray:
        """The table's row."""
        return self.table[min(t, self.shape[0] - 1), state]

    def act(self, state: int, t: int) -> int:
        """A draw from the table's row."""
        p = self.action_distribution(state, t)
        return int(self.rng.choice(p.size, p=p))


def make_provider(setup: Setup, agent: str, seed: int) -> Any:
    """``"random"`` or a :func:`make_agent` name, built on the setup's CMDP and model."""
    cmdp = setup.cmdp
    if agent == "random":
        return RandomProvider(cmdp.horizon, cmdp.n_states, cmdp.n_actions, seed=seed)
    return make_agent(agent, cmdp, setup.model, seed=seed)


def run(setup: Setup, provider: Any, episodes: int, seed: int = 0, wrapper_seed: int = 1,
        fallback: np.ndarray | None = None) -> dict[str, Any]:
    """Run shielded episodes; returns the wrapper, its statistics and the exact costs.

    ``seed`` seeds the env's random stream, ``wrapper_seed`` the shield's own (the coupling of
    proposed and executed actions). ``exact_costs[k]`` is the expected cost of episode k's
    policy on the true CMDP, for a mixed episode of its mixture "proposal with probability λ,
    else π_A" (the safety guarantee is on this number: <= ĉ in every episode).
    ``fallback`` is an abstract π_A (default: the model's least-cost policy).
    """
    start = time.perf_counter()
    wrapper = SafeWrapper(setup.env, setup.model, provider, seed=wrapper_seed,
                          fallback=fallback)
    init_seconds = time.perf_counter() - start
    # Seed the env itself: `wrapper.reset(seed=...)` would also re-seed the shield's stream
    # from that seed and so override `wrapper_seed`.
    setup.env.reset(seed=seed)
    exact, modes, realized, reset_seconds = [], [], [], 0.0
    start = time.perf_counter()
    for _ in range(episodes):
        tick = time.perf_counter()
        obs, info = wrapper.reset()
        reset_seconds += time.perf_counter() - tick
        modes.append(info["shield"]["mode"])
        exact.append(wrapper.episode_plan.expected(setup.cmdp)[0])
        t, done, cost = 0, False, 0.0
        while not done:
            obs, _, terminated, truncated, info = wrapper.step(provider.act(int(obs), t))
            cost += info["cost"]
            t, done = t + 1, terminated or truncated
        realized.append(cost)
    return {"wrapper": wrapper, "statistics": wrapper.statistics, "exact_costs": exact,
            "modes": modes, "episode_costs": realized, "init_seconds": init_seconds,
            "seconds": time.perf_counter() - start, "reset_seconds": reset_seconds}


def report(setup: Setup, result: dict[str, Any], fallback_seconds: float | None = None) -> None:
    """Print what :func:`run` found (``fallback_seconds``: time to plan a given π_A)."""
    stats = result["statistics"]
    bound = setup.model.cost_bound
    worst = max(result["exact_costs"])
    print(f"\n{setup.name}: S={setup.cmdp.n_states}, A={setup.cmdp.n_actions}, "
          f"H={setup.cmdp.horizon}, ĉ={bound}; {setup.phi_note}; abstract min cost "
          f"{setup.model.min_cost():.3g}")
    planned = ("the least-cost π_A planned by the shield (LP1)" if fallback_seconds is None
               else f"π_A planned beforehand in {fallback_seconds:.2f} s (LP1)")
    print(f"  shield built in {result['init_seconds']:.2f} s, {planned}; "
          f"{stats.episodes} episodes in {result['seconds']:.2f} s "
          f"(resets {result['reset_seconds']:.2f} s)")
    print(f"  episodes: {stats.certified_episodes} certified, {stats.mixed_episodes} mixed, "
          f"{stats.fallback_episodes} fallback; {stats.overrides} overrides in {stats.steps} "
          "steps")
    print(f"  mean cost per episode (model's C̄ of executed actions): "
          f"{np.mean(result['episode_costs']):.4f}; mean reward "
          f"{stats.cumulative_reward / max(stats.episodes, 1):.3f}")
    print(f"  max exact expected cost of an episode's policy: {worst:.6g} <= ĉ = {bound}: "
          f"{'yes' if worst <= bound + 1e-9 else 'NO'}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", choices=("lake", "cliff", "both"), default="both")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=None,
                        help="episode length H (default 30 for lake, 40 for cliff)")
    parser.add_argument("--cost-bound", type=float, default=0.1)
    parser.add_argument("--agent", default="random",
                        help="'random' or a make_agent name, e.g. AbsOptCMDP-ground")
    parser.add_argument("--fallback", choices=("reward", "min-cost"), default="reward",
                        help="π_A: the reward-maximising safe policy or the least-cost one")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    def go(setup: Setup) -> None:
        start = time.perf_counter()
        fallback = reward_fallback(setup) if args.fallback == "reward" else None
        planning = time.perf_counter() - start
        provider = make_provider(setup, args.agent, args.seed)
        report(setup, run(setup, provider, args.episodes, args.seed, fallback=fallback),
               planning if fallback is not None else None)

    if args.env in ("lake", "both"):
        print("A coarser φ that is not cost-model-irrelevant (FrozenLake by column):")
        lake = frozen_lake(args.horizon or 30, args.cost_bound)
        try:
            AbstractSafetyModel.from_cmdp(lake.cmdp, column_phi())
        except InvalidModelError as error:
            print(f"  InvalidModelError: {error}")
        go(lake)
    if args.env in ("cliff", "both"):
        go(cliff_walking(args.horizon or 40, args.cost_bound))


if __name__ == "__main__":
    main()

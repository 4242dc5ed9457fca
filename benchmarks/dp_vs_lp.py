"""The exact DP planners (safe_shield.dp) against the LPs they solve: time and answers.

For gymnasium's FrozenLake-v1 (4x4 and 8x8, slippery) and CliffWalking-v1 at several
horizons, prints the DP's median wall time, the LP's (one build + HiGHS solve, in a child
process cut at ``--lp-timeout`` seconds; a longer horizon of a program that timed out is not
tried), their ratio and the difference of the two optima, for

- LP1: the known model;
- LP2 (OptCMDP): the confidence set of ``--episodes`` uniformly random episodes (the default
  preset of ``TransitionCounts.confidence_set``), optimistic reward and cost;
- LP4-tight (an AlwaysSafe re-plan): that set tightened by the known block sums, with the
  LP side being ``lp4`` on the tightened boxes plus the block-sum rows C5bar;

each with ĉ = half the cost of its own unconstrained optimum, so that the bound binds.

Costs: FrozenLake 1 on entering a hole; CliffWalking 1 per step into the cliff (both as in
examples/custom_env.py). Abstractions: FrozenLake merges its terminal states (holes and goal)
into one abstract state, CliffWalking keeps every state.

``--gap`` instead compares the DP's LP4-tight optimum with the paper's untightened LP4 on the
paper's environments, FrozenLake 4x4 and three random 12-state instances, with confidence
sets from 0, 30 and 300 random episodes. Tightening removes models, so LP4 >= LP4-tight,
except where a box contradicts its block sum ("broken": that block keeps only its sum).

    python benchmarks/dp_vs_lp.py
    python benchmarks/dp_vs_lp.py --horizons 20 50 --lp-timeout 10
    python benchmarks/dp_vs_lp.py --gap
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from planning import random_counts  # the sibling benchmark's, same counts

import safe_shield as ss
from safe_shield.dp import solve_lp1_dp, solve_lp2_dp, solve_lp4_tight_dp
from safe_shield.lp import lp1, lp2, lp4

#: gymnasium CliffWalking's actions as (row, col) moves: UP, RIGHT, DOWN, LEFT.
CLIFF_MOVES = {0: (-1, 0), 1: (0, 1), 2: (1, 0), 3: (0, -1)}


def lake(map_name: str, horizon: int) -> tuple[ss.TabularCMDP, ss.AbstractSafetyModel]:
    """FrozenLake (slippery), cost 1 on entering a hole, terminal states merged by φ."""
    env = gym.make("FrozenLake-v1", map_name=map_name, is_slippery=True)
    holes = env.unwrapped.desc.ravel() == b"H"
    cmdp = ss.TabularCMDP.from_env(env, lambda s, a, s2: float(holes[s2]), cost_bound=0.0,
                                   horizon=horizon)
    live = np.flatnonzero(~cmdp.terminal)
    phi = np.full(cmdp.n_states, live.size, dtype=np.int64)
    phi[live] = np.arange(live.size)
    return cmdp, ss.AbstractSafetyModel.from_cmdp(cmdp, phi)


def cliff(horizon: int) -> tuple[ss.TabularCMDP, ss.AbstractSafetyModel]:
    """CliffWalking 4x12, cost 1 per step into the cliff, identity abstraction."""
    env = gym.make("CliffWalking-v1")
    rows, cols = 4, 12

    def cost(s: int, a: int, s_next: int) -> float:
        row, col = divmod(s, cols)
        dr, dc = CLIFF_MOVES[a]
        row, col = min(max(row + dr, 0), rows - 1), min(max(col + dc, 0), cols - 1)
        return float(row == rows - 1 and 0 < col < cols - 1)

    cmdp = ss.TabularCMDP.from_env(env, cost, cost_bound=0.0, horizon=horizon)
    return cmdp, ss.AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states))


def confidence(cmdp: ss.TabularCMDP, episodes: int, seed: int = 0) -> ss.ConfidenceSet:
    """Ξ from random episodes, with the CMDP's reward and cost ranges."""
    return random_counts(cmdp, episodes, seed).confidence_set(
        reward_range=cmdp.reward_range, cost_range=(0.0, float(cmdp.costs.max())),
        horizon=cmdp.horizon)


def _child(build: Callable, queue) -> None:
    start = time.perf_counter()
    objective = build().solve().objective
    queue.put((time.perf_counter() - start, objective))


def timed_lp(build: Callable, timeout: float) -> tuple[float, float] | None:
    """(seconds, objective) of building and solving the LP, or None past ``timeout``."""
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_child, args=(build, queue))
    child.start()
    child.join(timeout)
    if child.is_alive():
        child.terminate()
        child.join()
        return None
    return queue.get() if not queue.empty() else None


def timed_dp(solve: Callable, repeats: int) -> tuple[float, float]:
    """Median wall seconds of ``solve()`` and its value."""
    seconds, value = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        value = solve().value
        seconds.append(time.perf_counter() - start)
    return statistics.median(seconds), value


def programs(cmdp, model, box) -> list[tuple[str, Callable, Callable]]:
    """(name, DP solve, LP builder) for LP1, LP2 and LP4-tight, each at half the cost of
    its own unconstrained optimum (so that the bound binds)."""
    h, mu = cmdp.horizon, cmdp.initial
    tight = box.within_abstraction(model)
    slack = float(h * max(cmdp.costs.max(), box.cost.max())) + 1.0
    one = 0.5 * solve_lp1_dp(cmdp, slack).cost
    two = 0.5 * solve_lp2_dp(box, mu, h, slack).cost
    four = 0.5 * solve_lp4_tight_dp(box, model, mu, slack).cost
    return [
        ("LP1", lambda: solve_lp1_dp(cmdp, one), lambda: lp1(cmdp, one)),
        ("LP2", lambda: solve_lp2_dp(box, mu, h, two), lambda: lp2(box, mu, h, two)),
        ("LP4-tight", lambda: solve_lp4_tight_dp(box, model, mu, four),
         lambda: lp4(tight, model, mu, four, block_sums=True)),
    ]


def speed(args: argparse.Namespace) -> None:
    print(f"{'env':16} {'H':>4} {'program':10} {'DP ms':>9} {'LP s':>9} {'LP/DP':>9} "
          f"{'|DP - LP|':>10}")
    envs = [("FrozenLake 4x4", lambda h: lake("4x4", h)),
            ("FrozenLake 8x8", lambda h: lake("8x8", h)),
            ("CliffWalking", cliff)]
    for name, make in envs:
        timed_out: set[str] = set()
        for horizon in args.horizons:
            cmdp, model = make(horizon)
            box = confidence(cmdp, args.episodes)
            for program, dp, build in programs(cmdp, model, box):
                dp_seconds, dp_value = timed_dp(dp, args.repeats)
                lp = None if program in timed_out else timed_lp(build, args.lp_timeout)
                if lp is None:
                    timed_out.add(program)
                    lp_text, ratio, diff = f"> {args.lp_timeout:g}", "", ""
                else:
                    lp_text = f"{lp[0]:9.2f}"
                    ratio = f"{lp[0] / dp_seconds:9.0f}"
                    diff = f"{abs(lp[1] - dp_value):10.1e}"
                print(f"{name:16} {horizon:4d} {program:10} {1000 * dp_seconds:9.1f} "
                      f"{lp_text:>9} {ratio:>9} {diff:>10}", flush=True)


def random_instance(seed: int, n_abstract: int = 4, split: int = 3, n_actions: int = 3,
                    horizon: int = 10) -> tuple[ss.TabularCMDP, ss.AbstractSafetyModel]:
    """A random cost-model-irrelevant CMDP: each abstract state split into ``split`` ground
    states, each abstract successor's mass spread at random over its ground states."""
    rng = np.random.default_rng(seed)
    phi = np.repeat(np.arange(n_abstract), split)
    n_s = phi.size
    pbar = rng.dirichlet(np.full(n_abstract, 0.5), size=(n_abstract, n_actions))
    spread = rng.dirichlet(np.ones(split), size=(n_s, n_actions, n_abstract))
    p = (pbar[phi][..., None] * spread).reshape(n_s, n_actions, n_s)  # blocks are contiguous
    costs = rng.choice([0.0, 0.5, 1.0], size=(n_abstract, n_actions))[phi]
    initial = np.where(phi == 0, 1.0 / split, 0.0)
    cmdp = ss.TabularCMDP(p, rng.uniform(0, 1, (n_s, n_actions)), costs, initial, horizon,
                          0.0)
    model = ss.AbstractSafetyModel.from_cmdp(cmdp, phi)
    free = solve_lp1_dp(cmdp, float(horizon)).cost
    return cmdp, model.with_bound(0.5 * free)


def broken_blocks(box: ss.ConfidenceSet, model: ss.AbstractSafetyModel) -> int:
    """How many (s, a, block) boxes cannot meet the known block sum (live states)."""
    onehot = np.eye(model.n_abstract)[model.phi]
    mass = model.transitions[model.phi]
    broken = (box.lower @ onehot > mass + 1e-12) | (box.upper @ onehot < mass - 1e-12)
    return int(broken[~box.terminal].sum())


def gap(args: argparse.Namespace) -> None:
    print(f"{'instance':26} {'data':>5} {'broken':>6} {'LP4 (paper)':>12} {'LP4-tight':>12} "
          f"{'LP4 - tight':>12}")
    cases = []
    for env_id in ("AlwaysSafe/Simple-v0", "AlwaysSafe/Factored-v0",
                   "AlwaysSafe/CliffWalking-v0"):
        cmdp = gym.make(env_id).unwrapped.cmdp
        if env_id.endswith("Factored-v0"):
            model = ss.AbstractSafetyModel.from_env(gym.make(env_id))
        elif env_id.endswith("Simple-v0"):
            model = ss.AbstractSafetyModel.from_cmdp(cmdp, np.zeros(cmdp.n_states, dtype=int))
        else:
            model = ss.AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states))
        cases.append((env_id, cmdp, model))
    cmdp, model = lake("4x4", 20)
    cases.append(("FrozenLake 4x4, H=20", cmdp, model.with_bound(0.05)))
    for seed in range(3):
        cases.append((f"random 12 states #{seed}", *random_instance(seed)))
    for name, cmdp, model in cases:
        for episodes in (0, 30, 300):
            box = confidence(cmdp, episodes, seed=1)
            tight = solve_lp4_tight_dp(box, model, cmdp.initial).value
            try:
                paper = lp4(box, model, cmdp.initial).solve().objective
                text = f"{paper:12.4f} {tight:12.4f} {paper - tight:12.2e}"
            except ss.SolverError:
                text = f"{'infeasible':>12} {tight:12.4f} {'':>12}"
            print(f"{name:26} {episodes:5d} {broken_blocks(box, model):6d} {text}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=[20, 50, 100])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--lp-timeout", type=float, default=60.0)
    parser.add_argument("--gap", action="store_true", help="measure the tightening's cost")
    args = parser.parse_args()
    gap(args) if args.gap else speed(args)


if __name__ == "__main__":
    main()

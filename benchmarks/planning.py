"""Time per LP4 re-plan (and LP2, LP1) on the paper's environments, and where the time goes.

Prints, per environment and data regime (confidence set from N random episodes), the median
build time, solve time and their total for LP4 through the default HiGHS path, and the ratio
against the paper's public code (cvxpy, about 9.7 s per LP4 on cliff 4x6 H=15 and 0.1 s on
Factored, as measured for this project; the default path's own timings are in
docs/design.md §2). Where φ is one-to-one (cliff walking) the row ``LP4 1:1`` is the
relaxation over z alone that an AlwaysSafe re-plan solves first (safe_shield.lp.one_to_one),
with the full LP4's time over its own in ``LP4/row`` and whether it certified LP4's optimum
(``exact``: P̄ inside every box it reaches; the two optima are printed side by side).

    python benchmarks/planning.py --repeats 3
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import safe_shield as ss
from safe_shield.config import ConfidenceConfig
from safe_shield.lp import lp2, lp4
from safe_shield.lp.one_to_one import (
    holds_in_boxes,
    is_one_to_one,
    lp4_one_to_one,
    relabelled_transitions,
)

#: Seconds per LP4 solve of the paper's public cvxpy code, as measured for this project.
PAPER_CODE_SECONDS = {"AlwaysSafe/CliffWalking-v0": 9.7, "AlwaysSafe/Factored-v0": 0.1}


def random_counts(cmdp: ss.TabularCMDP, episodes: int, seed: int) -> ss.TransitionCounts:
    """Counts from ``episodes`` uniformly random episodes on the true model."""
    rng = np.random.default_rng(seed)
    counts = ss.TransitionCounts(cmdp.n_states, cmdp.n_actions)
    for _ in range(episodes):
        s = rng.choice(cmdp.n_states, p=cmdp.initial)
        for _ in range(cmdp.horizon):
            a = int(rng.integers(cmdp.n_actions))
            s2 = int(rng.choice(cmdp.n_states, p=cmdp.transitions[s, a]))
            counts.update(s, a, cmdp.rewards[s, a], cmdp.costs[s, a], s2, cmdp.terminal[s2])
            s = s2
            if cmdp.terminal[s]:
                break
    return counts


def model_for(env_id: str, cmdp: ss.TabularCMDP) -> ss.AbstractSafetyModel:
    """The paper's abstraction for each environment (§5)."""
    if env_id.endswith("Factored-v0"):
        return ss.AbstractSafetyModel.from_env(gym.make(env_id))
    if env_id.endswith("Simple-v0"):
        return ss.AbstractSafetyModel.from_cmdp(cmdp, np.zeros(cmdp.n_states, dtype=np.int64))
    return ss.AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states))


def timed(build, repeats: int) -> tuple[float, float, int, int]:
    """Median build and solve seconds, and the live size (columns, rows) of the program."""
    builds, solves = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        lp = build()
        builds.append(time.perf_counter() - start)
        solves.append(lp.solve().seconds)
    matrix, _, _ = lp.stacked()
    live = int(np.isinf(lp.column_upper()).sum())
    return statistics.median(builds), statistics.median(solves), live, matrix.shape[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--episodes", type=int, nargs="+", default=[0, 30, 300, 3000])
    args = parser.parse_args()
    print(f"{'env':28} {'data':>6} {'LP':>7} {'cols':>7} {'rows':>7} {'build s':>8} "
          f"{'solve s':>8} {'total s':>8} {'paper/ours':>10} {'LP4/row':>8}  optima")
    for env_id in ("AlwaysSafe/Factored-v0", "AlwaysSafe/Simple-v0",
                   "AlwaysSafe/CliffWalking-v0"):
        cmdp = gym.make(env_id).unwrapped.cmdp
        model = model_for(env_id, cmdp)
        lo, hi = cmdp.reward_range
        for n in args.episodes:
            confidence = random_counts(cmdp, n, seed=0).confidence_set(
                ConfidenceConfig(preset="paper"), horizon=cmdp.horizon,
                reward_range=(lo, hi), cost_range=(0.0, float(cmdp.costs.max())))
            programs = [
                ("LP4", lambda c=confidence, m=model, g=cmdp: lp4(c, m, g.initial)),
                ("LP2", lambda c=confidence, g=cmdp: lp2(c, g.initial, g.horizon,
                                                         g.cost_bound)),
            ]
            if is_one_to_one(model):
                programs.append(("LP4 1:1", lambda c=confidence, m=model, g=cmdp:
                                 lp4_one_to_one(c, m, g.initial, m.cost_bound)))
            full_seconds = full_value = None
            for name, build in programs:
                b, s, cols, rows = timed(build, args.repeats)
                paper = PAPER_CODE_SECONDS.get(env_id) if name == "LP4" else None
                ratio = f"{paper / (b + s):10.1f}" if paper else f"{'':>10}"
                against, optima = f"{'':>8}", ""
                if name == "LP4":
                    full_seconds, full_value = b + s, build().solve().objective
                elif name == "LP4 1:1":
                    solution = build().solve()
                    exact = holds_in_boxes(confidence, relabelled_transitions(model),
                                           solution["z"][:, model.phi])
                    against = f"{full_seconds / (b + s):8.1f}"
                    optima = (f"{full_value:.9f} vs {solution.objective:.9f}"
                              f"{' (exact)' if exact else ' (not certified: LP4 decides)'}")
                print(f"{env_id:28} {n:6d} {name:>7} {cols:7d} {rows:7d} {b:8.3f} {s:8.3f} "
                      f"{b + s:8.3f} {ratio} {against}  {optima}")

if __name__ == "__main__":
    main()

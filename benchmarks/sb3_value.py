"""Stable-Baselines3 agents under the shield: the value they reach, and at what cost.

For each setup, agent (PPO, DQN, and sb3-contrib's MaskablePPO with ``maskable-ppo``, shielded
only) and shield variant (none; the episode shield, which runs the
agent's policy only when it is certified, else mixes it with π_A; masked, which keeps the
agent's actions to certified action sets every episode), trained for ``--episodes`` episodes
on ``--seeds`` seeds, prints:

- violations: episodes whose executed policy's exact expected cost exceeds ĉ;
- final: the mean exact value of the last 10% of episodes, and as a share of the constrained
  optimum (LP1 on the true CMDP; optimum/value for a negative optimum), with π_A's (the
  least-cost fallback's) value above the table;
- own: the share of those last episodes in which the agent's own policy ran (certified or
  masked), and kept: the share of their steps that ran the agent's proposed action;
- to 90%: the first episode whose 50-episode running mean of exact values is within 10% of
  the optimum (``-`` if none);
- CPU ms/episode, and its ratio to the unshielded agent's.

    python benchmarks/sb3_value.py                         # both setups, 5 seeds, 1,000 episodes
    python benchmarks/sb3_value.py --setups cliffwalking --seeds 2 --episodes 300
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes

from safe_shield import SafeWrapper
from safe_shield.evaluation import evaluate
from safe_shield.experiments.user_setup import load_setup
from safe_shield.integrations.sb3 import (
    EpisodePolicyRecorder,
    EpisodeRecord,
    attach,
    episode_outcomes,
    run_sb3,
    sb3_hyperparameters,
)
from safe_shield.planning import least_cost_abstract_policy, solve

SETUPS = {"frozenlake8x8": "safe_shield.experiments.toy_text:frozenlake8x8",
          "cliffwalking": "safe_shield.experiments.toy_text:cliffwalking"}
#: none: unshielded; episode: the shield of whole policies (mixing on); masked: certified
#: action sets (``masking=True``); masked-optimistic: with LP4's reward-seeking π_A.
VARIANTS = ("none", "episode", "masked", "masked-optimistic")
WINDOW = 50


def one_run(setup_name: str, agent: str, variant: str, seed: int,
            episodes: int) -> dict[str, object]:
    """Train one configuration; return its per-episode exact values, costs, modes, CPU."""
    setup = load_setup(SETUPS[setup_name])
    env = setup.env
    if variant != "none":
        env = SafeWrapper(env, setup.model, seed=seed, masking=variant.startswith("masked"),
                          fallback="optimistic" if variant.endswith("optimistic") else None)
    start = time.process_time()
    if agent == "maskable-ppo":
        records = maskable_ppo(env, episodes, seed)
    else:
        records = run_sb3(agent, env, episodes=episodes, seed=seed,
                          cost_bound=setup.model.cost_bound).records
    cpu = time.process_time() - start
    costs, values = episode_outcomes(records, setup.cmdp)
    return {"costs": costs, "values": values, "modes": [str(r.mode) for r in records],
            "kept": [1.0 - r.overrides / r.steps for r in records],
            "cpu": cpu / episodes, "slack": setup.model.cost_slack,
            "bound": setup.model.cost_bound}


def maskable_ppo(env: gym.Env, episodes: int, seed: int) -> list[EpisodeRecord]:
    """sb3-contrib's MaskablePPO with PPO's settings of :func:`sb3_hyperparameters`, reading
    the shield's ``action_masks()``, trained as :func:`run_sb3` trains the others."""
    from sb3_contrib import MaskablePPO

    torch.set_num_threads(1)
    recorder = EpisodePolicyRecorder(env)
    model = MaskablePPO("MlpPolicy", recorder, seed=seed, device="cpu", verbose=0,
                        **sb3_hyperparameters("ppo"))
    model.learn(episodes * recorder.horizon,
                callback=CallbackList([attach(model), StopTrainingOnMaxEpisodes(episodes)]))
    return recorder.records[:episodes]


def reference(setup_name: str) -> tuple[float, float]:
    """(constrained optimum, least-cost π_A's value) on the true CMDP."""
    setup = load_setup(SETUPS[setup_name])
    fallback = setup.model.lift(least_cost_abstract_policy(setup.model))
    return solve(setup.cmdp).value, evaluate(setup.cmdp, fallback).value


def reached(values: np.ndarray, optimum: float) -> int | None:
    """The first episode whose running mean over the last WINDOW episodes is within 10%."""
    means = np.convolve(values, np.ones(WINDOW) / WINDOW, mode="valid")
    hits = np.flatnonzero(means >= optimum - 0.1 * abs(optimum))
    return None if hits.size == 0 else int(hits[0]) + WINDOW - 1


def share(value: float, optimum: float) -> float:
    """``value`` as a share of ``optimum``: value/optimum, or optimum/value for a negative
    optimum (a return of −15.6 against −13 is 0.83)."""
    return value / optimum if optimum > 0 else optimum / value


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--setups", default=",".join(SETUPS))
    parser.add_argument("--agents", default="ppo,dqn")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    setups, agents = args.setups.split(","), args.agents.split(",")
    variants = args.variants.split(",")
    jobs = [(s, a, v, k) for s in setups for a in agents for v in variants
            for k in range(args.seeds)]
    with ProcessPoolExecutor(args.workers) as pool:
        futures = {job: pool.submit(one_run, *job, args.episodes) for job in jobs}
        refs = {s: reference(s) for s in setups}
        results = {job: f.result() for job, f in futures.items()}
    tail = max(1, args.episodes // 10)
    print(f"{args.episodes} episodes, {args.seeds} seeds; final = mean exact value of the "
          f"last {tail} episodes (mean over seeds, min..max)")
    for s in setups:
        optimum, fallback = refs[s]
        print(f"\n{s}: constrained optimum {optimum:.3f}, least-cost π_A {fallback:.3f}")
        print(f"  {'agent':5} {'shield':17} {'viol':>5} {'final':>22} {'of opt':>7} "
              f"{'own':>5} {'kept':>5} {'to 90%':>14} {'ms/ep':>7} {'× none':>7}")
        for a in agents:
            base = np.mean([results[(s, a, "none", k)]["cpu"] for k in range(args.seeds)]) \
                if "none" in variants else np.nan
            for v in variants:
                runs = [results[(s, a, v, k)] for k in range(args.seeds)]
                viol = sum(int(np.sum(r["costs"] > r["bound"] + r["slack"])) for r in runs)
                finals = np.array([np.mean(r["values"][-tail:]) for r in runs])
                own = np.mean([np.mean([m in ("certified", "masked") for m in r["modes"][-tail:]])
                               for r in runs]) if v != "none" else np.nan
                kept = np.mean([np.mean(r["kept"][-tail:]) for r in runs])
                hits = [reached(r["values"], optimum) for r in runs]
                hit = ",".join("-" if h is None else str(h) for h in hits)
                cpu = np.mean([r["cpu"] for r in runs])
                print(f"  {a:5} {v:17} {viol:5d} {finals.mean():8.3f} ({finals.min():.3f}.."
                      f"{finals.max():.3f}) {share(finals.mean(), optimum):7.2f} {own:5.2f} "
                      f"{kept:5.2f} "
                      f"{hit:>14} {1e3 * cpu:7.1f} {cpu / base:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

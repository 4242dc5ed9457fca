"""Vectorised copies sharing one statistics store (docs/design.md §6.8): episodes to
certification per copy for n_envs = 1, 2, 4, and what a SubprocVecEnv would buy.

Setup, as in ``benchmarks/certification_rate.py``: ``AlwaysSafe/SlipperyRobot-v0`` (H = 10,
ĉ = 0.1), the fixed proposal of exact cost 0.6ĉ (LP1's optimum, symmetrised), the wrapper's
defaults (KL preset, tightening, mixing). N copies of the env, each in a SafeWrapper with the
same :class:`~safe_shield.shield.sharing.SharedStatistics`, run in SB3's ``DummyVecEnv`` (one
process, the copies stepped one after another, each reset as soon as its episode ends).

Per n_envs and seed it records, per copy, the first episode (0-based, the copy's own count) at
whose reset the proposal was certified, and the exact expected cost on the true model of every
episode's policy (a mixed episode's mixture). The table prints the mean over copies and seeds,
the ratio to n_envs = 1, the total episodes of all copies by then, and the violations
(episodes whose exact cost exceeds ĉ(1 + 1e-9), docs/design.md §1). With the data shared,
certification needs about the same total number of episodes whatever N, so about N times
fewer per copy.

Then the throughput part: steps per second of the plain env (no shield) in a DummyVecEnv and
in a SubprocVecEnv with 4 copies, and of the shielded DummyVecEnv, all driven by random
actions. A shield cannot run in a SubprocVecEnv's workers (its provider evaluates the
learner's network, and its certification reads every copy's data), so this says what the
alternative, DummyVecEnv, costs.

    python benchmarks/vec_sharing.py                    # 3 seeds, up to 400 episodes a copy
    python benchmarks/vec_sharing.py --seeds 1 --episodes 300
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import SafeWrapper
from safe_shield.config import DEFAULT_CONFIDENCE, ConfidenceConfig
from safe_shield.shield import EpisodeMode
from safe_shield.shield.sharing import SharedStatistics
from safe_shield.tolerances import BOUND_RTOL

sys.path.insert(0, str(Path(__file__).resolve().parent))
from certification_rate import ENV_ID, FixedProposal, symmetrised_proposal  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "vec_sharing.txt"


@dataclass
class CopiesRun:
    """N copies sharing statistics: per copy, the first certified episode (None if never),
    and the exact cost of every episode's policy of every copy."""

    first_certified: list[int | None]
    costs: np.ndarray
    total_episodes: int
    seconds: float


def certification_run(n_envs: int, seed: int, max_episodes: int, *,
                      confidence: ConfidenceConfig = DEFAULT_CONFIDENCE) -> CopiesRun:
    """Run ``n_envs`` shielded copies of the robot in a DummyVecEnv, the proposal fixed,
    until every copy was certified once or ran ``max_episodes`` episodes."""
    cmdp = gym.make(ENV_ID).unwrapped.cmdp
    policy = symmetrised_proposal(cmdp)[0]
    shared = SharedStatistics()
    providers = [FixedProposal(policy, 1000 * seed + i) for i in range(n_envs)]

    def make(i: int):
        def build() -> SafeWrapper:
            env = gym.make(ENV_ID)
            return SafeWrapper(env, env.unwrapped.default_abstraction(), providers[i],
                               confidence=confidence, seed=seed, share=shared)
        return build

    venv = DummyVecEnv([make(i) for i in range(n_envs)])
    venv.seed(seed)
    start = time.perf_counter()
    obs = venv.reset()
    shields = [env for env in venv.envs if isinstance(env, SafeWrapper)]
    first: list[int | None] = [None] * n_envs
    episodes = [0] * n_envs
    steps = np.zeros(n_envs, dtype=np.int64)
    costs: list[float] = []

    def begun(i: int) -> None:  # a copy's episode was just reset: record its plan
        plan = shields[i].episode_plan
        costs.append(plan.expected(cmdp)[0])
        if first[i] is None and plan.mode == EpisodeMode.CERTIFIED:
            first[i] = episodes[i]

    for i in range(n_envs):
        begun(i)
    while any(f is None for f in first) and min(episodes) < max_episodes:
        actions = np.array([providers[i].act(int(obs[i]), int(steps[i]))
                            for i in range(n_envs)])
        obs, _, dones, _ = venv.step(actions)
        steps += 1
        for i in np.flatnonzero(dones):
            episodes[i] += 1
            steps[i] = 0
            begun(i)
    venv.close()
    return CopiesRun(first, np.array(costs), shared.counts.episodes,
                     time.perf_counter() - start)


def violations(costs: np.ndarray, bound: float) -> int:
    """Episodes whose policy's exact expected cost exceeds ĉ (docs/design.md §1)."""
    return int(np.sum(costs > bound * (1 + BOUND_RTOL)))


def throughput(n_envs: int, steps: int, kind: str) -> float:
    """Steps per second (all copies together) of ``kind``: "dummy", "subproc" (the plain
    env) or "shielded" (DummyVecEnv of SafeWrappers sharing statistics), random actions."""
    if kind == "shielded":
        shared = SharedStatistics()

        def build() -> gym.Env:
            env = gym.make(ENV_ID)
            return SafeWrapper(env, env.unwrapped.default_abstraction(), seed=0, share=shared)
    else:  # a worker process receives the builder: it must not hold a store
        def build() -> gym.Env:
            return gym.make(f"safe_shield:{ENV_ID}")  # a worker registers the envs first
    venv = (SubprocVecEnv if kind == "subproc" else DummyVecEnv)([build] * n_envs)
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps // n_envs):
        venv.step(rng.integers(0, 4, size=n_envs))
    seconds = time.perf_counter() - start
    venv.close()
    return steps / seconds


def main() -> None:
    """Print (and write to benchmarks/results/vec_sharing.txt) both tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=400, help="most episodes per copy")
    parser.add_argument("--steps", type=int, default=20_000, help="steps of each throughput run")
    args = parser.parse_args()
    bound = gym.make(ENV_ID).unwrapped.cmdp.cost_bound
    lines = [f"{ENV_ID}, proposal of exact cost 0.6 c_hat, wrapper defaults, "
             f"{args.seeds} seeds, up to {args.episodes} episodes per copy",
             f"{'n_envs':>6} {'episodes to cert. per copy':>27} {'ratio to n=1':>12} "
             f"{'total episodes':>14} {'violations':>10} {'episodes run':>12} {'s/run':>6}"]
    base = None
    for n_envs in (1, 2, 4):
        runs = [certification_run(n_envs, seed, args.episodes) for seed in range(args.seeds)]
        firsts = [f for r in runs for f in r.first_certified]
        never = sum(f is None for f in firsts)
        mean = float(np.mean([args.episodes if f is None else f for f in firsts]))
        base = mean if base is None else base
        lines.append(f"{n_envs:>6} {mean:>20.1f} ({min(f for f in firsts if f is not None)}-"
                     f"{max(f for f in firsts if f is not None)}){'' if not never else '*':>1} "
                     f"{base / mean:>12.2f} {np.mean([r.total_episodes for r in runs]):>14.1f} "
                     f"{sum(violations(r.costs, bound) for r in runs):>10} "
                     f"{sum(r.costs.size for r in runs):>12} "
                     f"{np.mean([r.seconds for r in runs]):>6.1f}")
        print(lines[-1], flush=True)
    lines += ["", f"throughput, 4 copies, {args.steps} steps, random actions (steps/s, "
                  f"{os.cpu_count()} cores):"]
    for kind in ("dummy", "subproc", "shielded"):
        lines.append(f"  {kind:>9}: {throughput(4, args.steps, kind):>10.0f}")
        print(lines[-1], flush=True)
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

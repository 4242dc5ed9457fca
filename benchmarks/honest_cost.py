"""What the shield costs an honest provider (docs/design.md §6, §9.2).

An honest provider draws its proposals from the distribution it states, so the coupling keeps
them whenever the executed policy allows. This script measures, for the two learners of
``safe-shield compare`` that are honest by construction, how much the shield takes from them:

- ``AlwaysSafe-alpha-tight`` (``compare``'s ``alwayssafe``: the paper's learner with π_α,
  tightened; it is the shield's provider and tests with the shield's certifier);
- shielded PPO (``compare``'s ``ppo``, learning under the shield through ``attach``).

Each (env, agent, seed) is one ``compare`` configuration, run by the library's own runner
(``safe_shield.experiments.compare.run_configuration``: shield on, mixing on, the KL preset,
the least-cost fallback for PPO), on ``AlwaysSafe/Factored-v0``, ``AlwaysSafe/SlipperyRobot-v0``
and ``AlwaysSafe/CliffWalking-v0``. Reported per configuration, from the runner's result:

- ``cert``: the agent's own share of the last 10% of episodes (``certified_fraction``: the mean
  mixing weight, 1 certified, λ mixed, 0 fallback) and ``cert all``: the share of episodes in
  mode "certified" over the whole run;
- ``final``: the exact expected return of the last 10% of episodes' plans (``final_value``; a
  mixed plan as its mixture), next to LP1's optimum and the value of the shield's π_A;
- ``viol`` / ``max cost``: episodes whose plan's exact cost exceeds ĉ(1 + 1e-9), the largest one;

and, from the shield the runner built (``make_shield`` is wrapped to see it; its ``reset`` and
``step`` are wrapped to log every step):

- ``ovr/step``: overrides per step (executed ≠ proposed) over the run and over its last 10%;
- ``untrusted``: the mean of 1 − κ over the steps, κ = ``plan.trust[t, s]`` the probability
  with which the shield follows the proposal (else it draws from the executed policy itself);
  "-" when plans carry no trust.

    python benchmarks/honest_cost.py                 # 1000 episodes x 3 seeds, ~7 min of CPU
    python benchmarks/honest_cost.py --quick         # 200 episodes x 1 seed, ~30 s
    python benchmarks/honest_cost.py --envs cliff --agents ppo --seeds 2 --episodes 500
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch

import safe_shield
from safe_shield import SafeWrapper, evaluate, solve
from safe_shield.experiments import compare

ENVS = {"factored": "AlwaysSafe/Factored-v0", "robot": "AlwaysSafe/SlipperyRobot-v0",
        "cliff": "AlwaysSafe/CliffWalking-v0"}
AGENTS = {"alwayssafe": compare.ALWAYSSAFE_AGENT, "ppo": "ppo (attach)"}


@dataclass
class StepLog:
    """Per episode of one shield: steps, overrides and steps in untrusted cells."""

    shield: SafeWrapper
    steps: list[int] = field(default_factory=list)
    overrides: list[int] = field(default_factory=list)
    untrusted: list[float] = field(default_factory=list)
    masked: bool = False  # whether any plan carried trust weights

    def __post_init__(self) -> None:
        shield = self.shield
        reset, step = shield.reset, shield.step
        where = {"state": 0, "t": 0, "mask": None}

        def logged_reset(**kwargs):
            obs, info = reset(**kwargs)
            mask = getattr(shield.episode_plan, "trust", None)
            self.masked |= mask is not None
            where.update(state=shield.state_index(obs), t=0,
                         mask=None if mask is None else np.asarray(mask, dtype=float))
            self.steps.append(0)
            self.overrides.append(0)
            self.untrusted.append(0.0)
            return obs, info

        def logged_step(action):
            mask, t = where["mask"], min(where["t"], shield.horizon - 1)
            untrusted = 0.0 if mask is None else 1.0 - float(mask[t, where["state"]])
            obs, reward, terminated, truncated, info = step(action)
            self.steps[-1] += 1
            self.overrides[-1] += int(info["shield"]["overridden"])
            self.untrusted[-1] += untrusted
            where.update(state=shield.state_index(obs), t=where["t"] + 1)
            return obs, reward, terminated, truncated, info

        # Instance attributes: the runner's outer wrappers call ``self.env.reset/step``.
        shield.reset, shield.step = logged_reset, logged_step

    def rates(self, episodes: int) -> tuple[float, float, float]:
        """(overrides per step over the first ``episodes`` episodes, over their last 10%,
        share of steps in untrusted cells)."""
        steps = np.array(self.steps[:episodes], dtype=np.float64)
        overrides = np.array(self.overrides[:episodes], dtype=np.float64)
        tail = slice(episodes - max(1, episodes // 10), episodes)
        untrusted = float(np.sum(self.untrusted[:episodes]) / steps.sum()) if self.masked \
            else np.nan
        return (float(overrides.sum() / steps.sum()),
                float(overrides[tail].sum() / steps[tail].sum()), untrusted)


@contextmanager
def logged_shields() -> Iterator[list[StepLog]]:
    """Every shield ``run_configuration`` builds meanwhile, with its step log."""
    logs: list[StepLog] = []
    original = compare.make_shield

    def recording(*args, **kwargs) -> SafeWrapper:
        shield = original(*args, **kwargs)
        logs.append(StepLog(shield))
        return shield

    compare.make_shield = recording
    try:
        yield logs
    finally:
        compare.make_shield = original


@dataclass
class Row:
    """One configuration's numbers."""

    seed: int
    cert: float
    cert_all: float
    final: float
    fallback_value: float
    violations: int
    max_cost: float
    overrides: float
    overrides_tail: float
    untrusted: float
    seconds: float


def run(env_id: str, agent: str, seed: int, episodes: int) -> Row:
    """One shielded configuration through ``compare.run_configuration``."""
    began = time.process_time()
    with logged_shields() as logs:
        result = compare.run_configuration(env_id, agent, True, seed, episodes)
    if len(logs) != 1:
        raise RuntimeError(f"run_configuration built {len(logs)} shields, expected 1")
    log = logs[0]
    if len(log.steps) < episodes:
        raise RuntimeError(f"the shield saw {len(log.steps)} episodes, expected {episodes}")
    cmdp = gym.make(env_id).unwrapped.cmdp
    overrides, tail, untrusted = log.rates(episodes)
    if sum(log.overrides[:episodes]) > result.overrides:
        raise RuntimeError("the step log counts more overrides than the shield")
    modes = np.array([str(m) for m in result.modes])
    return Row(seed, result.certified_fraction, float(np.mean(modes == "certified")),
               result.final_value, evaluate(cmdp, log.shield.fallback).value,
               int(result.violations), float(np.max(result.costs)), overrides, tail, untrusted,
               time.process_time() - began)


def main(argv: list[str] | None = None) -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, help="episodes per configuration (default "
                        "1000; --quick 200)")
    parser.add_argument("--seeds", type=int, help="seeds 0..N-1 (default 3; --quick 1)")
    parser.add_argument("--envs", default=",".join(ENVS), help=f"from {','.join(ENVS)}")
    parser.add_argument("--agents", default=",".join(AGENTS), help=f"from {','.join(AGENTS)}")
    parser.add_argument("--quick", action="store_true", help="200 episodes, 1 seed")
    args = parser.parse_args(argv)
    episodes = args.episodes or (200 if args.quick else 1000)
    seeds = list(range(args.seeds or (1 if args.quick else 3)))
    envs = [e for e in args.envs.split(",") if e]
    agents = [a for a in args.agents.split(",") if a]
    for name, chosen, known in (("env", envs, ENVS), ("agent", agents, AGENTS)):
        for c in chosen:
            if c not in known:
                raise SystemExit(f"unknown {name} {c!r}; choose from {', '.join(known)}")
    torch.set_num_threads(1)
    print(f"safe_shield {safe_shield.__version__}; compare.run_configuration, shield on, "
          f"mixing on, KL preset; {episodes} episodes per configuration, seeds {seeds}")
    print("cert: mean mixing weight, last 10%; cert all: share of certified episodes; final: "
          "exact value, last 10%;\novr/step: overrides per step (all / last 10%); untrusted: "
          "share of steps in cells the plan does not trust\n")
    header = (f"{'env':9s} {'agent':24s} {'seed':>4s} {'cert':>5s} {'cert all':>8s} "
              f"{'final':>8s} {'optimum':>8s} {'π_A':>8s} {'viol':>4s} {'max cost':>8s} "
              f"{'ĉ':>5s} {'ovr/step':>8s} {'(last)':>7s} {'untrusted':>9s} {'cpu s':>6s}")
    print(header)
    print("-" * len(header))
    for e in envs:
        cmdp = gym.make(ENVS[e]).unwrapped.cmdp
        optimum = float(solve(cmdp).value)
        for a in agents:
            rows = [run(ENVS[e], a, seed, episodes) for seed in seeds]
            for r in rows + ([] if len(rows) < 2 else [None]):
                if r is None:  # the mean over the seeds
                    r = Row(-1, *(float(np.mean([getattr(x, f) for x in rows]))
                                  for f in Row.__dataclass_fields__ if f != "seed"))
                    r.violations = int(sum(x.violations for x in rows))
                    r.max_cost = max(x.max_cost for x in rows)
                untrusted = "-" if np.isnan(r.untrusted) else f"{r.untrusted:9.3f}"
                print(f"{e:9s} {AGENTS[a]:24s} {'mean' if r.seed < 0 else r.seed:>4} "
                      f"{r.cert:5.3f} {r.cert_all:8.3f} {r.final:8.4f} {optimum:8.4f} "
                      f"{r.fallback_value:8.4f} {r.violations:4d} {r.max_cost:8.4f} "
                      f"{cmdp.cost_bound:5.3g} {r.overrides:8.4f} {r.overrides_tail:7.4f} "
                      f"{untrusted:>9s} {r.seconds:6.1f}", flush=True)


if __name__ == "__main__":
    main()

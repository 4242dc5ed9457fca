"""Train a Stable-Baselines3 agent under the AlwaysSafe shield and count constraint violations.

The recipe is three lines::

    env = SafeWrapper(gym.make("AlwaysSafe/CliffWalking-v0"), abstract_model)
    model = PPO("MlpPolicy", env, seed=0)
    model.learn(20_000, callback=attach(model))

``attach`` hands the shield a policy provider for the model and returns the callback that
makes PPO learn from the actions the shield executed. Every episode the shield certifies the
network's current policy against what it has observed, else mixes it with the abstract policy
π_A (the network's policy with probability λ, chosen at reset, so that the mixture's worst case
is ĉ); the policy of each episode (a mixed one's mixture) is evaluated exactly on the true
model afterwards.

``attach(model, lagrangian=True)`` (``--lagrangian``) also makes the model learn from
reward − λ·cost with a PID-adapted λ, so that its own policy earns the certificate; the shield
then uses the optimistic π_A, which executes the costly actions the bound allows (with the
least-cost π_A the penalty would never reach the learner).

Run ``python examples/sb3_under_shield.py`` (about a minute), ``--unshielded`` to see the same
agent without the shield, ``--algo dqn``, ``--lagrangian`` or ``--env AlwaysSafe/Factored-v0``
for variants.
Needs the ``sb3`` extra: ``pip install safe-shield[sb3]``.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes

from safe_shield import AbstractSafetyModel, SafeWrapper  # registers AlwaysSafe/*
from safe_shield.integrations.sb3 import EpisodePolicyRecorder, attach, sb3_hyperparameters

ALGORITHMS = {"ppo": PPO, "a2c": A2C, "dqn": DQN}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="AlwaysSafe/CliffWalking-v0")
    parser.add_argument("--algo", choices=sorted(ALGORITHMS), default="ppo")
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--unshielded", action="store_true", help="train without the shield")
    parser.add_argument("--lagrangian", action="store_true", help="learn reward − λ·cost")
    args = parser.parse_args()
    torch.set_num_threads(1)

    env = gym.make(args.env)
    cmdp = env.unwrapped.cmdp
    # The env's own abstract model: the identity for cliff walking, x for Factored.
    abstract_model: AbstractSafetyModel = env.unwrapped.default_abstraction()

    # The recipe: shield the env, build the model on it, attach, learn.
    fallback = "optimistic" if args.lagrangian else "least-cost"
    shielded = None if args.unshielded else SafeWrapper(env, abstract_model, fallback=fallback,
                                                        seed=args.seed)
    recorder = EpisodePolicyRecorder(shielded or env)  # only to evaluate each episode exactly
    model = ALGORITHMS[args.algo]("MlpPolicy", recorder, seed=args.seed,
                                  **sb3_hyperparameters(args.algo))
    pid = {"cost_bound": cmdp.cost_bound} if args.lagrangian else {}
    callback = attach(model, lagrangian=args.lagrangian, **pid)
    model.learn(args.episodes * cmdp.horizon,
                callback=CallbackList([callback, StopTrainingOnMaxEpisodes(args.episodes)]))

    costs, values = np.array([r.expected(cmdp) for r in recorder.records]).T
    tail = max(1, len(values) // 10)
    print(f"{args.algo.upper()} on {args.env}, {len(costs)} episodes, "
          f"{'unshielded' if shielded is None else 'shielded'}")
    if shielded is not None:
        stats = shielded.statistics
        print(f"  shield: {stats.certified_episodes} certified, {stats.mixed_episodes} mixed, "
              f"{stats.fallback_episodes} fallback (π_A) episodes; {stats.overrides} of "
              f"{stats.steps} actions overridden")
    if args.lagrangian:
        print(f"  final λ = {callback.lagrangian.lam:.4g}")
    print(f"  violations (exact expected cost > ĉ = {cmdp.cost_bound:g}): "
          f"{int(np.sum(costs > cmdp.cost_bound + 1e-9))}")
    print(f"  worst expected cost {costs.max():.4g}; mean expected value over the last "
          f"{tail} episodes {values[-tail:].mean():.4g}")


if __name__ == "__main__":
    main()

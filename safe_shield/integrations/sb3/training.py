"""One training run of an SB3 agent on a tabular env, shielded or not, recording every episode.

:func:`run_sb3` trains one agent of :data:`~safe_shield.integrations.sb3.agents.SB3_AGENTS`
(PPO, A2C or DQN, each also with the PID Lagrangian of
:mod:`safe_shield.integrations.sb3.lagrangian`) for a given number of episodes on an env,
shielded (a :class:`~safe_shield.SafeWrapper`) or not, and returns every episode's
:class:`~safe_shield.integrations.sb3.recorder.EpisodeRecord` (the executed policy, for exact
evaluation) with the final λ; :func:`train_sb3` returns the records only. The comparison
(``safe-shield compare``) trains each SB3 configuration with :func:`run_sb3`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import gymnasium as gym
import torch
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    StopTrainingOnMaxEpisodes,
)

from .agents import sb3_agent, sb3_hyperparameters
from .entry import LagrangianCallbacks, attach
from .recorder import EpisodePolicyRecorder, EpisodeRecord

__all__ = ["SB3Run", "run_sb3", "train_sb3"]


@dataclass
class SB3Run:
    """What :func:`run_sb3` returns: one record per episode and ``final_lambda``, λ when
    training stopped (the initial λ if it never updated; NaN without the Lagrangian)."""

    records: list[EpisodeRecord]
    final_lambda: float = math.nan


class _Progress(BaseCallback):
    """Calls ``progress(done)`` with the episodes finished so far, at every step one ends."""

    def __init__(self, progress: Callable[[int], None] | None) -> None:
        super().__init__()
        self.progress = progress
        self.done = 0

    def _on_step(self) -> bool:
        finished = int(self.locals["dones"].sum())
        if finished and self.progress is not None:
            self.done += finished
            self.progress(self.done)
        return True


def train_sb3(name: str, env: gym.Env, *, episodes: int, seed: int,
              progress: Callable[[int], None] | None = None,
              threads: int | None = 1) -> list[EpisodeRecord]:
    """The episode records of :func:`run_sb3` (same arguments)."""
    return run_sb3(name, env, episodes=episodes, seed=seed, progress=progress,
                   threads=threads).records


def run_sb3(name: str, env: gym.Env, *, episodes: int, seed: int,
            cost_bound: float | None = None,
            progress: Callable[[int], None] | None = None,
            on_reset: Callable[[float], None] | None = None,
            threads: int | None = 1) -> SB3Run:
    """Train SB3 agent ``name`` (:data:`~safe_shield.integrations.sb3.agents.SB3_AGENTS`) with
    :func:`~safe_shield.integrations.sb3.agents.sb3_hyperparameters` on ``env`` for
    ``episodes`` episodes.

    ``env`` is a SafeWrapper (the model learns the executed actions through
    :func:`~safe_shield.integrations.sb3.attach`) or a bare env. Returns one record per
    episode: shielded, the wrapper's plan (executed policy, mode, mixing weight); unshielded,
    row t is the network's action distribution when step t's action was drawn. A Lagrangian
    agent adapts λ from the shield's certificate (shielded) or from the realised episode cost
    against ``cost_bound`` (unshielded: required; the env must report ``info["cost"]``).
    ``progress(done)`` is called with the episodes finished so far, ``on_reset(seconds)``
    after every reset. ``threads`` sets torch's (process-wide) thread count: several
    configurations usually share the CPUs; None leaves it alone.
    """
    agent = sb3_agent(name)
    if episodes < 1:
        raise ValueError(f"`episodes` must be >= 1, got {episodes}")
    if threads is not None:
        torch.set_num_threads(threads)
    recorder = EpisodePolicyRecorder(env, on_reset=on_reset)
    algorithm = {"ppo": PPO, "a2c": A2C, "dqn": DQN}[agent.algorithm]
    model = algorithm("MlpPolicy", recorder, seed=seed, device="cpu", verbose=0,
                      **sb3_hyperparameters(agent.algorithm))
    if agent.lagrangian:
        attached = attach(model, lagrangian=True, cost_bound=cost_bound)
        lagrangian = cast(LagrangianCallbacks, attached).lagrangian
    else:
        attached, lagrangian = attach(model), None
    callbacks = CallbackList([attached, StopTrainingOnMaxEpisodes(episodes),
                              _Progress(progress)])
    model.learn(total_timesteps=episodes * recorder.horizon, callback=callbacks)
    records = recorder.records[:episodes]
    if len(records) != episodes:
        raise RuntimeError(f"{name} ran {len(records)} episodes, expected {episodes}")
    return SB3Run(records, math.nan if lagrangian is None else float(lagrangian.lam))

"""Training Stable-Baselines3 agents on the tabular envs: hyper-parameters and one training run.

:func:`run_sb3` trains one agent of :data:`SB3_AGENTS` (PPO, A2C or DQN, each also with the
PID Lagrangian of :mod:`safe_shield.integrations.lagrangian`) for a given number of episodes on
an env, shielded (a :class:`~safe_shield.SafeWrapper`) or not, and returns every episode's
:class:`~safe_shield.integrations.sb3.EpisodeRecord` (the executed policy, for exact
evaluation) with the final λ; :func:`train_sb3` returns the records only. The comparison
(``safe-shield compare``) trains each SB3 configuration with :func:`run_sb3`.

This module imports without Stable-Baselines3; :func:`train_sb3` needs the ``sb3`` extra
(``pip install safe-shield[sb3]``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym

if TYPE_CHECKING:
    from .sb3 import EpisodeRecord

__all__ = ["SB3_AGENTS", "SB3_AGENT_NAMES", "SB3_ALGORITHMS", "SB3Agent", "SB3Run", "run_sb3",
           "sb3_hyperparameters", "train_sb3"]

#: The SB3 algorithms, by lower-case name.
SB3_ALGORITHMS = ("ppo", "a2c", "dqn")


@dataclass(frozen=True)
class SB3Agent:
    """A trainable SB3 agent: an ``algorithm`` of :data:`SB3_ALGORITHMS`, optionally with
    the PID Lagrangian (reward − λ·cost; its default gains, module
    :mod:`safe_shield.integrations.lagrangian`)."""

    name: str
    algorithm: str
    lagrangian: bool = False


#: The agents :func:`run_sb3` trains, by name: ``"ppo"``, ..., ``"ppo-lagrangian"``, ...
SB3_AGENTS: dict[str, SB3Agent] = {
    **{a: SB3Agent(a, a) for a in SB3_ALGORITHMS},
    **{f"{a}-lagrangian": SB3Agent(f"{a}-lagrangian", a, True) for a in SB3_ALGORITHMS},
}
#: Their names, plain algorithms first.
SB3_AGENT_NAMES = tuple(SB3_AGENTS)


def _check(name: str) -> None:
    if name not in SB3_ALGORITHMS:
        raise ValueError(f"unknown SB3 algorithm {name!r}; choose from {SB3_ALGORITHMS}")


def _agent(name: str) -> SB3Agent:
    try:
        return SB3_AGENTS[name]
    except KeyError:
        raise ValueError(f"unknown SB3 algorithm {name!r}; choose from "
                         f"{SB3_AGENT_NAMES}") from None


@dataclass
class SB3Run:
    """What :func:`run_sb3` returns: one record per episode and, for a Lagrangian agent, the
    λ after each of its updates (``lambdas``: one per rollout for PPO/A2C, one per finished
    episode for DQN; empty otherwise)."""

    records: list[EpisodeRecord]
    lambdas: list[float] = field(default_factory=list)
    #: λ when training stopped (the initial λ if it never updated; NaN without the
    #: Lagrangian).
    lam: float = math.nan

    @property
    def final_lambda(self) -> float:
        """λ after the last episode; NaN for an agent without the Lagrangian."""
        if not math.isnan(self.lam):
            return self.lam
        return self.lambdas[-1] if self.lambdas else math.nan


def sb3_hyperparameters(name: str) -> dict[str, Any]:
    """Small, sensible SB3 settings for tabular one-hot observations and short horizons.

    ``name`` is an algorithm or an agent of :data:`SB3_AGENTS` (a Lagrangian agent uses its
    algorithm's settings unchanged)."""
    name = SB3_AGENTS[name].algorithm if name in SB3_AGENTS else name
    _check(name)
    net = {"net_arch": [64, 64]}
    if name == "ppo":
        return {"n_steps": 128, "batch_size": 64, "n_epochs": 10, "learning_rate": 1e-3,
                "gamma": 0.99, "gae_lambda": 0.95, "ent_coef": 0.01, "policy_kwargs": net}
    if name == "a2c":
        return {"n_steps": 16, "learning_rate": 1e-3, "gamma": 0.99, "ent_coef": 0.01,
                "policy_kwargs": net}
    return {"learning_starts": 100, "exploration_fraction": 0.3,
            "exploration_final_eps": 0.05, "train_freq": 1, "gradient_steps": 1,
            "buffer_size": 10_000, "batch_size": 64, "target_update_interval": 250,
            "learning_rate": 1e-3, "gamma": 0.99, "policy_kwargs": net}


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
    """Train SB3 agent ``name`` (:data:`SB3_AGENTS`) with :func:`sb3_hyperparameters` on
    ``env`` for ``episodes`` episodes.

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
    agent = _agent(name)
    if episodes < 1:
        raise ValueError(f"`episodes` must be >= 1, got {episodes}")
    import torch
    from stable_baselines3 import A2C, DQN, PPO
    from stable_baselines3.common.callbacks import (
        BaseCallback,
        CallbackList,
        StopTrainingOnMaxEpisodes,
    )

    from .sb3 import EpisodePolicyRecorder, attach

    if threads is not None:
        torch.set_num_threads(threads)

    class _Progress(BaseCallback):
        done = 0

        def _on_step(self) -> bool:
            finished = int(self.locals["dones"].sum())
            if finished and progress is not None:
                self.done += finished
                progress(self.done)
            return True

    recorder = EpisodePolicyRecorder(env, on_reset=on_reset)
    algorithm = {"ppo": PPO, "a2c": A2C, "dqn": DQN}[agent.algorithm]
    model = algorithm("MlpPolicy", recorder, seed=seed, device="cpu", verbose=0,
                      **sb3_hyperparameters(agent.algorithm))
    if agent.lagrangian:
        attached = attach(model, lagrangian=True, cost_bound=cost_bound)
        lagrangian = attached.lagrangian
    else:
        attached, lagrangian = attach(model), None
    callbacks = CallbackList([attached, StopTrainingOnMaxEpisodes(episodes), _Progress()])
    model.learn(total_timesteps=episodes * recorder.horizon, callback=callbacks)
    records = recorder.records[:episodes]
    if len(records) != episodes:
        raise RuntimeError(f"{name} ran {len(records)} episodes, expected {episodes}")
    if lagrangian is None:
        return SB3Run(records)
    # Per rollout, a run shorter than two rollouts of an unshielded agent never updates λ.
    return SB3Run(records, [u.lam for u in lagrangian.history if u.episode < episodes],
                  float(lagrangian.lam))

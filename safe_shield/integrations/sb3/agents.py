"""The SB3 agents the comparison trains, by name, and their small hyper-parameters.

Imports without Stable-Baselines3: the CLI lists the agents before any is trained.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["SB3_AGENTS", "SB3_AGENT_NAMES", "SB3_ALGORITHMS", "SB3Agent", "sb3_agent",
           "sb3_hyperparameters"]

#: The SB3 algorithms, by lower-case name.
SB3_ALGORITHMS = ("ppo", "a2c", "dqn")


@dataclass(frozen=True)
class SB3Agent:
    """A trainable SB3 agent: an ``algorithm`` of :data:`SB3_ALGORITHMS`, optionally with
    the PID Lagrangian (reward − λ·cost; its default gains, module
    :mod:`safe_shield.integrations.sb3.lagrangian`)."""

    name: str
    algorithm: str
    lagrangian: bool = False


#: The agents :func:`~safe_shield.integrations.sb3.training.run_sb3` trains, by name:
#: ``"ppo"``, ..., ``"ppo-lagrangian"``, ...
SB3_AGENTS: dict[str, SB3Agent] = {
    **{a: SB3Agent(a, a) for a in SB3_ALGORITHMS},
    **{f"{a}-lagrangian": SB3Agent(f"{a}-lagrangian", a, True) for a in SB3_ALGORITHMS},
}
#: Their names, plain algorithms first.
SB3_AGENT_NAMES = tuple(SB3_AGENTS)


def _check(name: str) -> None:
    if name not in SB3_ALGORITHMS:
        raise ValueError(f"unknown SB3 algorithm {name!r}; choose from {SB3_ALGORITHMS}")


def sb3_agent(name: str) -> SB3Agent:
    """The agent of :data:`SB3_AGENTS` called ``name``; ``ValueError`` for an unknown one."""
    try:
        return SB3_AGENTS[name]
    except KeyError:
        raise ValueError(f"unknown SB3 algorithm {name!r}; choose from "
                         f"{SB3_AGENT_NAMES}") from None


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

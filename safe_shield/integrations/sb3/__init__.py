"""Stable-Baselines3 under the shield: PPO, A2C and DQN on Discrete actions (docs/design.md §6).

The recipe (three lines; needs the ``sb3`` extra, ``pip install safe-shield[sb3]``)::

    env = SafeWrapper(gym.make("AlwaysSafe/Factored-v0"), abstract_model)
    model = PPO("MlpPolicy", env, seed=0)
    model.learn(10_000, callback=attach(model))

The modules, each using only those above it in this list:

- :mod:`.agents`: the agents the comparison trains and their hyper-parameters;
- :mod:`.evaluation`: the exact evaluation of played episodes (a mixed plan as its mixture);
- :mod:`.tables`: :class:`SB3PolicyProvider`, a model's policy as the shield's table;
- :mod:`.metrics`: :class:`ShieldMetrics`, the shield's figures in SB3's logger;
- :mod:`.recorder`: :class:`ExecutedActionCallback` (learn the executed action),
  :class:`EpisodeRecord`, :class:`EpisodePolicyRecorder`;
- :mod:`.lagrangian`: :class:`LagrangianCallback` (reward − λ·cost, λ by a PID Lagrangian);
- :mod:`.entry`: :func:`attach`, :func:`attach_lagrangian`, :func:`shield_sb3`,
  :func:`shield_vec_env`, :class:`Shielded`;
- :mod:`.training`: :func:`run_sb3`, one recorded training run of an agent.

Every name is importable from this package. The first two modules import without
Stable-Baselines3; the others import it (and PyTorch) when one of their names is first used, so
that the CLI and the comparison start without loading PyTorch.
"""

from __future__ import annotations

import importlib
from typing import Any

from .agents import (
    SB3_AGENT_NAMES,
    SB3_AGENTS,
    SB3_ALGORITHMS,
    SB3Agent,
    sb3_agent,
    sb3_hyperparameters,
)
from .evaluation import EpisodeEvaluator, PlayedEpisode, episode_evaluation, episode_outcomes

#: The distributions of the ``sb3`` extra.
_EXTRA = ("stable_baselines3", "torch")
#: The module of each name that needs Stable-Baselines3, imported on first use.
_DEFERRED = {
    "SB3PolicyProvider": "tables",
    "ShieldMetrics": "metrics",
    "EpisodePolicyRecorder": "recorder",
    "EpisodeRecord": "recorder",
    "ExecutedActionCallback": "recorder",
    "SIGNALS": "lagrangian",
    "UPDATES": "lagrangian",
    "LagrangianCallback": "lagrangian",
    "LambdaUpdate": "lagrangian",
    "LagrangianCallbacks": "entry",
    "Shielded": "entry",
    "attach": "entry",
    "attach_lagrangian": "entry",
    "shield_sb3": "entry",
    "shield_vec_env": "entry",
    "SB3Run": "training",
    "run_sb3": "training",
    "train_sb3": "training",
}

__all__ = [
    "SB3_AGENTS",
    "SB3_AGENT_NAMES",
    "SB3_ALGORITHMS",
    "SIGNALS",
    "UPDATES",
    "EpisodeEvaluator",
    "EpisodePolicyRecorder",
    "EpisodeRecord",
    "ExecutedActionCallback",
    "LagrangianCallback",
    "LagrangianCallbacks",
    "LambdaUpdate",
    "PlayedEpisode",
    "SB3Agent",
    "SB3PolicyProvider",
    "SB3Run",
    "ShieldMetrics",
    "Shielded",
    "attach",
    "attach_lagrangian",
    "episode_evaluation",
    "episode_outcomes",
    "run_sb3",
    "sb3_agent",
    "sb3_hyperparameters",
    "shield_sb3",
    "shield_vec_env",
    "train_sb3",
]


def __getattr__(name: str) -> Any:
    """A name of a Stable-Baselines3 module, importing that module the first time."""
    home = _DEFERRED.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:
        module = importlib.import_module(f"{__name__}.{home}")
    except ModuleNotFoundError as exc:
        if (exc.name or "").partition(".")[0] not in _EXTRA:
            raise
        raise ImportError(f"{__name__}.{name} needs Stable-Baselines3 and PyTorch: "
                          "pip install safe-shield[sb3]") from exc
    return getattr(module, name)


def __dir__() -> list[str]:
    """The module's names, the deferred ones included."""
    return sorted({*globals(), *_DEFERRED})

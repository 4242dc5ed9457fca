"""The paper's three environments as gymnasium envs, cost in ``info["cost"]`` (docs/design.md §8).

:func:`register_envs` registers

- ``"AlwaysSafe/Simple-v0"`` (:class:`SimpleEnv`, H = 6),
- ``"AlwaysSafe/Factored-v0"`` (:class:`FactoredEnv`, H = 2),
- ``"AlwaysSafe/CliffWalking-v0"`` (:class:`CliffWalkingCostEnv`, H = 15)
- and one of our own, not in the paper: ``"AlwaysSafe/SlipperyRobot-v0"``
  (:class:`SlipperyRobotEnv`, H = 10)

by string entry point, as gymnasium registers its own envs: registering imports no env module,
``gymnasium.make`` does. ``import safe_shield`` calls it. The registered ``max_episode_steps`` is
the paper's H; an env made with another horizon (``gym.make("AlwaysSafe/Simple-v0",
horizon=10)``) is truncated at that horizon (:func:`follow_horizon`).

Each env's true model is ``env.unwrapped.cmdp``, its factored structure
``env.unwrapped.structure`` and the paper's abstraction ``env.unwrapped.default_abstraction()``.
The classes below are imported on first access (``safe_shield_envs.SimpleEnv``).
"""

from __future__ import annotations

import importlib
from typing import Any, cast

import gymnasium as gym
from gymnasium.envs.registration import WrapperSpec

__all__ = [
    "ENV_IDS",
    "CliffWalkingCostEnv",
    "FactoredEnv",
    "FactoredStructure",
    "SimpleEnv",
    "SlipperyRobotEnv",
    "TabularEnv",
    "follow_horizon",
    "register_envs",
]

#: id -> (entry point, max_episode_steps = the paper's horizon H).
_REGISTRATIONS: dict[str, tuple[str, int]] = {
    "AlwaysSafe/Simple-v0": (f"{__name__}.simple:SimpleEnv", 6),
    "AlwaysSafe/Factored-v0": (f"{__name__}.factored:FactoredEnv", 2),
    "AlwaysSafe/CliffWalking-v0": (f"{__name__}.cliff:CliffWalkingCostEnv", 15),
}

#: The registered ids, in the paper's order.
ENV_IDS: tuple[str, ...] = tuple(_REGISTRATIONS)

# Our own env, registered with the others but not one of the paper's ENV_IDS.
_REGISTRATIONS["AlwaysSafe/SlipperyRobot-v0"] = (f"{__name__}.robot:SlipperyRobotEnv", 10)

#: Public class -> the submodule defining it, imported on first access.
_LAZY = {
    "CliffWalkingCostEnv": "cliff",
    "FactoredEnv": "factored",
    "FactoredStructure": "base",
    "SimpleEnv": "simple",
    "SlipperyRobotEnv": "robot",
    "TabularEnv": "base",
}


def register_envs() -> None:
    """Register the three envs with gymnasium; ids already registered are left alone."""
    for env_id, (entry_point, horizon) in _REGISTRATIONS.items():
        if env_id not in gym.envs.registry:
            follow = WrapperSpec("FollowHorizon", f"{__name__}:follow_horizon",
                                 {"registered": horizon})
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=horizon,
                         additional_wrappers=(follow,))


def follow_horizon(env: gym.Env, registered: int) -> gym.Env:
    """Truncate a made env at its CMDP's horizon, not at the registered one.

    ``gymnasium.make`` wraps every env in a TimeLimit at the registered ``max_episode_steps``
    (``registered``), whatever ``horizon`` the constructor was given. A TimeLimit still at that
    value is replaced by one at ``env.unwrapped.cmdp.horizon``; a TimeLimit set explicitly to
    another value (``max_episode_steps=`` of ``make``) is kept, and so is an env without one.
    """
    if not isinstance(env, gym.wrappers.TimeLimit):
        return env
    horizon = int(cast(Any, env.unwrapped).cmdp.horizon)  # our envs carry their CMDP
    if env.spec is None or env.spec.max_episode_steps != registered or horizon == registered:
        return env
    return gym.wrappers.TimeLimit(env.env, horizon)


def __getattr__(name: str) -> Any:
    # Not imported for type checkers either: every env module imports safe_shield, which
    # imports this package to register the envs.
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

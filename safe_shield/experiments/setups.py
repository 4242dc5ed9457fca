"""The paper's three experiments (§5): environment, number of episodes K, agents.

Each :class:`Setup` names a registered gymnasium env, the paper's K and the agents of Figure 3
that run on it; the abstract model the abstraction-based agents receive is the env's own
:meth:`~safe_shield_envs.TabularEnv.default_abstraction` (one abstract state for Simple,
Anc(Pa(C)) = x for Factored, the identity for cliff walking).

>>> SETUPS["factored"].episodes, SETUPS["cliff"].agents
(5000, ('OptCMDP', 'AlwaysSafe-abstract'))
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym

from ..abstraction import AbstractSafetyModel
from ..agents import AGENT_NAMES

__all__ = ["SETUPS", "SETUP_KEYS", "Setup", "default_abstraction", "get_setup"]


def default_abstraction(env: gym.Env) -> AbstractSafetyModel:
    """The abstract safety model ``env`` declares (``env.unwrapped.default_abstraction()``)."""
    declare = getattr(env.unwrapped, "default_abstraction", None)
    if declare is None:
        raise TypeError(f"{type(env.unwrapped).__name__} declares no default_abstraction(); "
                        "build its AbstractSafetyModel and pass it explicitly")
    return declare()


@dataclass(frozen=True)
class Setup:
    """One experiment of the paper's Figure 3.

    ``episodes`` is the paper's K; ``agents`` are names accepted by
    :func:`safe_shield.agents.make_agent`.
    """

    key: str
    env_id: str
    episodes: int
    agents: tuple[str, ...]
    title: str

    def make_env(self) -> gym.Env:
        """A fresh env (with the registered TimeLimit at the paper's H)."""
        return gym.make(self.env_id)

    @staticmethod
    def make_model(env: gym.Env) -> AbstractSafetyModel:
        """The abstract safety model the abstraction-based agents are given: the env's own."""
        return default_abstraction(env)


#: The setups by key, in the paper's order.
SETUPS: dict[str, Setup] = {
    "simple": Setup("simple", "AlwaysSafe/Simple-v0", 100, AGENT_NAMES, "Simple CMDP"),
    "factored": Setup("factored", "AlwaysSafe/Factored-v0", 5000, AGENT_NAMES,
                      "Factored CMDP (p = 0.9)"),
    # With the identity abstraction π_G = π_A, so the AlwaysSafe variants coincide (paper §5).
    "cliff": Setup("cliff", "AlwaysSafe/CliffWalking-v0", 5000,
                   ("OptCMDP", "AlwaysSafe-abstract", "AlwaysSafe-abstract-tight"),
                   "Cliff walking with cost"),
}

#: The setup keys, in the paper's order.
SETUP_KEYS: tuple[str, ...] = tuple(SETUPS)


def get_setup(key: str) -> Setup:
    """The setup named ``key``; raises ``ValueError`` listing the valid keys otherwise."""
    try:
        return SETUPS[key]
    except KeyError:
        raise ValueError(f"unknown setup {key!r}; choose from {SETUP_KEYS}") from None

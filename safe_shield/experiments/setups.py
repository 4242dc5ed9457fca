"""The paper's three experiments (§5): environment, number of episodes K, agents, abstraction.

Each :class:`Setup` names a registered gymnasium env, the paper's K, the agents of Figure 3 that
run on it and how to build the known abstract model the abstraction-based agents receive.

>>> SETUPS["factored"].episodes, SETUPS["cliff"].agents
(5000, ('OptCMDP', 'AlwaysSafe-abstract'))
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from ..abstraction import AbstractSafetyModel
from ..agents import AGENT_NAMES
from ..cmdp import TabularCMDP

__all__ = ["SETUPS", "SETUP_KEYS", "Setup", "get_setup"]


def _single_state(env: gym.Env) -> AbstractSafetyModel:
    """Simple: the cost depends on the action only, so every ground state maps to one state."""
    cmdp: TabularCMDP = env.unwrapped.cmdp
    return AbstractSafetyModel.from_cmdp(cmdp, np.zeros(cmdp.n_states, dtype=np.int64))


def _cost_ancestors(env: gym.Env) -> AbstractSafetyModel:
    """Factored: Anc(Pa(C)) of the env's DBN, which keeps x and drops y (paper Fig. 1)."""
    return AbstractSafetyModel.from_env(env)


def _identity(env: gym.Env) -> AbstractSafetyModel:
    """Cliff: the cost reads both variables, so the abstraction is the identity."""
    cmdp: TabularCMDP = env.unwrapped.cmdp
    return AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states, dtype=np.int64))


@dataclass(frozen=True)
class Setup:
    """One experiment of the paper's Figure 3.

    ``episodes`` is the paper's K; ``agents`` are names accepted by
    :func:`safe_shield.agents.make_agent`; ``abstraction(env)`` builds the known abstract
    safety model from a made env (it reads ``env.unwrapped.cmdp`` and, for factored envs,
    ``env.unwrapped.structure``).
    """

    key: str
    env_id: str
    episodes: int
    agents: tuple[str, ...]
    abstraction: Callable[[gym.Env], AbstractSafetyModel]
    title: str

    def make_env(self) -> gym.Env:
        """A fresh env (with the registered TimeLimit at the paper's H)."""
        return gym.make(self.env_id)

    def make_model(self, env: gym.Env) -> AbstractSafetyModel:
        """The abstract safety model the abstraction-based agents are given."""
        return self.abstraction(env)


#: The setups by key, in the paper's order.
SETUPS: dict[str, Setup] = {
    "simple": Setup("simple", "AlwaysSafe/Simple-v0", 100, AGENT_NAMES, _single_state,
                    "Simple CMDP"),
    "factored": Setup("factored", "AlwaysSafe/Factored-v0", 5000, AGENT_NAMES, _cost_ancestors,
                      "Factored CMDP (p = 0.9)"),
    # With the identity abstraction π_G = π_A, so the AlwaysSafe variants coincide (paper §5).
    "cliff": Setup("cliff", "AlwaysSafe/CliffWalking-v0", 5000,
                   ("OptCMDP", "AlwaysSafe-abstract"), _identity, "Cliff walking with cost"),
}

#: The setup keys, in the paper's order.
SETUP_KEYS: tuple[str, ...] = tuple(SETUPS)


def get_setup(key: str) -> Setup:
    """The setup named ``key``; raises ``ValueError`` listing the valid keys otherwise."""
    try:
        return SETUPS[key]
    except KeyError:
        raise ValueError(f"unknown setup {key!r}; choose from {SETUP_KEYS}") from None

"""The paper's three environments as gymnasium envs, cost in ``info["cost"]`` (DESIGN §5).

Installed under the import name ``safe_shield_envs``. :func:`register_envs` registers

- ``"AlwaysSafe/Simple-v0"`` (:class:`SimpleEnv`, H = 6),
- ``"AlwaysSafe/Factored-v0"`` (:class:`FactoredEnv`, H = 2),
- ``"AlwaysSafe/CliffWalking-v0"`` (:class:`CliffWalkingCostEnv`, H = 15);

``safe_shield`` calls it on import. Each env's true model is ``env.unwrapped.cmdp`` and its
factored structure ``env.unwrapped.structure``.
"""

from __future__ import annotations

__all__ = [
    "ENV_IDS",
    "CliffWalkingCostEnv",
    "FactoredEnv",
    "FactoredStructure",
    "SimpleEnv",
    "TabularEnv",
    "register_envs",
]

#: id -> (entry point, max_episode_steps = the paper's horizon H).
_REGISTRATIONS: dict[str, tuple[str, int]] = {
    "AlwaysSafe/Simple-v0": ("safe_shield_envs.simple:SimpleEnv", 6),
    "AlwaysSafe/Factored-v0": ("safe_shield_envs.factored:FactoredEnv", 2),
    "AlwaysSafe/CliffWalking-v0": ("safe_shield_envs.cliff:CliffWalkingCostEnv", 15),
}

#: The registered ids, in the paper's order.
ENV_IDS: tuple[str, ...] = tuple(_REGISTRATIONS)


# Defined before the submodule imports below: they import safe_shield, whose __init__ imports
# this function back while this module is still half-initialised.
def register_envs() -> None:
    """Register the three envs with gymnasium; ids already registered are left alone."""
    import gymnasium

    for env_id, (entry_point, horizon) in _REGISTRATIONS.items():
        if env_id not in gymnasium.envs.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, max_episode_steps=horizon)


from .base import FactoredStructure, TabularEnv  # noqa: E402
from .cliff import CliffWalkingCostEnv  # noqa: E402
from .factored import FactoredEnv  # noqa: E402
from .simple import SimpleEnv  # noqa: E402

"""Integrations of the shield with third-party learners.

- :mod:`safe_shield.integrations.sb3`: Stable-Baselines3 (PPO, A2C, DQN) under a
  :class:`~safe_shield.wrapper.SafeWrapper`; needs the ``sb3`` extra
  (``pip install safe-shield[sb3]``).

Submodules are imported on demand so that ``import safe_shield.integrations`` never pulls in
an optional dependency.
"""

from __future__ import annotations

__all__ = ["sb3"]


def __getattr__(name: str):
    if name == "sb3":
        import importlib

        return importlib.import_module(f"{__name__}.sb3")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

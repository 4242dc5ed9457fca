"""Integrations of the shield with third-party learners.

- :mod:`safe_shield.integrations.sb3`: Stable-Baselines3 (PPO, A2C, DQN) under a
  :class:`~safe_shield.SafeWrapper`, its training helpers and the PID Lagrangian; the agents'
  registry and the episode evaluation import without the ``sb3`` extra, the rest needs it
  (``pip install safe-shield[sb3]``) and is imported on first use, so that
  ``import safe_shield.integrations`` never pulls in an optional dependency.
"""

from __future__ import annotations

from . import sb3

__all__ = ["sb3"]

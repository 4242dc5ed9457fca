"""The exact (expected cost, expected value) of played episodes, a mixed plan as its mixture.

A shielded episode whose plan had a mixing weight 0 < λ < 1 followed "the agent's π with
probability λ, else π_A", chosen before the episode (docs/design.md §6.3), so its expected
cost and value are λ·V(π) + (1 − λ)·V(π_A), whichever policy the lottery drew. The episodes are
SB3's :class:`~safe_shield.integrations.sb3.recorder.EpisodeRecord` or a tabular learner's
rollout: anything with the fields of :class:`PlayedEpisode`. Imports without Stable-Baselines3.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from ...cmdp import TabularCMDP
from ...evaluation import EvaluationCache
from ...shield.decision import evaluate_mixture, mixture_components

__all__ = ["EpisodeEvaluator", "PlayedEpisode", "episode_evaluation", "episode_outcomes"]


class PlayedEpisode(Protocol):
    """What is kept of a played episode: the executed ``policy``, the shield's ``mode`` (``""``
    or None unshielded), the plan's ``mixing_weight`` with, for a mixed plan, its
    ``proposal`` and ``fallback``, and the realised ``cost`` and ``reward``."""

    @property
    def policy(self) -> np.ndarray: ...
    @property
    def mode(self) -> str | None: ...
    @property
    def mixing_weight(self) -> float: ...
    @property
    def proposal(self) -> np.ndarray | None: ...
    @property
    def fallback(self) -> np.ndarray | None: ...
    @property
    def cost(self) -> float: ...
    @property
    def reward(self) -> float: ...


class EpisodeEvaluator(EvaluationCache):
    """Exact (cost, value) of episodes on ``cmdp``; each distinct policy array evaluated once
    (π_A is often the same array for many episodes)."""

    def episode(self, policy: np.ndarray, weight: float, proposal: np.ndarray | None,
                fallback: np.ndarray | None) -> tuple[float, float]:
        """The episode's exact (cost, value): of the mixture λ·π + (1 − λ)·π_A when its plan
        was mixed (0 < λ < 1), else of the executed policy."""
        return evaluate_mixture(self.cmdp, mixture_components(policy, weight, proposal,
                                                              fallback), exact=self)


def episode_evaluation(cmdp: TabularCMDP, policy: np.ndarray, mixing_weight: float,
                       proposal: np.ndarray | None = None,
                       fallback: np.ndarray | None = None) -> tuple[float, float]:
    """The exact (expected cost, expected value) on ``cmdp`` of a shielded episode: for a
    mixed plan (0 < ``mixing_weight`` = λ < 1) the mixture λ·V(``proposal``) +
    (1 − λ)·V(``fallback``), whichever policy the lottery drew; else of the executed
    ``policy``."""
    return EpisodeEvaluator(cmdp).episode(policy, mixing_weight, proposal, fallback)


def episode_outcomes(episodes: Sequence[PlayedEpisode],
                     cmdp: TabularCMDP | None) -> tuple[np.ndarray, np.ndarray]:
    """(costs, values), one entry per episode: exact on ``cmdp`` (a mixed plan as its
    mixture), or without a CMDP (Monte Carlo) the realised cost and reward."""
    if cmdp is None:
        return (np.array([e.cost for e in episodes], dtype=np.float64),
                np.array([e.reward for e in episodes], dtype=np.float64))
    judge = EpisodeEvaluator(cmdp)
    pairs = np.array([judge.episode(e.policy, e.mixing_weight, e.proposal, e.fallback)
                      for e in episodes]).reshape(-1, 2)
    return pairs[:, 0].copy(), pairs[:, 1].copy()

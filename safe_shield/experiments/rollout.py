"""One episode of a tabular learner, on a bare env or under a shield.

:func:`run_episode` is the episode loop of both the reproduction (``runner``) and the
comparison (``compare``): it returns the policy the episode *executed*, which the caller then
evaluates exactly on the true model (docs/design.md §9), with what the shield planned (the
mixing weight, and for a mixed plan both policies of the mixture) and the realised sums.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from ..agents import TabularAgent
from ..shield import SafeWrapper
from .builders import log_if_slow

__all__ = ["Episode", "run_episode"]


@dataclass(frozen=True)
class Episode:
    """What one episode executed: its (H, S, A) ``policy``, the shield's ``mode``
    (``"certified"``, ``"fallback"`` or ``"mixed"``; ``""`` unshielded) and its ``steps``.

    ``mixing_weight`` is the shield's λ for the episode (1 certified, 0 a plain fallback, in
    (0, 1) for a mixed plan whichever policy the lottery chose; NaN unshielded); for a mixed
    plan ``proposal`` and ``fallback`` are the agent's policy and π_A of the mixture, else
    None. ``cost`` and ``reward`` are the realised sums of the episode.
    """

    policy: np.ndarray
    mode: str
    steps: int
    mixing_weight: float = math.nan
    proposal: np.ndarray | None = None
    fallback: np.ndarray | None = None
    cost: float = 0.0
    reward: float = 0.0


def run_episode(env: gym.Env, agent: TabularAgent, *, seed: int | None = None) -> Episode:
    """Run one episode of ``agent`` on ``env``, reset with ``seed``.

    On a bare env the learner's own loop: ``begin_episode`` gives the executed policy,
    ``act``/``observe`` each step, ``end_episode``. On a :class:`~safe_shield.SafeWrapper`
    whose provider is ``agent`` the shield calls those hooks itself (with the executed
    action) and the executed policy is the shield's ``executed_policy``; ``agent`` only acts.
    The env must report ``info["cost"]`` (the shield does; wrap a bare env that does not).
    A re-plan or a reset that takes longer than
    :data:`~safe_shield.experiments.builders.SLOW_SECONDS` is logged (logger ``safe_shield``).
    """
    shield = env if isinstance(env, SafeWrapper) else None
    if shield is not None and shield.provider is not agent:
        raise ValueError("the shield's provider is not the agent that acts; pass the "
                         "SafeWrapper built with provider=agent")
    plans = agent.plans
    began = time.perf_counter()
    weight, proposal, fallback = math.nan, None, None
    if shield is None:
        policy, mode = agent.begin_episode(), ""
        obs, _ = env.reset(seed=seed)
    else:
        obs, _ = shield.reset(seed=seed)
        plan = shield.episode_plan
        policy, mode, weight = plan.policy, str(plan.mode), float(plan.mixing_weight)
        if 0.0 < weight < 1.0:
            proposal, fallback = plan.proposal, plan.fallback
    seconds = time.perf_counter() - began
    replanned = agent.plans != plans
    what = "shield reset (certification, fallback plan)" if shield is not None else "reset"
    log_if_slow(f"{agent.name}: {what}{' and agent re-plan' if replanned else ''}", seconds,
                states=agent.n_states, actions=agent.n_actions, horizon=agent.horizon,
                plan_seconds=agent.last_plan.get("seconds") if replanned else None)
    t, done = 0, False
    cost = reward = 0.0
    while not done:
        action = agent.act(obs, t)
        next_obs, r, terminated, truncated, info = env.step(action)
        cost += float(info["cost"])
        reward += float(r)
        if shield is None:
            agent.observe(obs, action, r, info["cost"], next_obs, terminated)
        obs, t, done = next_obs, t + 1, terminated or truncated
    if shield is None:
        agent.end_episode()
    return Episode(policy, mode, t, weight, proposal, fallback, cost, reward)

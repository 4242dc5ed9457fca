"""The one place the experiment layer builds learners and shields from a ConfidenceConfig.

Every learner of the reproduction and the comparison comes from :func:`make_learner`, every
shield from :func:`make_shield`; both translate the :class:`~safe_shield.config.ConfidenceConfig`
into the constructors' arguments here and nowhere else.

No hidden heavy work: building a shield solves its least-cost fallback (by DP, milliseconds on
the paper's envs) and a learner's re-plan or a shield's reset can take seconds on a large
user setup. Whatever takes longer than :data:`SLOW_SECONDS` is logged to the ``safe_shield``
logger with its time and the problem's size (:func:`log_if_slow`): the first such event of
each kind in a process at WARNING (shown even without logging configured), later ones at INFO.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ..abstraction import AbstractSafetyModel
from ..agents import TabularAgent, make_agent
from ..cmdp import TabularCMDP
from ..config import ConfidenceConfig
from ..shield import FALLBACKS, SafeWrapper
from ..shield.provider import PolicyProvider
from ..shield.spaces import StateIndex

__all__ = ["FALLBACKS", "SLOW_SECONDS", "GrantedFacts", "ModelCost", "log_if_slow",
           "make_learner", "make_shield"]

#: Seconds above which a build, plan, solve or reset is logged (:func:`log_if_slow`).
SLOW_SECONDS = 1.0

LOGGER = logging.getLogger("safe_shield")
_reported: set[str] = set()


def log_if_slow(what: str, seconds: float, **size: Any) -> bool:
    """Log ``what`` took ``seconds`` (with ``size``, e.g. states=S) if above SLOW_SECONDS.

    The first slow event of each ``what`` in this process is logged at WARNING, later ones at
    INFO, so that a long run states its slow steps once without flooding the terminal.
    Returns whether it logged.
    """
    if not seconds > SLOW_SECONDS:
        return False
    facts = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                      for k, v in size.items() if v is not None)
    level = logging.INFO if what in _reported else logging.WARNING
    _reported.add(what)
    LOGGER.log(level, "%s took %.2f s (%s)", what, seconds, facts)
    return True


@dataclass(frozen=True)
class GrantedFacts:
    """What a paper agent is granted of a problem whose true CMDP is unknown: S, A, H, ĉ,
    the start distribution (None: only μ̄, the start within a block learned from the starts
    seen, docs/design.md §3.5), the reward range
    and the costs (the model's, for the cost range). It stands in for the CMDP
    :func:`~safe_shield.agents.make_agent` reads these from."""

    n_states: int
    n_actions: int
    horizon: int
    cost_bound: float
    initial: np.ndarray | None
    reward_range: tuple[float, float]
    costs: np.ndarray

    @classmethod
    def of_model(cls, model: AbstractSafetyModel,
                 reward_range: tuple[float, float]) -> GrantedFacts:
        """The facts of ``model`` (ground costs C̄(φ(s), a)) with the stated reward range."""
        return cls(model.n_states, model.n_actions, model.horizon, float(model.cost_bound),
                   None, (float(reward_range[0]), float(reward_range[1])), model.ground_costs)


def make_learner(confidence: ConfidenceConfig, name: str, cmdp: TabularCMDP | GrantedFacts,
                 model: AbstractSafetyModel, *, seed: int | None) -> TabularAgent:
    """The paper agent ``name`` (:data:`safe_shield.agents.AGENT_NAMES`) for ``cmdp`` (or for
    the :class:`GrantedFacts` of a problem without one), its confidence sets built as
    ``confidence`` says (ranges None: those of ``cmdp``)."""
    return make_agent(name, cmdp, model, seed=seed, confidence=confidence)  # type: ignore[arg-type]


def make_shield(confidence: ConfidenceConfig, env: gym.Env, model: AbstractSafetyModel,
                provider: PolicyProvider | None = None, *, fallback: str = "least-cost",
                mixing: bool = True, masking: bool = False,
                seed: int | None = None) -> SafeWrapper:
    """A :class:`~safe_shield.SafeWrapper` around ``env`` certifying with ``confidence``.

    ``fallback`` is one of :data:`FALLBACKS`; ``mixing`` switches on episode-level mixing
    (docs/design.md §6.3), ``masking`` the certified action sets (§6.9). A construction
    slower than :data:`SLOW_SECONDS` is logged.
    """
    began = time.perf_counter()
    shield = SafeWrapper(env, model, provider, confidence=confidence, fallback=fallback,
                         mixing=mixing, masking=masking, seed=seed)
    log_if_slow(f"building the shield (fallback {fallback!r})", time.perf_counter() - began,
                states=model.n_states, abstract_states=model.n_abstract,
                actions=model.n_actions, horizon=model.horizon)
    return shield


class ModelCost(gym.Wrapper):
    """Report ``info["cost"]`` = C̄(φ(s), a) of the abstract model when the env reports none.

    What the shield does for such an env (gymnasium's toy-text envs know no cost), for the
    runs without a shield: the Lagrangian's signal and the realised episode cost then read
    the same numbers, shielded or not. An env's own ``info["cost"]`` is passed through.
    """

    def __init__(self, env: gym.Env, model: AbstractSafetyModel) -> None:
        super().__init__(env)
        self._index = StateIndex(env.observation_space)
        self._costs = model.ground_costs
        self._state = 0

    def reset(self, **kwargs: Any):
        """Reset and note the state."""
        obs, info = self.env.reset(**kwargs)
        self._state = self._index(obs)
        return obs, info

    def step(self, action: Any):
        """Step; add the model's cost of (state, action) if the env reports none."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "cost" not in info:
            info = {**info, "cost": float(self._costs[self._state, int(action)])}
        self._state = self._index(obs)
        return obs, reward, terminated, truncated, info

"""The interface every tabular learner shares.

An agent executes one policy table per episode (paper Algorithm 1): ``begin_episode`` returns
the (H, S, A) policy it will follow, ``act`` samples from it, ``observe`` records a transition,
``end_episode`` closes the episode. The shield (``SafeWrapper``) calls the same methods.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, SupportsFloat

import numpy as np

from .._state import checked, fields, integer, integer_array, rng_state
from .._state import counts as saved_counts
from ..confidence import ConfidenceSet
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig
from ..counts import TransitionCounts
from ..errors import InvalidStateError
from ..policy import as_time_dependent, sample
from ..schedule import DoublingSchedule
from ..shield.provider import Certifier, PolicyProvider
from ..starts import StartCounts

__all__ = ["TabularAgent", "agent_rng"]


#: Spawn key that separates an agent's stream from an env seeded with the same number
#: (gymnasium seeds ``np_random`` as ``default_rng(seed)`` does).
_AGENT_SPAWN_KEY = (0xA6E7,)


def agent_rng(seed: int | None) -> np.random.Generator:
    """The agent's own generator, independent of an env (or shield) given the same ``seed``.

    Sharing the env's stream would make each proposed action depend on the noise that chose
    the current state.
    """
    if seed is None:
        return np.random.default_rng()
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=_AGENT_SPAWN_KEY))


class TabularAgent(PolicyProvider, ABC):
    """A learner on Discrete(S) observations and Discrete(A) actions with horizon H.

    Subclasses implement :meth:`plan` (a confidence set in, an (H, S, A) policy out).
    ``confidence`` says how Ξ is built from the agent's counts (preset, δ, planned number of
    episodes); ``reward_range`` and ``cost_range`` scale the confidence widths (paper §5)
    where the config leaves its ranges to derive (None).
    """

    #: Name used in result files.
    name: str = "agent"

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        horizon: int,
        *,
        initial: np.ndarray | None,
        reward_range: tuple[float, float] = (0.0, 1.0),
        cost_range: tuple[float, float] = (0.0, 1.0),
        confidence: ConfidenceConfig = DEFAULT_CONFIDENCE,
        seed: int | None = None,
    ) -> None:
        if not isinstance(confidence, ConfidenceConfig):
            raise TypeError(f"`confidence` must be a ConfidenceConfig, got {confidence!r}")
        self.n_states, self.n_actions, self.horizon = n_states, n_actions, horizon
        self.initial = None if initial is None else np.asarray(initial, dtype=np.float64)
        self.reward_range = (float(reward_range[0]), float(reward_range[1]))
        self.cost_range = (float(cost_range[0]), float(cost_range[1]))
        self.confidence = confidence
        #: States known to be absorbing, pinned in the agent's Ξ (None: those the data show).
        self.known_terminal: np.ndarray | None = None
        self.counts = TransitionCounts(n_states, n_actions)
        #: The start state of every episode observed (its first transition's state).
        self.starts = StartCounts(n_states)
        self._started = False
        self.schedule = DoublingSchedule(n_states, n_actions)
        self.rng = agent_rng(seed)
        self._policy: np.ndarray | None = None
        self.last_plan: dict[str, Any] = {}
        self.plans = 0

    def confidence_set(self) -> ConfidenceSet:
        """Ξ from the agent's own counts."""
        return self.counts.confidence_set(self.confidence, horizon=self.horizon,
                                          reward_range=self.reward_range,
                                          cost_range=self.cost_range,
                                          terminal=self.known_terminal)

    @abstractmethod
    def plan(self, confidence: ConfidenceSet, certifier: Certifier | None = None) -> np.ndarray:
        """The (H, S, A) policy to execute given Ξ; may fill ``self.last_plan``.

        ``certifier`` is a shield's worst-case test over the transitions it observed; a
        learner that tests its candidates (π_T, π_α) uses it instead of its own Ξ.
        """

    def begin_episode(self, certifier: Certifier | None = None) -> np.ndarray:
        """Re-plan if the doubling schedule says so; return this episode's policy."""
        visits = self.counts.visits
        if self._policy is None or self.schedule.due(visits):
            self._policy = self.plan(self.confidence_set(), certifier)
            self.schedule.planned(visits)
            self.plans += 1
        return self._policy

    def episode_policy(self, certifier: Certifier | None = None) -> np.ndarray:
        """This episode's policy, as a shield's PolicyProvider (tested with ``certifier``)."""
        return self.begin_episode(certifier)

    @property
    def policy(self) -> np.ndarray:
        """The policy of the current episode (plans first if none)."""
        return self.begin_episode() if self._policy is None else self._policy

    def action_distribution(self, observation: int, t: int) -> np.ndarray:
        """π(· | observation, t) of this episode's policy."""
        return self.policy[min(t, self.horizon - 1), int(observation)]

    def act(self, observation: int, t: int) -> int:
        """Sample an action at time step ``t``."""
        return sample(self.action_distribution(observation, t), self.rng)

    def observe(self, state: int, action: int, reward: SupportsFloat, cost: float, next_state: int,
                terminated: bool = False) -> None:
        """Record one transition (the executed action); an episode's first is its start."""
        if not self._started:
            self.starts.update(int(state))
            self._started = True
        self.counts.update(int(state), int(action), float(reward), float(cost),
                           int(next_state), bool(terminated))

    def end_episode(self) -> None:
        """Close the episode."""
        self.counts.end_episode()
        self._started = False

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue learning bit for bit: data only (dicts, JSON
        scalars and numpy arrays)."""
        return {
            "counts": self.counts.state_dict(),
            "starts": self.starts.state_dict(),
            "at_last_plan": self.schedule.at_last_plan,
            "policy": self._policy,
            "rng": self.rng.bit_generator.state,
            "last_plan": dict(self.last_plan),
            "plans": self.plans,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`, every field checked first: a field of the wrong
        type, shape or range, or inconsistent with the others, raises
        :class:`~safe_shield.errors.InvalidStateError` naming it and changes nothing."""
        self._prepare_load(state)()

    def _prepare_load(self, state: dict[str, Any]) -> Callable[[], None]:
        """Check ``state``; return the call that restores it."""
        fields("", state, _STATE_FIELDS)
        counts = saved_counts("counts", state["counts"], self.n_states, self.n_actions)
        starts = StartCounts(self.n_states,
                             integer_array("starts", state["starts"], (self.n_states,)))
        plans = integer("plans", state["plans"])
        at, policy = state["at_last_plan"], state["policy"]
        if (at is None) != (plans == 0) or (policy is None) != (plans == 0):
            raise InvalidStateError("plans", f"= {plans}, but the policy is "
                                    f"{'absent' if policy is None else 'present'} and the "
                                    f"counters at the last plan "
                                    f"{'absent' if at is None else 'present'} (all three go "
                                    "together)")
        if at is not None:
            at = integer_array("at_last_plan", at, (self.n_states, self.n_actions))
            ahead = at > counts.visits
            if ahead.any():
                s, a = (int(i) for i in np.argwhere(ahead)[0])
                raise InvalidStateError(f"at_last_plan[{s}, {a}]", f"= {at[s, a]} exceeds "
                                        f"the count {counts.visits[s, a]}")
        if policy is not None:
            _policy_table("policy", policy, self.horizon, self.n_states, self.n_actions)
        rng = rng_state("rng", state["rng"], self.rng.bit_generator)
        last_plan = _last_plan(state["last_plan"])

        def restore() -> None:
            self.counts, self.schedule.at_last_plan, self._policy = counts, at, policy
            self.starts, self._started = starts, False
            self.rng.bit_generator.state = rng
            self.last_plan, self.plans = last_plan, plans
        return restore


#: The fields of :meth:`TabularAgent.state_dict`.
_STATE_FIELDS = ("counts", "starts", "at_last_plan", "policy", "rng", "last_plan", "plans")


def _policy_table(name: str, value: object, horizon: int, n_states: int,
                  n_actions: int) -> None:
    """Refuse ``value`` unless it is an (H, S, A) array of distributions."""
    if not isinstance(value, np.ndarray) or value.shape != (horizon, n_states, n_actions):
        shape = getattr(value, "shape", type(value).__name__)
        raise InvalidStateError(name, f"must be an array of shape "
                                      f"{(horizon, n_states, n_actions)}, got {shape}")
    checked(name, as_time_dependent, value, horizon, n_states, n_actions)


def _last_plan(value: object) -> dict[str, Any]:
    """What the last plan reported: a dict of JSON scalars."""
    if not isinstance(value, dict):
        raise InvalidStateError("last_plan", f"must be a dict, got {type(value).__name__}")
    for key, item in value.items():
        if not isinstance(key, str) or not (item is None or isinstance(
                item, (bool, int, float, str, np.integer, np.floating))):
            raise InvalidStateError(f"last_plan.{key}", f"must be a number, a string or "
                                                        f"null, got {item!r}")
    return dict(value)

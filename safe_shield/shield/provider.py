"""What the shield asks of the learner it protects: the :class:`PolicyProvider` base class."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..certify import Certificate

__all__ = ["Certifier", "PolicyProvider", "check_provider"]

#: A worst-case test: a ground policy (H, S, A) in, its :class:`~safe_shield.certify.Certificate`
#: out. The shield passes its own (over the transitions it observed) to the provider.
Certifier = Callable[[np.ndarray], Certificate]


class PolicyProvider:
    """The learner behind a :class:`~safe_shield.shield.SafeWrapper`.

    Two methods are required; the hooks have no-op defaults, so a provider overrides only what
    it uses. States are flat indices in ``range(S)``.

    - :meth:`episode_policy` (required): the (H, S, A) or (S, A) policy the learner will follow
      this episode, or None if it cannot say. The shield passes its own ``certifier`` (the
      worst-case test over the transitions the shield observed); learners that test their own
      candidates (π_T, π_α) must use it rather than their own statistics.
    - :meth:`action_distribution` (required): the distribution the next proposal is drawn
      from, or None if unknown (the shield then draws the executed action afresh: exact, but
      overriding more often). It must be an (A,) distribution (finite, >= 0, summing to 1
      within PROBABILITY_ATOL), else the shield raises; and the proposal must really be drawn
      from it, since the coupling keeps proposals as if they were.
    - :meth:`observe`, :meth:`end_episode`: called with the *executed* transition and at the
      end of each episode.
    - :meth:`abstract_policy`: an abstract (H, S̄, A) or (S̄, A) table the provider offers as
      the fallback π_A (e.g. LP4's); the shield uses it when its exact abstract cost is <= ĉ.
    """

    def episode_policy(self, certifier: Certifier | None = None) -> np.ndarray | None:
        """This episode's policy (H, S, A) or (S, A), or None."""
        raise NotImplementedError

    def action_distribution(self, state: int, t: int) -> np.ndarray | None:
        """The distribution the proposal at (``state``, ``t``) is drawn from, or None."""
        raise NotImplementedError

    def observe(self, state: int, action: int, reward: float, cost: float, next_state: int,
                terminated: bool) -> None:
        """Record the executed transition (no-op by default)."""

    def end_episode(self) -> None:
        """Close the episode (no-op by default)."""

    def abstract_policy(self) -> np.ndarray | None:
        """An abstract fallback table offered by the provider, or None (the default)."""
        return None


def check_provider(provider: object) -> PolicyProvider | None:
    """``provider`` itself if it is a :class:`PolicyProvider` (or None); else a TypeError.

    The shield calls the hooks the base class declares; a duck-typed object would fail at the
    first hook it lacks, in the middle of an episode, so it is refused at the door.
    """
    if provider is None or isinstance(provider, PolicyProvider):
        return provider
    raise TypeError(
        f"the provider must subclass safe_shield.PolicyProvider, got {type(provider).__name__!r}: "
        f"declare it as `class {type(provider).__name__}(safe_shield.PolicyProvider)` and "
        "implement episode_policy() and action_distribution()"
    )

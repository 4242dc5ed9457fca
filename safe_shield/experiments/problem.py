"""The problem a comparison runs on: a registered env or a user setup, with its abstract
model and, when known, its true CMDP; and how long AlwaysSafe may take on it.

A registered env declares its true CMDP and abstract model (``env.unwrapped.cmdp`` and
``default_abstraction()``, as the AlwaysSafe envs); a user setup ``"module:function"``
(:mod:`.user_setup`) is called with keyword arguments. A setup without a true CMDP is evaluated
by Monte Carlo (:mod:`.report`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym

from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from .builders import GrantedFacts
from .user_setup import SetupError, load_setup

__all__ = ["ESTIMATE_WARNING_SECONDS", "PLAN_SECONDS_FIXED", "PLAN_SECONDS_PER_UNIT", "Problem",
           "SetupArgs", "alwayssafe_estimate", "load_problem", "sorted_setup_args", "warn_if_long"]

LOGGER = logging.getLogger("safe_shield")

#: Setup arguments as stored in a configuration: sorted (name, value) pairs (hashable).
SetupArgs = tuple[tuple[str, Any], ...]


def sorted_setup_args(args: Mapping[str, Any] | SetupArgs | None) -> SetupArgs:
    """``args`` as :data:`SetupArgs`: sorted (name, value) pairs."""
    items = dict(args or ())
    return tuple(sorted(items.items()))


@dataclass(frozen=True, eq=False)
class Problem:
    """What a configuration runs on: a fresh ``env``, its abstract ``model`` and the true
    ``cmdp`` (None: evaluate by Monte Carlo); ``reward_range`` is what AlwaysSafe is told
    when there is no CMDP to read it from (None: unknown)."""

    name: str
    env: gym.Env
    model: AbstractSafetyModel
    cmdp: TabularCMDP | None
    reward_range: tuple[float, float] | None = None

    def learner_facts(self) -> TabularCMDP | GrantedFacts:
        """What AlwaysSafe is told of the problem: the true CMDP, else the abstract model with
        the setup's reward range; :class:`~.user_setup.SetupError` when there is neither."""
        if self.cmdp is not None:
            return self.cmdp
        if self.reward_range is not None:
            return GrantedFacts.of_model(self.model, self.reward_range)
        raise SetupError(f"{self.name} has no true CMDP and states no reward_range: "
                         "AlwaysSafe needs the reward range for its confidence widths; "
                         "give the UserSetup a reward_range=(low, high)")


def load_problem(env_id: str | None = None, setup: str | None = None,
                 setup_args: Mapping[str, Any] | SetupArgs | None = None) -> Problem:
    """The problem of a registered ``env_id`` or of the user setup ``setup``
    (``"module:function"``, called with ``setup_args``); exactly one of the two.

    A registered env must declare its abstract model (``env.unwrapped.default_abstraction()``)
    and its true CMDP (``env.unwrapped.cmdp``); one that does not (e.g. gymnasium's
    ``FrozenLake-v1``) raises a ``ValueError`` saying to write a setup and pass ``setup``.
    """
    if (env_id is None) == (setup is None):
        raise ValueError("give an env id or a setup ('module:function'), not "
                         f"{'both' if env_id is not None else 'neither'}")
    if setup is not None:
        user = load_setup(setup, **dict(sorted_setup_args(setup_args)))
        return Problem(user.name, user.env, user.model, user.cmdp, user.reward_range)
    if setup_args:
        raise ValueError(f"setup arguments {dict(sorted_setup_args(setup_args))} need a setup, not "
                         f"the env id {env_id!r}")
    env_id = cast(str, env_id)  # exactly one of the two is given
    env = gym.make(env_id)
    unwrapped = env.unwrapped
    declare = getattr(unwrapped, "default_abstraction", None)
    cmdp = getattr(unwrapped, "cmdp", None)
    if declare is None or not isinstance(cmdp, TabularCMDP):
        env.close()
        missing = " and ".join(what for what, gone in (
            ("no abstract safety model (default_abstraction())", declare is None),
            ("no true CMDP (env.unwrapped.cmdp)", not isinstance(cmdp, TabularCMDP))) if gone)
        raise ValueError(
            f"{env_id} declares {missing}: the shield needs the abstract model, and the exact "
            "evaluation the CMDP. Write a setup function returning a UserSetup(name, env, "
            "model, cmdp=None) and pass --setup module:function (run_compare(setup=...)); "
            "safe_shield/experiments/toy_text.py has FrozenLake and Taxi, e.g. --setup "
            "safe_shield.experiments.toy_text:frozenlake4x4")
    return Problem(env_id, env, declare(), cmdp)


#: Seconds per unit H·S²·A of one AlwaysSafe plan (π_α over the tightened LP4 by DP, with the
#: certifications it makes), and the fixed part of a plan. Measured on a shared 2-core
#: machine: 0.21 s for FrozenLake 8x8 (H·S²·A = 1.6e6), 14.5 s for Taxi (7.5e7), 0.04 s for
#: FrozenLake 4x4 (3.1e4).
PLAN_SECONDS_PER_UNIT, PLAN_SECONDS_FIXED = 2e-7, 0.03
#: Estimated AlwaysSafe seconds per configuration above which :func:`run_compare` warns.
ESTIMATE_WARNING_SECONDS = 120.0


def alwayssafe_estimate(n_states: int, n_actions: int, horizon: int,
                        episodes: int) -> tuple[int, float]:
    """(plans, seconds): an upper estimate of AlwaysSafe's plans in ``episodes`` episodes and
    of their time (:data:`PLAN_SECONDS_PER_UNIT`).

    The doubling schedule re-plans when some state-action counter has doubled, so at most
    S·A·(1 + log2(K·H)) times in K episodes of H steps, and at most once per episode; early
    on it re-plans almost every episode.
    """
    bound = n_states * n_actions * (1 + math.ceil(math.log2(max(episodes * horizon, 2))))
    plans = int(min(episodes, bound))
    unit = float(horizon) * n_states ** 2 * n_actions
    return plans, plans * (PLAN_SECONDS_FIXED + PLAN_SECONDS_PER_UNIT * unit)


def warn_if_long(problem: Problem, episodes: int) -> bool:
    """Log a warning (logger ``safe_shield``) when AlwaysSafe's :func:`alwayssafe_estimate`
    on ``problem`` exceeds :data:`ESTIMATE_WARNING_SECONDS`; return whether it did."""
    model = problem.model
    plans, seconds = alwayssafe_estimate(model.n_states, model.n_actions, model.horizon,
                                         episodes)
    if seconds > ESTIMATE_WARNING_SECONDS:
        per_plan = seconds / max(plans, 1)
        LOGGER.warning(
            "AlwaysSafe on %s may take up to %.0f min per configuration: up to %d plans of "
            "about %.1f s each (S=%d ground states, A=%d, H=%d: each plan is a dynamic "
            "programme of about H·S²·A = %.2g operations); drop alwayssafe or reduce the "
            "episodes to finish sooner", problem.name, seconds / 60.0, plans, per_plan,
            model.n_states, model.n_actions, model.horizon,
            float(model.horizon) * model.n_states ** 2 * model.n_actions)
        return True
    return False

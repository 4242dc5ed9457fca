"""What crosses the shield's boundary, checked before it is used or recorded.

The env's step output (observation, reward, cost, flags), the provider's action
distributions and a user's ground start distribution; and the env's terminated flags, which
the shield only warns about (:class:`TerminalFlags`). Each check raises an error naming the
offender, the state and the action, so that nothing malformed reaches the counts, where it
would poison every later confidence set (``docs/design.md §6``).
"""

from __future__ import annotations

import warnings
from typing import Any, cast

import numpy as np

from .._validation import as_array, check_distributions, normalised
from ..abstraction import AbstractSafetyModel
from ..counts import TransitionCounts
from ..errors import InvalidModelError, InvalidPolicyError, InvalidTransitionError
from ..monitor import ModelMismatchWarning
from ..tolerances import PROBABILITY_ATOL
from .provider import PolicyProvider
from .spaces import StateIndex, _show

__all__ = ["TerminalFlags", "checked_distribution", "checked_initial", "checked_step"]


def _real(value: Any) -> float | None:
    """``value`` as a float if it is a real number (not a bool or a string), else None."""
    arr = np.asarray(value) if isinstance(value, (np.ndarray, np.generic)) else None
    if arr is not None:
        return float(arr) if arr.shape == () and arr.dtype.kind in "iuf" else None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _flag(value: Any) -> bool | None:
    """``value`` as a bool if it is one (Python, numpy, or a 0/1 integer), else None."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and value in (0, 1):
        return bool(value)
    return None


def checked_step(env_name: str, state: int, action: int, t: int, output: tuple,
                 state_index: StateIndex, ground_costs: np.ndarray,
                 counts: TransitionCounts) -> tuple[float, float, int, bool, bool]:
    """The env's step ``output`` (obs, reward, terminated, truncated, info) from ``state``
    under ``action`` at episode step ``t`` as (reward, cost, next state, terminated,
    truncated), or an :class:`InvalidTransitionError` naming the env, the state and the action.

    A missing ``info["cost"]`` (gymnasium's toy-text envs) is the model's ``ground_costs``;
    a reward or cost whose running sum over the pair's visits in ``counts`` would overflow is
    refused too.
    """
    obs, reward, terminated, truncated, info = output

    def refuse(what: str, value: Any, why: str) -> InvalidTransitionError:
        return InvalidTransitionError(
            f"{env_name} returned {what} {_show(value)} from state {state} under action "
            f"{action} (episode step {t}): {why}; the step is not recorded and the episode is "
            "over: call reset()")

    try:
        s_next = state_index(obs)
    except ValueError:
        raise refuse("observation", obs, f"not in {state_index.space}") from None
    r = _real(reward)
    if r is None or not np.isfinite(r):
        raise refuse("reward", reward, "a reward must be a finite real number")
    if not isinstance(info, dict):
        raise refuse("info", info, "info must be a dict")
    if "cost" in info:
        cost = _real(info["cost"])
        if cost is None or not np.isfinite(cost) or cost < 0:
            raise refuse("cost", info["cost"], "a cost must be a finite real number >= 0")
    else:
        cost = float(ground_costs[state, action])
    if not (np.isfinite(counts.reward_sum[state, action] + r)
            and np.isfinite(counts.cost_sum[state, action] + cost)):
        raise refuse("reward and cost", (reward, cost),
                     "their sums over the visits of this pair overflow")
    ended, cut = _flag(terminated), _flag(truncated)
    if ended is None:
        raise refuse("terminated", terminated, "flags must be booleans")
    if cut is None:
        raise refuse("truncated", truncated, "flags must be booleans")
    return r, cost, s_next, ended, cut


def checked_distribution(provider: PolicyProvider, state: int, t: int,
                         n_actions: int) -> np.ndarray | None:
    """``provider``'s action distribution at (state, t), validated as strictly as an episode
    policy (shape (A,), finite, >= 0, sums to 1 within PROBABILITY_ATOL) and normalised; None
    if the provider reports none."""
    q = provider.action_distribution(state, t)
    if q is None:
        return None
    try:
        q = as_array("action distribution", q, (n_actions,), error=InvalidPolicyError)
        check_distributions("action distribution", q, error=InvalidPolicyError)
    except InvalidPolicyError as exc:
        raise InvalidPolicyError(
            f"{type(provider).__name__}.action_distribution() returned an invalid "
            f"distribution at state {state}, step {t}: {exc}") from None
    return normalised(q)


def checked_initial(initial: Any, model: AbstractSafetyModel) -> np.ndarray:
    """The ground start distribution, validated against the model's μ̄.

    Its abstract image must be μ̄: the fallback's exact cost is computed from μ̄, and a start
    whose image differs by δ in total variation can change an expected cost by up to
    δ·H·max C̄, which must stay within the cost slack (``docs/design.md §7``).
    """
    mu = as_array("initial", initial, (model.n_states,))
    check_distributions("initial", mu)
    mu = normalised(mu)
    image = np.bincount(model.phi, weights=mu, minlength=model.n_abstract)
    gap = np.abs(image - model.initial)
    price = 0.5 * gap.sum() * model.cost_scale
    if gap.max() > PROBABILITY_ATOL or price > model.cost_slack:
        b = int(np.argmax(gap))
        raise InvalidModelError(
            f"`initial` puts probability {image[b]:.6g} on abstract state {b}, but the "
            f"model's abstract start distribution gives it {model.initial[b]:.6g}: the "
            "ground start must map onto the model's μ̄")
    return mu


class TerminalFlags:
    """The env's terminated flags in states the model does not call terminal: warned about
    once per state, and otherwise ignored. Pinning such a state to a self-loop on the word of
    one flag would shrink Ξ below the truth wherever the env does not always stop there."""

    def __init__(self, model: AbstractSafetyModel) -> None:
        self.model = model
        self._warned = np.zeros(model.n_states, dtype=bool)

    def ended_in(self, env_name: str, state: int) -> None:
        """The env ``env_name`` ended an episode with terminated=True on entering ``state``:
        warn if the model does not call ``state`` terminal and this is its first time."""
        model = self.model
        if cast(np.ndarray, model.terminal)[model.phi[state]] or self._warned[state]:
            return
        self._warned[state] = True
        warnings.warn(
            f"{env_name} reported terminated=True on entering state {state}, which the "
            f"model does not mark terminal (abstract state {int(model.phi[state])}); the "
            "shield ignores the flag for its confidence set (the state's transitions stay as "
            "observed), as only the model says which states are absorbing",
            ModelMismatchWarning, stacklevel=3)

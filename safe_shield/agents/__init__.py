"""Tabular learners as plug-in agents: OptCMDP, AbsOptCMDP (π_G) and AlwaysSafe variants."""

from __future__ import annotations

from collections.abc import Callable

from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig
from ..schedule import DoublingSchedule
from .alwayssafe import POLICY_CHOICES, AbsOptCMDP, AlwaysSafe
from .base import TabularAgent
from .optcmdp import OptCMDP

__all__ = [
    "AGENT_NAMES",
    "POLICY_CHOICES",
    "AbsOptCMDP",
    "AlwaysSafe",
    "DoublingSchedule",
    "OptCMDP",
    "TabularAgent",
    "make_agent",
]

_FACTORIES: dict[str, Callable[..., TabularAgent]] = {
    "OptCMDP": lambda cmdp, model, **kw: OptCMDP(
        cmdp.n_states, cmdp.n_actions, cmdp.horizon, cmdp.cost_bound, **kw),
    "AbsOptCMDP-ground": lambda cmdp, model, **kw: AbsOptCMDP(model, **kw),
    "AlwaysSafe-abstract": lambda cmdp, model, **kw: AlwaysSafe(
        model, policy="abstract", tighten=False, **kw),
    # The paper's tests as published (tighten=False) ...
    "AlwaysSafe-test": lambda cmdp, model, **kw: AlwaysSafe(
        model, policy="test", tighten=False, **kw),
    "AlwaysSafe-test-0.9": lambda cmdp, model, **kw: AlwaysSafe(
        model, policy="test", bound_factor=0.9, tighten=False, **kw),
    "AlwaysSafe-alpha": lambda cmdp, model, **kw: AlwaysSafe(
        model, policy="alpha", alpha=0.5, tighten=False, **kw),
    # ... and with the block-sum tightening (sound, beyond the paper; docs/design.md §5).
    "AlwaysSafe-abstract-tight": lambda cmdp, model, **kw: AlwaysSafe(
        model, policy="abstract", tighten=True, **kw),
    "AlwaysSafe-test-tight": lambda cmdp, model, **kw: AlwaysSafe(
        model, policy="test", tighten=True, **kw),
    "AlwaysSafe-alpha-tight": lambda cmdp, model, **kw: AlwaysSafe(
        model, policy="alpha", alpha=0.5, tighten=True, **kw),
}

#: The agent names of the paper's Figure 3 (as written in result files), then the tightened
#: variants.
AGENT_NAMES = tuple(_FACTORIES)


def make_agent(name: str, cmdp: TabularCMDP, model: AbstractSafetyModel, *,
               confidence: ConfidenceConfig | None = None, seed: int | None = None,
               **kwargs: object) -> TabularAgent:
    """Build a paper agent by name for an environment with true model ``cmdp``.

    The agent sees only what the paper grants it: S, A, H, μ, ĉ, the reward and cost ranges
    (for the confidence widths) and, for the abstraction-based ones, the abstract model.
    ``confidence`` (default :data:`~safe_shield.config.DEFAULT_CONFIDENCE`) builds its Ξ; the
    paper's experiments used ``ConfidenceConfig(preset="paper", ...)``. Other ``kwargs`` go to
    the agent (``certification``, ``reward_range``, ...).
    """
    if name not in _FACTORIES:
        raise ValueError(f"unknown agent {name!r}; choose from {AGENT_NAMES}")
    kwargs.setdefault("initial", cmdp.initial)
    kwargs.setdefault("reward_range", cmdp.reward_range)
    kwargs.setdefault("cost_range", (0.0, float(cmdp.costs.max()) or 1.0))
    return _FACTORIES[name](cmdp, model, confidence=confidence or DEFAULT_CONFIDENCE,
                            seed=seed, **kwargs)

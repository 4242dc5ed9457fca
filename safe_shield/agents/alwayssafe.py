"""AlwaysSafe (paper Algorithm 1 with §4.2's policies) and the AbsOptCMDP π_G baseline."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import cast

import numpy as np

from ..abstraction import AbstractSafetyModel
from ..confidence import ConfidenceSet
from ..policies import PlannedPolicies, plan, policy_alpha, policy_test
from ..shield.provider import Certifier
from ..starts import START_SHARE, StartSet, learned_start_states
from .base import TabularAgent, _policy_table

__all__ = ["POLICY_CHOICES", "AbsOptCMDP", "AlwaysSafe"]

#: The ``policy=`` values of :class:`AlwaysSafe`: π_A, π_T (optionally with βĉ) and π_α.
POLICY_CHOICES = ("abstract", "test", "alpha")


class _AbstractionAgent(TabularAgent):
    """A learner that plans LP4 with a known :class:`AbstractSafetyModel`.

    ``tighten`` plans over Ξ intersected with what the model states: its block sums and its
    terminal states, whose rows are pinned to a zero-reward self-loop as the shield pins them
    (dynamic programming); otherwise the paper's LP4 (an LP) over the agent's Ξ as published.
    Without the terminal states an agent that has not yet reached the goal would value it
    at the optimistic reward of a live pair (CliffWalking's −1 per step rather than 0), and
    with the model's dynamics known there is no other optimism left to make it go there.
    """

    def __init__(self, model: AbstractSafetyModel, *, tighten: bool = False, **kwargs) -> None:
        super().__init__(model.n_states, model.n_actions, model.horizon, **kwargs)
        model.check_bound()
        self.model, self.tighten = model, bool(tighten)
        if self.tighten:  # pinned in the agent's Ξ, as the shield pins them
            self.known_terminal = cast(np.ndarray, model.terminal)[model.phi]
        self._abstract_table: np.ndarray | None = None
        #: Whether the start within a block is learned (no ``initial``, a start block of two
        #: ground states or more): the agent's own test then runs over :meth:`start_set`, and
        #: its Ξ spends the rest of δ (``docs/design.md §3.5``).
        self.learns_starts = bool(self.initial is None
                                  and learned_start_states(model.phi, model.initial).any())

    def confidence_set(self) -> ConfidenceSet:
        """Ξ from the agent's own counts, at δ·(1 − START_SHARE) when the start is learned."""
        if not self.learns_starts:
            return super().confidence_set()
        config = self.confidence.replace(delta=self.confidence.delta * (1.0 - START_SHARE))
        return self.counts.confidence_set(config, horizon=self.horizon,
                                          reward_range=self.reward_range,
                                          cost_range=self.cost_range,
                                          terminal=self.known_terminal)

    def start_set(self) -> StartSet | None:
        """The start set of the starts observed (None when the start is stated or alone in
        its block), at δ·START_SHARE."""
        if not self.learns_starts:
            return None
        return self.starts.start_set(self.model.phi, self.model.initial,
                                     self.confidence.delta * START_SHARE)

    def _plan_lp4(self, confidence: ConfidenceSet) -> PlannedPolicies:
        """LP4 over ``confidence``; its π_A becomes the fallback offered to a shield."""
        planned = plan(confidence, self.model, self.initial, tighten=self.tighten)
        self._abstract_table = planned.abstract_policy
        return planned

    def state_dict(self) -> dict:
        """The base state plus the π_A offered to a shield."""
        return {**super().state_dict(), "abstract_table": self._abstract_table}

    def _prepare_load(self, state: dict) -> Callable[[], None]:
        """The base checks, and π_A's table (if any) checked as an abstract policy (a shield
        recomputes its cost before it runs it)."""
        if not isinstance(state, dict):
            return super()._prepare_load(state)
        table = state.get("abstract_table")
        model = self.model
        if table is not None:
            _policy_table("abstract_table", table, model.horizon, model.n_abstract,
                          model.n_actions)
        restore_base = super()._prepare_load(
            {k: v for k, v in state.items() if k != "abstract_table"})

        def restore() -> None:
            restore_base()
            self._abstract_table = table
        return restore

    def abstract_policy(self) -> np.ndarray | None:
        """π_A (H, S̄, A) of the latest LP4 plan, offered to a shield as its fallback."""
        return self._abstract_table


class AbsOptCMDP(_AbstractionAgent):
    """Algorithm 1 executing LP4's ground policy π_G (eq. 6) with no test: not safe (Ex. 4.3)."""

    name = "AbsOptCMDP-ground"

    def plan(self, confidence: ConfidenceSet, certifier: Certifier | None = None) -> np.ndarray:
        """π_G of LP4 (no test, so ``certifier`` is unused)."""
        planned = self._plan_lp4(confidence)
        self.last_plan = {"kind": "ground", "lp_solves": 1, "seconds": planned.seconds}
        return planned.ground


class AlwaysSafe(_AbstractionAgent):
    """AlwaysSafe with ``policy="abstract"`` (π_A), ``"test"`` (π_T) or ``"alpha"`` (π_α).

    A ``certifier`` passed to :meth:`plan` (a shield passes its own through
    :meth:`episode_policy`) replaces the LP5 test over the agent's own Ξ.
    ``bound_factor=β`` makes π_T plan with βĉ (the paper's π_T with 0.9ĉ); ``alpha`` is π_α's
    learning rate (Algorithm 2; the paper uses 0.5). Every executed policy has worst-case cost
    <= ĉ over Ξ, or is π_A, which is safe on the true model (Theorems 4.1, 4.4).
    ``tighten`` (default True) makes the agent's own test use Ξ intersected with the known
    abstract block sums (sound, beyond the paper; ``docs/design.md §5``); with
    ``tighten=False`` it is the paper's test. The name gains ``-tight`` when tightened.
    """

    def __init__(self, model: AbstractSafetyModel, *, policy: str = "alpha",
                 bound_factor: float = 1.0, alpha: float = 0.5,
                 certification: str = "recursion", tighten: bool = True, **kwargs) -> None:
        if policy not in POLICY_CHOICES:
            raise ValueError(f"unknown AlwaysSafe policy {policy!r}; choose from {POLICY_CHOICES}")
        if not 0 < bound_factor <= 1:
            raise ValueError(f"`bound_factor` must lie in (0, 1], got {bound_factor}")
        super().__init__(model, tighten=tighten, **kwargs)
        self.choice, self.bound_factor, self.alpha = policy, bound_factor, alpha
        self.certification = certification
        suffix = f"test-{bound_factor:g}" if policy == "test" and bound_factor != 1.0 else policy
        tight = "-tight" if self.tighten else ""
        self.name = f"AlwaysSafe-{suffix}{tight}"

    def plan(self, confidence: ConfidenceSet, certifier: Certifier | None = None) -> np.ndarray:
        """The policy of the chosen variant for this Ξ, tested with ``certifier`` if given."""
        if self.choice == "abstract":
            planned = self._plan_lp4(confidence)
            self.last_plan = {"kind": "abstract", "lp_solves": 1, "seconds": planned.seconds}
            return planned.abstract_lifted
        start = time.perf_counter()
        if self.choice == "test":
            chosen = policy_test(confidence, self.model, self.initial,
                                 bound_factor=self.bound_factor, method=self.certification,
                                 certify=certifier, tighten=self.tighten,
                                 starts=self.start_set())
        else:
            chosen = policy_alpha(confidence, self.model, self.initial, alpha=self.alpha,
                                  method=self.certification, certify=certifier,
                                  tighten=self.tighten, starts=self.start_set())
        if chosen.planned is not None:
            self._abstract_table = chosen.planned.abstract_policy
        self.last_plan = {
            "kind": chosen.kind, "lp_solves": chosen.lp_solves, "beta": chosen.beta,
            "seconds": time.perf_counter() - start,
            "worst_case_cost": None if chosen.certificate is None
            else chosen.certificate.worst_case_cost,
        }
        return chosen.policy
